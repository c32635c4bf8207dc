"""The attitude-aware goal configuration (``goal_choice="attitude"``, beyond the paper): the
straight-path attitude measure, its compiled twin, and the env, relabeller, prior and commands
that pick by it."""

import numpy as np
import pytest

from envs.space_manipulator import kernels, model
from envs.space_manipulator.env import SpaceManipulatorEnv
from envs.space_manipulator.kinematics import analytic_ik, ik_candidates
from envs.space_manipulator.momentum import MomentumBackend, attitude_costs, goal_order, pick_goal, straight_path_attitude
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp.experts.rrt import RRTStarArmExpert

HOME = np.asarray(model.HOME_JOINT_ANGLES, float)


def _rotation_angle(quat):
    return 2 * np.arccos(min(1.0, abs(float(quat[3])) / float(np.linalg.norm(quat))))


def test_the_compiled_measure_equals_the_numpy_one():
    rng = np.random.default_rng(3)
    q1 = HOME + rng.uniform(-3, 3, (40, 6))
    out = np.empty(40)
    kernels.straight_path_attitude(HOME, q1, 10, out)
    np.testing.assert_allclose(out, straight_path_attitude(HOME, q1, 10), rtol=0, atol=1e-12)
    np.testing.assert_allclose(attitude_costs(HOME, q1), out, rtol=0, atol=0)
    assert out.min() > 0.005  # a real motion: the bus turns


@pytest.mark.parametrize("seed", [0, 1])
def test_the_measure_is_the_bus_rotation_the_momentum_backend_simulates(seed):
    # the backend integrates L = I w + H qdot (L = 0 from rest, no torque) by RK4 over 100
    # substeps per control step; moving straight at constant speed it must leave the bus turned
    # by the path integral the measure computes, whatever the speed
    rng = np.random.default_rng(seed)
    q1 = HOME + rng.uniform(-1.4, 1.4, 6)
    for steps in (15, 30):
        backend = MomentumBackend(1, contacts=False)
        backend.reset(0, HOME)
        qdot = ((q1 - HOME) / (steps * backend.control_dt))[None]
        for _ in range(steps):
            backend.step(qdot, np.zeros((1, 3)))
        np.testing.assert_allclose(backend.state()["q"][0], q1, atol=1e-9)
        simulated = _rotation_angle(backend.state()["bus_quat"][0])
        assert simulated > 0.01
        assert straight_path_attitude(HOME, q1[None], 80)[0] == pytest.approx(simulated, rel=2e-3)
        assert straight_path_attitude(HOME, q1[None], 10)[0] == pytest.approx(simulated, rel=2e-2)


def _free_candidates(pos_rel, rot, q0):
    from envs.space_manipulator import collision

    q, ok = analytic_ik(pos_rel[None], rot[None])
    cands = ik_candidates(q[0], ok[0], q0)
    free = ~collision.in_collision(np.stack(cands))
    return [c for c, f in zip(cands, free) if f]


def test_the_env_picks_the_least_turning_free_solution_and_the_relabeller_and_prior_pick_the_same():
    n = 24
    near = SpaceManipulatorVecEnv(n, goal_joint_obs=True)
    att = SpaceManipulatorVecEnv(n, goal_joint_obs=True, goal_choice="attitude")
    near.seed(5), att.seed(5)
    near.reset()
    obs_att = att.reset()
    np.testing.assert_array_equal(near.core.target_pos0, att.core.target_pos0)  # the same targets: only the choice differs
    relabeller = att.relabeller
    prior = RRTStarArmExpert(1, checker="geometry", goal_choice="attitude")
    origin = np.array(model.MOUNT_POS)
    differ = 0
    for i in range(n):
        cands = _free_candidates(att.core.target_pos0[i] - origin, att.core.target_rot0[i], HOME)
        cost = straight_path_attitude(HOME, np.stack(cands), 10)
        np.testing.assert_array_equal(near.core.goal[i], cands[0])  # the default: nearest, as before
        np.testing.assert_array_equal(att.core.goal[i], cands[int(np.argmin(cost))])
        np.testing.assert_allclose(obs_att["manipulator"][i, -6:], att.core.goal[i] - HOME, atol=1e-6)  # what the arm observes
        np.testing.assert_array_equal(
            relabeller.goal_configuration(att.core.target_pos0[i] - origin, att.core.target_rot0[i], HOME), att.core.goal[i])
        # the prior reads the target from its info (bus frame, as a quaternion): the same solution to round-off
        np.testing.assert_allclose(prior.goal_configuration(att.reset_infos[i], HOME), att.core.goal[i], rtol=0, atol=1e-9)
        differ += not np.array_equal(near.core.goal[i], att.core.goal[i])
        assert cost.min() <= cost[0]
    assert differ >= 3, "the two rules should disagree on some of 24 targets"


def test_the_pybullet_env_applies_the_same_rule():
    env = SpaceManipulatorEnv(backend="pybullet", goal_joint_obs=True, goal_choice="attitude")
    vec = SpaceManipulatorVecEnv(1, goal_joint_obs=True, goal_choice="attitude")
    _, info = env.reset(seed=2)
    vec.seed(2)
    vec.reset()
    np.testing.assert_allclose(info["goal_joint_angles"], vec.core.goal[0], atol=1e-12)
    env.close()


def test_pick_goal_rules():
    cands = [HOME + 1.0, HOME - 0.2, HOME + np.array([0, 0, 0, 0, 0, 0.3])]
    assert pick_goal(HOME, [], "attitude") is None
    assert pick_goal(HOME, cands, "nearest") is cands[0]
    cost = straight_path_attitude(HOME, np.stack(cands))
    assert pick_goal(HOME, cands, "attitude") is cands[int(np.argmin(cost))]


def test_the_reach_rule_picks_among_the_goals_within_reach_and_falls_back_when_none_is():
    """``attitude:T:R``: a least-turning goal farther than R on some joint is not picked where a
    goal within reach exists; with none within reach the rule is ``attitude:T``'s; a planner tries
    the goals within reach first (in the rule's order), then the others as given."""
    far_turn = HOME + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.4])  # near, turns the bus (a wrist roll)
    # two goals within 1.4 rad that turn the bus by ~0.13 rad, one 4.7 rad out that turns it by ~0.05
    cands = [HOME + np.array([0.2, -1.4, -0.9, -0.2, 0.1, -1.1]), HOME + np.array([1.4, -1.4, -1.3, -1.4, 0.5, -0.8]),
             HOME + np.array([-0.3, -4.7, 1.3, 1.1, 1.1, 0.5])]
    cost = straight_path_attitude(HOME, np.stack(cands))
    assert np.argmin(cost) == 2 and cost[2] < cost[:2].min() - 0.05, cost  # the premise: the rule without reach picks the far one
    assert pick_goal(HOME, cands, "attitude") is cands[2]
    within = int(np.argmin(cost[:2]))
    assert pick_goal(HOME, cands, "attitude:0:4") is cands[within]
    np.testing.assert_array_equal(goal_order(HOME, np.stack(cands), "attitude:0:4"), [within, 1 - within, 2])
    assert pick_goal(HOME, cands, "attitude:0:5") is cands[2]  # 4.7 rad is within 5
    # none within reach (both farther than 1 rad): the rule among all of them
    np.testing.assert_array_equal(goal_order(HOME, np.stack(cands[1:]), "attitude:0:1"), goal_order(HOME, np.stack(cands[1:]), "attitude"))
    assert pick_goal(HOME, cands[1:], "attitude:0:1") is cands[2]
    assert pick_goal(HOME, cands, f"attitude:{cost[0] + 1}:4") is cands[0]  # the nearest turns less than T: kept
    assert pick_goal(HOME, [far_turn], "attitude:0:5") is far_turn
    for choice in ("attitude:0.06", "attitude"):  # without R: the order is the earlier rule's
        order = goal_order(HOME, np.stack(cands), choice)
        kind_t = 0.06 if choice != "attitude" else 0.0
        expect = np.arange(3) if cost[0] < kind_t else np.argsort(cost, kind="stable")
        np.testing.assert_array_equal(order, expect)


@pytest.mark.parametrize("bad", ["attitude:0.06:0", "attitude:0.06:-1", "attitude:0.06:nan", "attitude:0.06:5:1", "attitude::5"])
def test_a_bad_reach_is_refused_by_name(bad):
    with pytest.raises(ValueError, match=r"'attitude:T:R' with R > 0"):
        SpaceManipulatorVecEnv(1, goal_choice=bad)


@pytest.mark.parametrize("make", [
    lambda: SpaceManipulatorVecEnv(1, goal_choice="least"),
    lambda: SpaceManipulatorEnv(backend="momentum", goal_choice=None),
    lambda: RRTStarArmExpert(1, checker="geometry", goal_choice="Attitude"),
    lambda: SpaceManipulatorVecEnv(1, goal_choice="attitude:"),
    lambda: SpaceManipulatorVecEnv(1, goal_choice="attitude:-0.1"),
    lambda: SpaceManipulatorVecEnv(1, goal_choice="attitude:nan"),
    lambda: SpaceManipulatorVecEnv(1, goal_choice="attitude:x"),
])
def test_bad_goal_choice_is_refused_by_name(make):
    with pytest.raises(ValueError, match=r"goal_choice must be 'nearest', 'attitude' or 'attitude:T' with T >= 0"):
        make()


def test_the_threshold_rule_keeps_the_nearest_goal_below_t_and_the_least_turning_above():
    """``attitude:T``: per target, the nearest free solution where its straight path turns the bus
    by less than T, else the least-turning one — in the env, the relabeller and the prior alike."""
    n, t = 24, 0.05
    near = SpaceManipulatorVecEnv(n)
    att = SpaceManipulatorVecEnv(n, goal_choice="attitude")
    mid = SpaceManipulatorVecEnv(n, goal_choice=f"attitude:{t}")
    for env in (near, att, mid):
        env.seed(5)
        env.reset()
    prior = RRTStarArmExpert(1, checker="geometry", goal_choice=f"attitude:{t}")
    relabeller = mid.relabeller
    origin = np.array(model.MOUNT_POS)
    kept = switched = 0
    for i in range(n):
        turn = straight_path_attitude(HOME, near.core.goal[i][None], 10)[0]
        expect = near.core.goal[i] if turn < t else att.core.goal[i]
        np.testing.assert_array_equal(mid.core.goal[i], expect)
        np.testing.assert_array_equal(
            relabeller.goal_configuration(mid.core.target_pos0[i] - origin, mid.core.target_rot0[i], HOME), expect)
        np.testing.assert_allclose(prior.goal_configuration(mid.reset_infos[i], HOME), expect, rtol=0, atol=1e-9)
        differ = not np.array_equal(near.core.goal[i], att.core.goal[i])
        kept += differ and turn < t
        switched += differ and turn >= t
    assert kept >= 1 and switched >= 1, "24 targets should hold both cases of the rule"
    # T = 0 is the least-turning rule itself
    cands = [HOME + 1.0, HOME - 0.2]
    assert pick_goal(HOME, cands, "attitude:0") is pick_goal(HOME, cands, "attitude") is cands[1]


def test_the_commands_take_the_threshold_rule_and_refuse_bad_ones(capsys):
    from sb3_dacmp import train

    with pytest.raises(SystemExit):
        train.main(["--name", "x", "--goal-choice", "attitude:-1"])
    assert "'attitude:T' with T >= 0" in capsys.readouterr().err


def test_commands_refuse_a_goal_choice_that_would_change_nothing(capsys):
    from sb3_dacmp import evaluate, train

    with pytest.raises(SystemExit):
        train.main(["--name", "x", "--goal-choice", "attitude", "--expert", "gjm"])
    assert "applies to the RRT* priors" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--expert", "gjm", "--goal-choice", "attitude", "--episodes", "1"])
    assert "does neither" in capsys.readouterr().err


def test_the_analysis_regenerates_an_evaluations_targets_and_bins_its_episodes():
    from sb3_dacmp.analysis.goal_attitude import binned, episode_goals

    goals = episode_goals(6, seed=4, n_envs=2, backend="pybullet")
    # what an evaluation's env 1 (seed 4 + 1) meets: whole episodes of random actions between resets
    env = SpaceManipulatorEnv(backend="pybullet")
    rng = np.random.default_rng(0)
    seen = []
    env.reset(seed=5)
    for _ in range(3):
        seen.append(env.unwrapped.core.target_pos0[0].copy())
        done = False
        while not done:
            _, _, term, trunc, _ = env.step({k: rng.uniform(s.low, s.high).astype(np.float32) for k, s in env.action_space.items()})
            done = term or trunc
        env.reset()
    env.close()
    np.testing.assert_array_equal(goals["target_pos"][3:], np.stack(seen))
    assert (goals["best_attitude"] <= goals["goal_attitude"] + 1e-12).all()
    records = [{"success": 1.0, "collision": 0.0, "ape": 0.01, "aoe": 0.01, "abae": 0.01}] * 5 + [
        {"success": 0.0, "collision": 0.0, "ape": 0.01, "aoe": 0.01, "abae": 0.09}]
    rows = binned(np.array([0.01, 0.02, 0.04, 0.06, 0.06, 0.09]), np.array([0.01, 0.01, 0.02, 0.04, 0.06, 0.06]), records)
    assert [r["episodes"] for r in rows] == [2, 1, 2, 1]
    assert [r["least_turning_episodes"] for r in rows] == [3, 1, 2, 0]
    assert rows[3]["success"] == 0.0 and rows[3]["attitude_alone"] == 1.0 and rows[0]["success"] == 1.0


def test_goal_choice_changes_the_goal_shown_not_the_episode():
    """The same seed and actions give the same episode with either rule (the targets, the paper's
    41 entries, the base's observation, rewards and errors), so evaluations pair episode by episode
    (sb3_dacmp.analysis.paired)."""
    near = SpaceManipulatorEnv(backend="momentum", episode_steps=6, goal_joint_obs=True)
    att = SpaceManipulatorEnv(backend="momentum", episode_steps=6, goal_joint_obs=True, goal_choice="attitude")
    rng = np.random.default_rng(2)
    shown_differ = False
    for seed in range(4):
        obs, info = att.reset(seed=seed)
        ref, ref_info = near.reset(seed=seed)
        shown_differ |= not np.allclose(obs["manipulator"][41:], ref["manipulator"][41:])
        for _ in range(6):
            np.testing.assert_array_equal(obs["manipulator"][:41], ref["manipulator"][:41])
            np.testing.assert_array_equal(obs["base"], ref["base"])
            assert info["e_pos"] == ref_info["e_pos"] and info["e_att"] == ref_info["e_att"]
            a = {"manipulator": rng.uniform(-1, 1, 6), "base": rng.uniform(-1, 1, 3)}
            obs, r, *_, info = att.step(a)
            ref, r_ref, *_, ref_info = near.step(a)
            assert r == r_ref and info["rewards"] == ref_info["rewards"]
    assert shown_differ, "on some of these targets the two rules should show different goals"
    from sb3_dacmp.analysis.paired import _env

    base = {"config": {"env_kwargs": {"backend": "pybullet", "goal_joint_obs": True}}}
    variant = {"config": {"env_kwargs": {"backend": "pybullet", "goal_joint_obs": True, "goal_choice": "attitude"}}}
    assert _env(base) == _env(variant)


def test_paired_rules_split_episodes_by_whether_the_rules_agree_and_mix_by_threshold():
    from sb3_dacmp.analysis.goal_attitude import paired_rules

    q = np.zeros((4, 6))
    best = q.copy()
    best[2:] += 0.5  # episodes 2 and 3: the least-turning goal is another solution
    goals = {"goal": q, "best": best, "goal_attitude": np.array([0.01, 0.09, 0.04, 0.07])}
    nearest = [{"success": s} for s in (True, False, False, False)]
    attitude = [{"success": s} for s in (False, True, True, True)]
    res = paired_rules(goals, nearest, attitude, thresholds=(0.05,))
    assert res["same_goal"] == {"episodes": 2, "nearest": 0.5, "attitude": 0.5}
    assert res["other_goal"] == {"episodes": 2, "nearest": 0.0, "attitude": 1.0}
    # T = 0.05 switches episode 3 only (episode 1 has one goal, episode 2 turns the bus 0.04):
    # mixed = nearest's (True, False, False) + attitude's (True) over 4
    assert res["rules"] == [{"threshold": 0.05, "switched": 1, "nearest_on_switched": 0.0, "attitude_on_switched": 1.0,
                             "mixed": 0.5}]
    with pytest.raises(ValueError, match="episodes"):
        paired_rules(goals, nearest[:3], attitude)


def test_a_model_records_its_goal_choice_and_evaluation_takes_it_unless_told_otherwise(tmp_path):
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO
    from sb3_dacmp.evaluation import model_env_kwargs

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2, goal_joint_obs=True, goal_choice="attitude:0.06"), n_steps=8,
                    batch_size=8, guidance="none", seed=0)
    assert model.env_options == {"goal_choice": "attitude:0.06", "observation": ["goal_joints"]}
    model.save(tmp_path / "m")
    loaded = DualPPO.load(tmp_path / "m", device="cpu")
    assert loaded.env_options == {"goal_choice": "attitude:0.06", "observation": ["goal_joints"]}
    assert model_env_kwargs(loaded, {"backend": "momentum"}) == {"backend": "momentum", "observation": ["goal_joints"],
                                                                  "goal_choice": "attitude:0.06"}
    assert model_env_kwargs(loaded, {"goal_choice": "nearest"})["goal_choice"] == "nearest"  # given: kept
    # a model saved before DualPPO recorded them says nothing, whatever env it is loaded with
    loaded.__dict__.pop("env_options")
    loaded.save(tmp_path / "old")
    old = DualPPO.load(tmp_path / "old", env=SpaceManipulatorVecEnv(2, goal_joint_obs=True, goal_choice="attitude"), device="cpu")
    assert old.env_options is None and "goal_choice" not in model_env_kwargs(old)
