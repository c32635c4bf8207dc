"""The optimiser fallback (sb3_dacmp/experts/fallback.py): which episodes its gate hands over, that
only their actions are replaced, and that a handed-over episode of a model's evaluation is the
trajectory optimiser's own evaluation of that episode."""

import json

import numpy as np
import pytest

from envs.space_manipulator import momentum
from envs.space_manipulator.env import SpaceManipulatorEnv
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp.experts.base import ExpertPolicy
from sb3_dacmp.experts.fallback import OptimiserFallback

SHORT = 15  # control steps of the end-to-end episodes (one solver build for them)


class Scripted(ExpertPolicy):
    """Stands in for the optimiser: a constant action per env, counting its resets."""

    agents = ("manipulator", "base")

    def __init__(self, n_envs):
        super().__init__(n_envs)
        self.plans = [None] * n_envs
        self.resets = [0] * n_envs

    def _reset(self, i, info):
        self.plans[i] = np.full((3, 9), 0.5 + i)
        self.resets[i] += 1

    def _act(self, infos):
        arm = np.array([np.full(6, 0.0 if p is None else p[0, 0]) for p in self.plans])
        return {"manipulator": arm, "base": -arm[:, :3]}


def _reset_infos(n, goal_choice="nearest"):
    env = SpaceManipulatorEnv(backend="momentum", goal_choice=goal_choice)
    infos = []
    for k in range(n):
        env.set_episode_seeds(5, k, 100000)
        infos.append(env.reset()[1])
    env.close()
    return infos


@pytest.mark.parametrize("bad", [-0.01, float("nan"), "0.07", True, None])
def test_gate_must_be_a_rotation(bad):
    with pytest.raises(ValueError, match="gate"):
        OptimiserFallback(1, gate=bad)


def test_replan_every_must_be_a_count_and_unknown_keywords_are_refused():
    with pytest.raises(ValueError, match="replan_every"):
        OptimiserFallback(1, replan_every=-1)
    with pytest.raises(ValueError, match=r"unknown keyword\(s\) \['gait'\]"):
        OptimiserFallback(1, gait=0.07)
    assert OptimiserFallback(1, goals=1, margin=0.4).config() == {"gate": 0.07, "replan_every": 0, "goals": 1, "margin": 0.4}


def test_gate_hands_over_exactly_the_episodes_whose_forecast_reaches_it():
    infos = [i for i in _reset_infos(6) if i["goal_joint_angles"] is not None]
    assert len(infos) >= 3
    forecasts = [OptimiserFallback.forecast_of(i) for i in infos]
    for info, f in zip(infos, forecasts):  # the compiled forecast is the NumPy straight-path rotation
        ref = momentum.path_attitude(info["joint_angles"] + np.linspace(0, 1, 11)[None, :, None]
                                     * (np.asarray(info["goal_joint_angles"]) - info["joint_angles"])[None, None])[0]
        assert f == pytest.approx(ref, abs=1e-9)
    assert np.ptp(forecasts) > 1e-3, "the episodes' forecasts must differ for the gate to tell them apart"
    gate = float(np.median(forecasts))
    fb = OptimiserFallback(len(infos), gate=gate)
    fb._expert = Scripted(len(infos))
    handed = [fb.reset(k, info) for k, info in enumerate(infos)]
    assert handed == [f >= gate for f in forecasts]
    assert fb._expert.resets == [int(h) for h in handed]
    no_goal = dict(infos[0], goal_joint_angles=None, observed_goal_joint_angles=None)
    assert OptimiserFallback.forecast_of(no_goal) == float("inf")  # nothing to walk to: the optimiser's


def test_the_goal_the_agents_see_is_the_one_gated():
    info = _reset_infos(1)[0]
    seen = dict(info, observed_goal_joint_angles=np.asarray(info["joint_angles"]) + 0.01)
    assert OptimiserFallback.forecast_of(seen) < 1e-3 < OptimiserFallback.forecast_of(info)


def test_only_handed_over_rows_are_replaced_and_a_plan_does_not_outlive_its_episode():
    fb = OptimiserFallback(3, gate=0.0)
    fb._expert = Scripted(3)
    fb.active[:] = [True, False, True]
    fb._expert.plans = [np.full((3, 9), 0.5), None, np.full((3, 9), 2.5)]
    model = {"manipulator": np.arange(18.0).reshape(3, 6), "base": np.arange(9.0).reshape(3, 3)}
    out = fb.override(model, [{}] * 3)
    np.testing.assert_array_equal(out["manipulator"][1], model["manipulator"][1])
    np.testing.assert_array_equal(out["base"][1], model["base"][1])
    np.testing.assert_array_equal(out["manipulator"][[0, 2]], [[0.5] * 6, [2.5] * 6])
    np.testing.assert_array_equal(out["base"][[0, 2]], [[-0.5] * 3, [-2.5] * 3])
    assert model["manipulator"][0, 0] == 0.0, "the model's own array must not be written"
    fb.gate = 1e9  # the next episode of env 0 is not handed over: its old plan must go
    fb.reset(0, _reset_infos(1)[0])
    assert not fb.active[0] and fb._expert.plans[0] is None


def test_a_handed_over_episode_is_the_optimisers_own_evaluation():
    pytest.importorskip("casadi")
    from sb3_dacmp import DualPPO
    from sb3_dacmp.evaluation import evaluate_expert, evaluate_model

    env_kwargs = {"backend": "momentum", "episode_steps": SHORT}
    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(1, episode_steps=SHORT), n_steps=8, batch_size=8, seed=0)
    plan = {"goals": 1, "episode_steps": SHORT}
    ours = evaluate_model(model, 2, seed=3, n_envs=1, env_kwargs=env_kwargs, workers=False, fallback={"gate": 0.0, **plan})
    alone = evaluate_expert(2, 3, 1, env_kwargs, plan, kind="trajopt", workers=False)
    assert ours["fallback"]["episodes_handed"] == 1.0
    for a, b in zip(ours["per_episode"], alone["per_episode"]):
        assert a["fallback"] and a["fallback_plan"] == b["planning_status"]
        for key in ("success", "collision", "ape", "aoe", "abae"):
            assert a[key] == pytest.approx(b[key], abs=1e-12), key
    never = evaluate_model(model, 2, seed=3, n_envs=1, env_kwargs=env_kwargs, workers=False, fallback={"gate": 1e9, **plan})
    plain = evaluate_model(model, 2, seed=3, n_envs=1, env_kwargs=env_kwargs, workers=False)
    assert never["fallback"]["episodes_handed"] == 0.0
    assert [r["ape"] for r in never["per_episode"]] == [r["ape"] for r in plain["per_episode"]]
    assert [r["ape"] for r in ours["per_episode"]] != [r["ape"] for r in plain["per_episode"]]


@pytest.mark.parametrize("argv, words", [
    (["--expert", "rrt", "--fallback-gate", "0.07"], "--expert evaluates an expert alone"),
    (["--model", "reference", "--fallback-replan-every", "10"], "needs --fallback-gate"),
    (["--model", "reference", "--fallback-gate", "-1"], "gate must be"),
])
def test_the_evaluation_command_refuses_a_fallback_it_cannot_use(argv, words, capsys):
    from sb3_dacmp.evaluate import main

    with pytest.raises(SystemExit):
        main(argv + ["--episodes", "1"])
    assert words in capsys.readouterr().err


def test_robust_points_records_the_fallback_and_keeps_tables_of_other_settings_apart(tmp_path):
    from benchmarks import robust_points
    from sb3_dacmp import DualPPO

    DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=1, guidance="none",
            her_updates=0, seed=0).save(tmp_path / "m.zip")
    out = tmp_path / "points.json"
    argv = ["--model", str(tmp_path / "m.zip"), "--episodes", "2", "--n-envs", "1", "--seed", "5", "--json", str(out), "--only", "nominal"]
    assert robust_points.main(argv) == 0
    plain = json.loads(out.read_text())["points"][0]
    assert robust_points.main(argv + ["--fallback-gate", "1e9"]) == 0  # another setting: the table starts again
    table = json.loads(out.read_text())
    assert table["fallback"]["gate"] == 1e9 and len(table["points"]) == 1
    row = table["points"][0]
    assert row["fallback"]["episodes_handed"] == 0.0 and row["fallback"]["asr_handed"] is None
    assert (row["ASR"], row["APE"]) == (plain["ASR"], plain["APE"])  # nothing handed over: the model's own episodes
    with pytest.raises(SystemExit):
        robust_points.main(argv + ["--fallback-replan-every", "5"])


def test_decision_cost_times_the_decision_apart_from_the_step_and_reads_the_optimisers_times(tmp_path, capsys):
    from benchmarks import decision_cost
    from sb3_dacmp import DualPPO

    DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=1, guidance="none",
            her_updates=0, seed=0).save(tmp_path / "m.zip")
    records = {"per_episode": [{"fallback": True, "fallback_planning_time": t} for t in (2.0, 4.0, 9.0)]
               + [{"fallback": False}]}
    (tmp_path / "fb.json").write_text(json.dumps(records))
    assert decision_cost.main(["--model", str(tmp_path / "m.zip"), "--episodes", "1", "--fallback-json", str(tmp_path / "fb.json")]) == 0
    out = capsys.readouterr().out
    assert "50 control steps of 1 PyBullet episodes" in out
    assert "3 handed-over episodes, planning median 4.0 s" in out


def test_the_replay_command_hands_the_flagged_episodes_over_too(capsys):
    from sb3_dacmp import DualPPO
    from sb3_dacmp.enjoy import main as enjoy_main
    from sb3_dacmp.enjoy import replay_policy

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=1, guidance="none",
                    her_updates=0, seed=0)
    env = SpaceManipulatorEnv(backend="momentum", episode_steps=6)
    fb = OptimiserFallback(1, gate=0.0)
    fb._expert = Scripted(1)
    env, policy = replay_policy(env, model, deterministic=True, fallback=fb)
    obs, info = env.reset(seed=3)
    assert OptimiserFallback.forecast_of(info) >= 0.0
    for _ in range(6):
        action = policy(obs, info)
        np.testing.assert_array_equal(action["manipulator"], np.full(6, 0.5))  # the scripted optimiser's, not the model's
        obs, _, terminated, truncated, info = env.step(action)
    assert fb._expert.resets == [1]
    with pytest.raises(SystemExit):
        enjoy_main(["--model", "reference", "--fallback-gate", "-1"])
    assert "gate must be" in capsys.readouterr().err


@pytest.mark.parametrize("bad", [0.0, -0.1, float("inf"), "0.05", True])
def test_target_tolerance_must_be_positive_and_needs_a_gate(bad):
    from sb3_dacmp.experts.fallback import fallback_from_flags

    with pytest.raises(ValueError, match="target_tolerance"):
        OptimiserFallback(1, target_tolerance=bad)
    with pytest.raises(ValueError, match="--fallback-target-tolerance needs --fallback-gate"):
        fallback_from_flags(None, 0, 0.05)
    with pytest.raises(ValueError, match="on_target_motion needs target_tolerance"):
        OptimiserFallback(1, on_target_motion="replan")
    with pytest.raises(ValueError, match="on_target_motion must be one of"):
        OptimiserFallback(1, target_tolerance=0.05, on_target_motion="replant")
    with pytest.raises(ValueError, match="use one or the other"):
        OptimiserFallback(1, replan_every=10, target_tolerance=0.05, on_target_motion="replan")
    assert fallback_from_flags(0.07, 0, 0.05) == {"gate": 0.07, "replan_every": 0, "target_tolerance": 0.05,
                                                  "on_target_motion": "hand_back"}
    assert "target_tolerance" not in fallback_from_flags(0.07)  # the open-loop fallback's config is unchanged


class Replanning(Scripted):
    """The scripted optimiser, recording the re-solves it is asked for."""

    def __init__(self, n_envs):
        super().__init__(n_envs)
        self.steps = [0] * n_envs
        self.replans = []

    def _reset(self, i, info):
        super()._reset(i, info)
        self.plans[i] = np.full((50, 9), 0.5)

    def _replan(self, i, info, k, spin=None):
        self.replans.append((k, np.array(spin)))


def _run_watched(run, fb, env):
    handed, sent = run(fb, env)
    assert handed
    return sent


@pytest.mark.parametrize("scenario, first_back", [
    # spin: the observed target turns by 0.2 rad/s x 0.1 s = 0.02 rad a step, so by more than 0.05 rad at step 3
    ({"target_spin": 0.2}, 3),
    # a 0.21 m observation error fading linearly to zero at step 30: 0.007 m a step, more than 0.05 m at step 8
    ({"target_pos_obs_error": 0.21}, 8),
    ({}, None),  # a target that stays put: the optimiser keeps the episode to its end
])
def test_an_episode_goes_back_to_the_model_when_its_observed_target_moves(scenario, first_back, fallback_episode):
    env = SpaceManipulatorEnv(backend="momentum", **scenario)
    fb = OptimiserFallback(1, gate=0.0, target_tolerance=0.05)
    fb._expert = Scripted(1)
    sent = _run_watched(fallback_episode, fb, env)
    status = fb.status(0)
    assert status["fallback"], "handed over at reset, whatever came after"
    assert status["fallback_handed_back"] == first_back
    optimiser_steps = len(sent) if first_back is None else first_back
    assert sent[:optimiser_steps] == [0.5] * optimiser_steps  # the (scripted) optimiser's until then
    assert sent[optimiser_steps:] == [-0.25] * (len(sent) - optimiser_steps)  # the model's from then on
    assert fb._expert.plans[0] is None or first_back is None
    assert fb.reset(0, env.reset(seed=5)[1]) and fb.status(0)["fallback_handed_back"] is None  # a new episode starts over


def test_a_spinning_target_is_replanned_once_on_the_course_its_observations_show(fallback_episode):
    """The re-solve at the first step the target has turned too far is given the target's rate of
    turn read off the observations (the scenario's own spin, to round-off); the course it then aims
    at is where the target goes, so no further re-solve is asked for."""
    env = SpaceManipulatorEnv(backend="momentum", target_spin=0.2)
    fb = OptimiserFallback(1, gate=0.0, target_tolerance=0.05, on_target_motion="replan", check_replans=False)
    fb._expert = Replanning(1)
    sent = _run_watched(fallback_episode, fb, env)
    true_spin = env.core.sc.spin_axis[0] * 0.2
    assert [k for k, _ in fb._expert.replans] == [3]
    np.testing.assert_allclose(fb._expert.replans[0][1], true_spin, atol=1e-9)
    assert sent == [0.5] * len(sent)  # the optimiser's to the end
    assert fb.status(0)["fallback_motion_replans"] == 1


@pytest.mark.parametrize("scenario, replans, back", [({"target_spin": 0.2}, [3], None), ({"target_pos_obs_error": 0.21}, [], 8)])
def test_replan_turn_re_solves_a_turn_and_hands_a_shift_back(scenario, replans, back, fallback_episode):
    env = SpaceManipulatorEnv(backend="momentum", **scenario)
    fb = OptimiserFallback(1, gate=0.0, target_tolerance=0.05, on_target_motion="replan_turn", check_replans=False)
    fb._expert = Replanning(1)
    _run_watched(fallback_episode, fb, env)
    assert [k for k, _ in fb._expert.replans] == replans
    status = fb.status(0)
    assert (status["fallback_handed_back"], status["fallback_motion_replans"]) == (back, len(replans))


@pytest.mark.parametrize("touches", [True, False])
def test_a_re_solved_plan_that_touches_in_the_model_check_is_not_executed(touches, monkeypatch, fallback_episode):
    from sb3_dacmp.experts import trajopt

    checked = []

    def check(x0, com0, controls, pos, rot, **kw):
        checked.append(len(controls))
        return {"collision": touches}

    monkeypatch.setattr(trajopt, "check_plan", check)
    env = SpaceManipulatorEnv(backend="momentum", target_spin=0.2)
    fb = OptimiserFallback(1, gate=0.0, target_tolerance=0.05, on_target_motion="replan")
    fb._expert = Replanning(1)
    sent = _run_watched(fallback_episode, fb, env)
    assert checked == [50 - 3]  # the re-solve at step 3, over the steps left
    status = fb.status(0)
    assert status["fallback_handed_back"] == (3 if touches else None)
    assert sent[3:] == [-0.25 if touches else 0.5] * (len(sent) - 3)
    with pytest.raises(ValueError, match="check_replans=False has no effect"):
        OptimiserFallback(1, target_tolerance=0.05, check_replans=False)


def test_a_turning_course_is_the_spinning_targets_own():
    from envs.space_manipulator.kinematics import axis_angle_to_matrix
    from sb3_dacmp.experts.trajopt import turned_course

    rng = np.random.default_rng(0)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    rot0 = axis_angle_to_matrix(rng.normal(size=3))
    env = SpaceManipulatorEnv(backend="momentum", target_spin=0.3)
    env.reset(seed=1)
    sc = env.core.sc
    sc.spin_axis[0] = axis
    course = turned_course(rot0, 0.3 * axis, 12, 4)  # nodes 9..12 steps from now
    expected = sc.target_rotation(np.arange(9, 13), np.broadcast_to(rot0, (4, 3, 3)).copy())
    np.testing.assert_allclose(course, expected, atol=1e-12)


def test_the_optimiser_takes_one_target_rotation_or_one_per_window_node():
    pytest.importorskip("casadi")
    from envs.space_manipulator.kinematics import quat_to_matrix
    from sb3_dacmp.experts.trajopt import TrajectoryOptimizer, state_from_info

    info = _reset_infos(1)[0]
    x0, com0 = state_from_info(info)
    pos, rot = np.asarray(info["target_pos"]), quat_to_matrix(np.asarray(info["target_quat"]))
    opt = TrajectoryOptimizer(max_iter=20, hold=4)
    one = opt.solve(x0, com0, pos, rot, 8)
    each = opt.solve(x0, com0, pos, np.stack([rot] * 4), 8)
    np.testing.assert_array_equal(one.controls, each.controls)  # the same problem
    turning = opt.solve(x0, com0, pos, np.stack([rot @ np.diag([1.0, -1.0, -1.0])] * 4), 8)
    assert np.abs(turning.controls - one.controls).max() > 1e-3  # the window's rotations are used
    with pytest.raises(ValueError, match=r"one rotation per final-window node \(4, 3, 3\)"):
        opt.solve(x0, com0, pos, np.stack([rot] * 3), 8)


@pytest.mark.parametrize("n_envs, episodes, quota, resets", [
    (1, 3, [3], [0, 0, 0]),  # its first episode and one after each of the first two: none after the last
    # quotas 2 and 1, episodes of equal length: env 1 is reset once more while env 0 still runs (its
    # episode is stepped, not recorded); after env 0's last, nothing
    (2, 3, [2, 1], [0, 1, 0, 1]),
])
def test_an_evaluation_prepares_no_episode_it_will_not_run(n_envs, episodes, quota, resets):
    """The loop's resets are episodes that are stepped (the fallback plans at reset: a reset after
    a worker's last episode cost it one unused plan)."""
    from sb3_dacmp.evaluation import _run_episodes

    venv = SpaceManipulatorVecEnv(n_envs, backend="momentum", episode_steps=4)
    venv.seed(2)
    seen = []
    zero = [{"manipulator": np.zeros(6), "base": np.zeros(3)}] * n_envs
    per_env = _run_episodes(venv, episodes, n_envs, lambda obs, infos: zero, lambda i, info: seen.append(i),
                            lambda i, info: {"env": i}, False)
    venv.close()
    assert [len(rows) for rows in per_env] == quota
    assert seen == resets
