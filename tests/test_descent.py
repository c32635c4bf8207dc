"""The forecast-descent expert (``sb3_dacmp.experts.descent``)."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, momentum
from sb3_dacmp.experts import ForecastDescentArmExpert, descent_prior


def _hard_start(min_turn=0.05):
    """A momentum env reset on the first seed whose straight path to the goal turns the bus by at
    least ``min_turn`` rad, its reset info and that turn."""
    env = SpaceManipulatorEnv(backend="momentum")
    for seed in range(40):
        _, info = env.reset(seed=seed)
        goal = info["goal_joint_angles"]
        if goal is not None:
            turn = momentum.straight_path_attitude(info["joint_angles"], goal[None])[0]
            if turn >= min_turn:
                return env, seed, info, turn
    raise AssertionError("no such target in 40 seeds")


def _run(env, seed, expert, steps):
    _, info = env.reset(seed=seed)
    expert.reset(0, info)
    qs = [info["joint_angles"].copy()]
    for _ in range(steps):
        act = expert.act([info])["manipulator"][0]
        _, _, _, _, info = env.step({"manipulator": act, "base": np.zeros(3)})  # no bus torque
        qs.append(info["joint_angles"].copy())
    return np.array(qs), info


def test_without_a_bend_the_path_is_straight_and_with_one_the_bus_is_left_less_turned():
    env, seed, info, turn = _hard_start()
    goal = info["goal_joint_angles"].copy()
    straight, end = _run(env, seed, ForecastDescentArmExpert(1, arrive_steps=30, bend=0.0, finish="goal"), 30)
    s = np.linspace(0.0, 1.0, 31)[:, None]
    np.testing.assert_allclose(straight, straight[0] + s * (goal - straight[0]), atol=1e-6)
    straight_att = end["e_att"]
    np.testing.assert_allclose(straight_att, turn, rtol=0.05)  # the physics turns the bus as the forecast said
    bent, end = _run(env, seed, ForecastDescentArmExpert(1, arrive_steps=30, bend=0.4, finish="goal"), 30)
    np.testing.assert_allclose(bent[-1], goal, atol=1e-6)  # it still arrives
    assert np.abs(bent[1:-1] - straight[1:-1]).max() > 0.05  # on another path
    assert straight_att > 0.05 > end["e_att"], (end["e_att"], straight_att)  # over the threshold -> under it
    env.close()


def test_the_servo_finish_closes_the_pose_the_moving_bus_opened():
    env, seed, _, _ = _hard_start()
    _, at_goal = _run(env, seed, ForecastDescentArmExpert(1, finish="goal"), 45)
    _, served = _run(env, seed, ForecastDescentArmExpert(1, finish="servo"), 45)
    assert at_goal["e_pos"] > 0.02  # the fixed-base goal configuration misses the target once the bus has moved
    assert served["e_pos"] < 0.5 * at_goal["e_pos"] and served["e_pos"] < 0.02, (served["e_pos"], at_goal["e_pos"])
    env.close()


def test_descent_prior_pairs_the_arm_with_the_pid_and_refuses_bad_settings():
    prior = descent_prior(2, bend=0.2)
    assert prior.agents == ("manipulator", "base")
    assert prior.to_config()["kwargs"]["experts"]["manipulator"]["kwargs"]["bend"] == 0.2
    for bad, match in ((dict(arrive_steps=0), "arrive_steps"), (dict(bend=-1.0), "bend"), (dict(finish="hold"), "finish"),
                       (dict(stop_distance=0.1, watch_distance=0.05), "stop_distance")):
        with pytest.raises(ValueError, match=match):
            ForecastDescentArmExpert(1, **bad)


def test_a_sideways_step_kept_clear_brings_no_pair_nearer_than_the_clearance():
    from envs.space_manipulator import collision, kernels
    from envs.space_manipulator.kinematics import axis_angle_to_matrix
    from sb3_dacmp.experts.descent import descent_step

    rng = np.random.default_rng(5)
    q = rng.uniform(-2.5, 2.5, (200, 6))
    goal = q + rng.uniform(-2.0, 2.0, (200, 6))
    rot = axis_angle_to_matrix(rng.normal(0.0, 0.03, (200, 3)))
    left = np.full(200, 10)
    straight = q + (goal - q) / 10
    free = descent_step(q, goal, rot, left, bend=2.0)
    kept = descent_step(q, goal, rot, left, bend=2.0, clearance=0.05)

    def clear(x):
        out = np.empty((len(x), collision.N_PAIRS))
        kernels.batch_clearances(np.ascontiguousarray(x), out)
        return out

    floor = np.minimum(clear(q), 0.05) - 1e-3
    bent = np.abs(kept - straight).max(1) > 1e-9
    assert bent.sum() > 50  # most rows still bend
    assert (clear(kept[bent]) >= floor[bent]).all()
    assert (clear(free) < floor).any(1).sum() > 5  # without the check some bends do close a pair


def test_predict_stale_acts_on_where_the_arm_is_when_the_measurement_is_a_step_old():
    """Under an observation delay every step's joint angles as the rule sees them are the true
    ones (the momentum backend's joints follow their command exactly), stale steps included, also
    through runs of delayed steps; fresh steps pass unchanged; the belief resumes (an old
    checkpoint without it loads)."""
    env = SpaceManipulatorEnv(backend="momentum", obs_delay=0.5, goal_choice="attitude:0.06")
    expert = ForecastDescentArmExpert(1, bend=1.0, clearance=0.015, predict_stale=True)
    _, info = env.reset(seed=2)
    expert.reset(0, info)
    stale_steps = runs = 0
    behind_before = False
    for t in range(40):
        true_q = env.core.state["q"][0].copy()
        saved = expert.last_q.copy()
        seen = expert._predicted([info])[0]  # what the rule will act on at this step
        expert.last_q = saved  # (act() below makes the same prediction)
        behind = not np.allclose(info["joint_angles"], true_q, atol=1e-9)
        if behind:
            stale_steps += 1
            runs += behind_before  # a delayed step after a delayed step
        else:
            assert seen is info
        behind_before = behind
        np.testing.assert_allclose(seen["joint_angles"], true_q, atol=1e-9)
        act = expert.act([info])["manipulator"][0]
        _, _, _, _, info = env.step({"manipulator": act, "base": np.zeros(3)})
    assert stale_steps >= 10 and runs >= 3, (stale_steps, runs)
    state = expert.get_state()
    other = ForecastDescentArmExpert(1, bend=1.0, clearance=0.015, predict_stale=True)
    other.set_state(state)
    np.testing.assert_array_equal(other.last_q, expert.last_q)
    other.set_state({"status": state["status"]})  # a checkpoint from before predict_stale
    assert np.isnan(other.last_q).all()
    with pytest.raises(ValueError, match="predict_stale"):
        ForecastDescentArmExpert(1, predict_stale=1)
    env.close()


def _prior_in_envs(n, seed, prior_kwargs, **env_kwargs):
    """``n`` momentum envs (``env_kwargs``) reset on ``seed`` and the descent prior (no
    correction) reset on their episodes: (env, prior, infos)."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    env = SpaceManipulatorVecEnv(n, goal_choice="attitude:0.06", **env_kwargs)
    env.seed(seed)
    env.reset()
    prior = descent_prior(n, bend=1.0, clearance=0.015, **prior_kwargs)
    infos = [dict(i) for i in env.reset_infos]
    for i in range(n):
        prior.reset(i, infos[i])
    return env, prior, infos


def _step(env, prior, infos):
    """One step driven by the prior: its arm actions, the dones and the next infos."""
    a = prior.act(infos)
    _, _, dones, infos = env.step({k: np.clip(v, -1, 1).astype(np.float32) for k, v in a.items()})
    return a["manipulator"].copy(), dones, list(infos)


def _walk(loss, estimate, steps=30, seed=4, n=6):
    """A batch of momentum envs under ``arm_efficiency_loss=loss`` walked by the descent prior
    for ``steps`` steps: the arm expert, its actions and the distances (rad) left to the goal
    configurations at the end."""
    env, prior, infos = _prior_in_envs(n, seed, {"estimate_speed": estimate}, **({"arm_efficiency_loss": loss} if loss else {}))
    actions = []
    for _ in range(steps):
        act, dones, infos = _step(env, prior, infos)
        actions.append(act)
        assert not dones.any()
    goal = np.array([i["goal_joint_angles"] for i in infos])
    left = np.linalg.norm(np.array([i["joint_angles"] for i in infos]) - goal, axis=1)
    env.close()
    return prior.parts["manipulator"], np.array(actions), left


def test_estimate_speed_finds_the_arms_efficiency_and_makes_the_slowed_arm_arrive():
    """The estimate equals the true speed (the momentum backend's joints follow the delivered
    rate exactly); under half speed the compensated rule ends the planned 30 steps nearer its goal
    configurations than the rule that does not know (where the speed limit leaves room: the
    half-speed arm cannot cover a long path in time either way); in the nominal world it acts to the bit as
    without the estimate (the speed is 1, inside the dead band)."""
    for loss in (0.3, 0.5):
        arm, _, _ = _walk(loss, True, steps=12)
        np.testing.assert_allclose(arm.speed, 1.0 - loss, atol=1e-9)
    arm_off, acts_off, left_off = _walk(0.5, False)
    assert np.all(arm_off.speed == 1.0)  # nothing fitted when off
    arm_on, acts_on, left_on = _walk(0.5, True)
    assert np.abs(acts_on).mean() > 1.1 * np.abs(acts_off).mean()  # the compensation commanded faster rates
    # nearer in every env, except where the path is long enough that both ran at the speed limit
    assert np.all(left_on <= left_off + 1e-3) and left_on.mean() < 0.9 * left_off.mean(), (left_on, left_off)
    nominal_on, acts_nom_on, _ = _walk(0.0, True)
    _, acts_nom_off, _ = _walk(0.0, False)
    np.testing.assert_allclose(nominal_on.speed, 1.0, atol=1e-9)
    assert np.array_equal(acts_nom_on, acts_nom_off)
    # the estimate is resumed; a checkpoint from before it loads with nothing measured
    other = ForecastDescentArmExpert(6, bend=1.0, clearance=0.015, estimate_speed=True)
    other.set_state(arm_on.get_state())
    np.testing.assert_array_equal(other.speed, arm_on.speed)
    old = {k: v for k, v in arm_on.get_state().items() if k in ("status", "last_q")}
    other.set_state(old)
    assert np.all(other.speed == 1.0) and np.isnan(other.fresh_q).all()
    with pytest.raises(ValueError, match="estimate_speed"):
        ForecastDescentArmExpert(1, estimate_speed="yes")


def _contact_episodes(guard_steps, n=32, seed=11):
    """Envs (of ``n`` momentum envs under a 0.5 action delay, the prior alone) whose first episode touched the spacecraft."""
    env, prior, infos = _prior_in_envs(n, seed, {"guard_steps": guard_steps}, action_delay=0.5)
    hit, ended = np.zeros(n, bool), np.zeros(n, bool)
    while not ended.all():
        _, dones, infos = _step(env, prior, infos)
        hit |= np.array([bool(i["collision"]) for i in infos]) & ~ended
        ended |= dones
        for i in np.flatnonzero(dones):
            infos[i] = env.reset_infos[i]
            prior.reset(int(i), infos[i])
    env.close()
    return int(hit.sum())


def test_the_delay_guard_keeps_more_episodes_off_the_spacecraft_under_an_action_delay():
    """With every second action replaced by the preceding one, a command made safe for one step
    is executed from a state it was not made safe for; guard_steps=2, once it has seen a repeated
    command, also keeps it safe there. In the nominal world it sees none and acts to the bit as
    without it."""
    one, two = _contact_episodes(1), _contact_episodes(2)
    assert one >= 8 and two <= 0.7 * one, (one, two)
    acts = {}
    for g in (1, 2):
        env, prior, infos = _prior_in_envs(8, 5, {"guard_steps": g})
        acts[g] = []
        for _ in range(45):
            act, _, infos = _step(env, prior, infos)
            acts[g].append(act)
        env.close()
    assert np.all(prior.parts["manipulator"].repeats == 0)
    assert np.array_equal(np.array(acts[1]), np.array(acts[2]))
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match="guard_steps"):
            ForecastDescentArmExpert(1, guard_steps=bad)
