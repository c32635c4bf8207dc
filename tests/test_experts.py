"""The prior policy: IK goal, RRT* paths, time parameterisation, PID, composite, failures."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, model
from envs.space_manipulator.kinematics import forward_kinematics, quat_to_matrix
from envs.wrappers import ManipulatorOnlyWrapper
from sb3_dacmp.experts import AttitudePID, CompositeExpert, PIDExpert, RRTStarArmExpert, make_expert, paper_prior
from sb3_dacmp.experts.rrt import time_parameterise


@pytest.fixture(scope="module")
def arm():
    e = RRTStarArmExpert(n_envs=1, planning_time=1.0)
    yield e
    e.close()


def test_ik_goal_reaches_the_target_under_the_fixed_base(arm):
    env = SpaceManipulatorEnv()
    for seed in range(3):
        _, info = env.reset(seed=seed)
        goal = arm.goal_configuration(info, info["joint_angles"])
        pos, rot = forward_kinematics(goal)
        np.testing.assert_allclose(pos + np.array(model.MOUNT_POS), info["target_pos_base"], atol=1e-5)
        np.testing.assert_allclose(rot, quat_to_matrix(info["target_quat_base"]), atol=1e-5)
        assert arm.checker.valid(goal)
    env.close()


def test_rrtstar_path_around_an_obstacle_is_collision_free_and_time_parameterised(arm):
    # A pair of valid configurations whose straight segment collides (found by a seeded search).
    q0 = np.array([0.459, -1.144, -1.189, 0.798, -1.767, 0.82])
    goal = np.array([1.02, -1.729, -1.955, 0.597, -2.324, 0.406])
    assert arm.checker.valid(q0) and arm.checker.valid(goal)
    assert not arm.checker.segment_valid(q0, goal, 0.02)
    path, status, seconds = arm.plan(q0, goal)
    assert status == "rrtstar" and seconds > 0
    np.testing.assert_allclose(path[0], q0)
    np.testing.assert_allclose(path[-1], goal)
    for a, b in zip(path[:-1], path[1:]):
        assert arm.checker.segment_valid(a, b, 0.01)  # finer than the planner's resolution
    ref = time_parameterise(path, 200)
    speeds = np.abs(np.diff(ref, axis=0)) / 0.1
    assert speeds.max() <= model.JOINT_VELOCITY_LIMIT + 1e-9
    np.testing.assert_allclose(ref[-1], goal)


def test_expert_actions_are_inside_the_action_space_and_reach_a_straight_target():
    env = SpaceManipulatorEnv()
    expert = paper_prior(1)
    _, info = env.reset(seed=0)
    expert.reset(0, info)
    assert expert.status[0]["manipulator"]["status"] == "straight"
    for _ in range(50):
        a = expert.act([info])
        act = {k: v[0] for k, v in a.items()}
        assert env.action_space.contains({k: v.astype(np.float32) for k, v in act.items()})
        _, _, _, _, info = env.step(act)
    # the fixed-base plan ends at the goal configuration (the free base makes the pose miss)
    np.testing.assert_allclose(info["joint_angles"], info["goal_joint_angles"], atol=1e-3)
    expert.close()
    env.close()


def test_planning_failure_is_reported_and_handled():
    expert = RRTStarArmExpert(n_envs=2, planning_time=0.05)
    info = {
        "joint_angles": model.HOME_JOINT_ANGLES,
        "observed_target_pos_base": np.array([0.0, -0.4, 3.0]),  # 2.4 m above the mount: out of reach
        "observed_target_quat_base": np.array([0, 0, 0, 1.0]),
        "observed_target_pos": np.array([0.0, -0.4, 3.0]),
        "observed_target_quat": np.array([0, 0, 0, 1.0]),
    }
    expert.reset(1, info)
    assert expert.status[1]["status"] == "no_ik"
    a = expert.act([info, info])["manipulator"]
    np.testing.assert_array_equal(a[1], np.zeros(6))  # holds still
    # a goal that cannot be reached without collision within the budget: straight fallback
    blocked = model.HOME_JOINT_ANGLES.copy()
    blocked[1] = 0.6  # upper arm inside the bus
    path, status, _ = expert.plan(model.HOME_JOINT_ANGLES, blocked)
    assert status == "failed" and len(path) == 2
    # ... and stops where the straight segment would first collide
    assert expert.checker.segment_valid(path[0], path[1], 0.01)
    assert np.abs(path[1] - path[0]).max() < np.abs(blocked - path[0]).max()
    expert.close()


def test_pid_sign_saturation_and_per_step_derivative():
    pid = AttitudePID()
    # positive roll -> negative torque about x, saturated at 0.1 N m (0.0067 rad saturates)
    np.testing.assert_allclose(pid.torque(np.array([0.01, 0.0, 0.0])), [-0.1, 0.0, 0.0])
    pid.reset(None)
    small = pid.torque(np.array([0.0, 1e-4, 0.0]))
    assert small[1] == pytest.approx(-(15 + 2.5) * 1e-4)  # first step: no derivative kick
    nxt = pid.torque(np.array([0.0, 2e-4, 0.0]))
    assert nxt[1] == pytest.approx(-(15 * 2e-4 + 2.5 * 3e-4 + 800 * 1e-4))
    assert pid({"base_euler": np.array([0.0, 0.0, -1.0])})[2] == pytest.approx(1.0)  # normalised
    with pytest.raises(ValueError, match="kd"):
        AttitudePID(kd=-1)



def test_batched_pid_equals_one_controller_per_env_to_the_bit_and_reads_the_old_state():
    rng = np.random.default_rng(3)
    n = 5
    batched, singles = PIDExpert(n, kp=12.0, ki=1.5, kd=600.0), [AttitudePID(12.0, 1.5, 600.0) for _ in range(n)]
    seen = []
    for t in range(40):
        if t in (0, 17, 29):  # resets of some envs part-way, as episodes end at different steps
            for i in ([*range(n)] if t == 0 else [1, 3] if t == 17 else [0]):
                batched.reset(i, {})
                singles[i].reset({})
        infos = [{"base_euler": rng.normal(0, 1e-6 if t % 7 else 3e-2, 3)} for _ in range(n)]  # some steps saturate
        got = batched.act(infos)["base"]
        want = np.stack([c(i) for c, i in zip(singles, infos)])
        assert np.array_equal(got, want), t
        seen.append(np.abs(want))
    assert np.max(seen) == 1.0 and np.min(seen) < 0.5  # both the clip and the linear range were exercised
    # a state saved before the batched form (one AttitudePID per env) continues the same episodes
    old = {"status": [{} for _ in range(n)], "controllers": singles}
    resumed = PIDExpert(n, kp=12.0, ki=1.5, kd=600.0)
    resumed.set_state(old)
    singles[2].reset({})  # one env that has had no step yet: its first step has no derivative kick
    resumed.reset(2, {})
    infos = [{"base_euler": rng.normal(0, 1e-6, 3)} for _ in range(n)]
    assert np.array_equal(resumed.act(infos)["base"], np.stack([c(i) for c, i in zip(singles, infos)]))

def test_pid_holds_the_bus_better_than_no_torque():
    errs = {}
    for name, ctrl in (("pid", AttitudePID()), ("none", None)):
        env = ManipulatorOnlyWrapper(SpaceManipulatorEnv(), base_controller=ctrl)
        env.reset(seed=0)
        for t in range(50):
            _, _, _, _, info = env.step(np.array([0.6, 0.4, 0, 0, 0, 0]) if t < 8 else np.zeros(6))
        errs[name] = info["e_att"]
    assert errs["pid"] < 0.8 * errs["none"]


def test_expert_config_is_plain_data_and_parts_can_be_off():
    expert = paper_prior(2, arm=False)
    assert expert.agents == ("base",)
    cfg = expert.to_config()
    import json

    rebuilt = make_expert(json.loads(json.dumps(cfg)), n_envs=2)
    assert isinstance(rebuilt, CompositeExpert) and rebuilt.agents == ("base",)
    out = rebuilt.act([{"base_euler": np.zeros(3)}] * 2)
    assert set(out) == {"base"} and out["base"].shape == (2, 3)
    with pytest.raises(ValueError, match="cannot be imported"):
        make_expert({"class": "nowhere.Expert"})
    with pytest.raises(ValueError, match="acts for"):
        CompositeExpert(1, experts={"manipulator": PIDExpert(1)})
    with pytest.raises(ValueError, match="one info per env"):
        rebuilt.act([{}])


def test_rrt_prior_plans_on_the_observed_target_and_replans_as_its_error_fades():
    """Under a target position observation error the prior plans for the target the agents
    see (not the hidden true one), re-plans as the error fades, and ends on the true target's
    goal; in the nominal task it plans once."""
    env = SpaceManipulatorEnv(backend="momentum", target_pos_obs_error=0.1, obs_error_steps=5)
    expert = RRTStarArmExpert(n_envs=1, checker="geometry")
    _, info = env.reset(seed=2)
    assert np.linalg.norm(info["observed_target_pos"] - info["target_pos"]) > 0.09
    expert.reset(0, info)
    pos, _ = forward_kinematics(expert.goals[0])
    np.testing.assert_allclose(pos + np.array(model.MOUNT_POS), info["observed_target_pos_base"], atol=1e-5)
    assert np.linalg.norm(pos + np.array(model.MOUNT_POS) - info["target_pos_base"]) > 0.09
    for _ in range(8):
        a = expert.act([info])["manipulator"][0]
        _, _, _, _, info = env.step({"manipulator": a, "base": np.zeros(3)})
    expert.act([info])
    assert expert.status[0]["replans"] == 5  # steps 1-5: the error shrinks by 0.02 m a step, then it is gone
    np.testing.assert_allclose(info["observed_target_pos"], info["target_pos"])
    pos, rot = forward_kinematics(expert.goals[0])  # planned from the bus frame at the last re-plan
    assert np.linalg.norm(pos + np.array(model.MOUNT_POS) - info["target_pos_base"]) < 0.02
    env.close()

    nominal = SpaceManipulatorEnv(backend="momentum")
    _, info = nominal.reset(seed=2)
    np.testing.assert_array_equal(info["observed_target_pos_base"], info["target_pos_base"])
    expert.reset(0, info)
    for _ in range(10):
        _, _, _, _, info = nominal.step({"manipulator": expert.act([info])["manipulator"][0], "base": np.zeros(3)})
    assert expert.status[0]["replans"] == 0
    # a state saved before re-planning existed resumes (its episodes are not re-planned)
    state = expert.get_state()
    del state["planned_for"]
    expert.set_state(state)
    assert expert.planned_for == [None]
    expert.act([info])
    assert expert.status[0]["replans"] == 0
    with pytest.raises(ValueError, match="replan_ori_tol must be a finite number > 0"):
        RRTStarArmExpert(n_envs=1, replan_ori_tol=0)
    nominal.close()
    expert.close()


def test_closed_loop_prior_replans_as_the_bus_turns_and_lands_nearer_the_target():
    """replan_frame="bus": in the nominal task the target moves in the bus frame as the bus turns
    under the arm, so the prior re-plans and ends nearer the target than the paper's open-loop
    plan on the same episodes; a re-plan that finds no IK solution keeps the plan it had."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    n, final = 8, {}
    for frame in ("inertial", "bus"):
        venv = SpaceManipulatorVecEnv(n, episode_steps=40)
        venv.seed(0)
        venv.reset()
        infos = venv.reset_infos
        expert = paper_prior(n, checker="geometry", replan_frame=frame)
        for i, info in enumerate(infos):
            expert.reset(i, info)
        for _ in range(40):
            a = expert.act(infos)
            _, _, _, infos = venv.step([{k: v[i] for k, v in a.items()} for i in range(n)])
        replans = [s["replans"] for s in expert.parts["manipulator"].status]
        final[frame] = np.mean([i["episode_metrics"]["ape"] for i in infos])
        assert (max(replans) == 0) if frame == "inertial" else (min(replans) > 0)
        expert.close()
        venv.close()
    assert final["bus"] < 0.5 * final["inertial"]

    arm = RRTStarArmExpert(n_envs=1, checker="geometry", replan_frame="bus")
    env = SpaceManipulatorEnv(backend="momentum")
    _, info = env.reset(seed=0)
    arm.reset(0, info)
    ref, goal = arm.refs[0], arm.goals[0]
    away = dict(info, observed_target_pos_base=np.array([0.0, -0.4, 3.0]))  # out of reach
    arm.act([away])
    assert arm.status[0]["replans"] == 1 and arm.status[0]["replan_failures"] == 1
    assert arm.refs[0] is ref and arm.goals[0] is goal  # the plan it had
    with pytest.raises(ValueError, match="replan_frame must be one of"):
        RRTStarArmExpert(n_envs=1, replan_frame="body")
    arm.close()
    env.close()
