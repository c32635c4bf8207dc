"""The learning benchmark's fine-tuning options, the noise diagnostic's argument checks, the failure classes and the probes."""

import json
import math

import numpy as np

import pytest
import torch as th

from benchmarks import learning, noise_success
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO


def _trained_once():
    venv = SpaceManipulatorVecEnv(2)
    model = DualPPO("DualAgentPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, guidance="none", her_updates=0, seed=0)
    model.learn(16)
    return model


def test_reset_sigma_sets_every_agent_and_drops_only_log_std_optimizer_state():
    model = _trained_once()
    kept = {}
    for agent, policy in model.policy.policies.items():
        assert policy.log_std in policy.optimizer.state  # a step was taken: Adam holds moments for it
        kept[agent] = [p for p in policy.parameters() if p is not policy.log_std and p in policy.optimizer.state]
        assert kept[agent]
    before = {a: [p.detach().clone() for p in pol.mlp_extractor.parameters()] for a, pol in model.policy.policies.items()}
    learning.reset_sigma(model, 0.05)
    for agent, policy in model.policy.policies.items():
        assert th.allclose(policy.log_std.exp(), th.full_like(policy.log_std, 0.05))
        assert policy.log_std not in policy.optimizer.state
        assert all(p in policy.optimizer.state for p in kept[agent])
        for a, b in zip(before[agent], policy.mlp_extractor.parameters()):
            assert th.equal(a, b)
    model.learn(16, reset_num_timesteps=False)  # training goes on from the new value
    for policy in model.policy.policies.values():
        assert abs(float(policy.log_std.exp().mean()) - 0.05) < 0.01


@pytest.mark.parametrize("bad", [0.0, -0.1, math.inf, math.nan])
def test_reset_sigma_refuses_non_positive_or_non_finite(bad):
    with pytest.raises(ValueError, match="sigma must be a finite value > 0"):
        learning.reset_sigma(_trained_once(), bad)


def test_learning_cli_refuses_reset_sigma_without_a_model_to_fine_tune(capsys):
    with pytest.raises(SystemExit):
        learning.main(["--name", "x", "--reset-sigma", "0.05"])
    assert "--from-model" in capsys.readouterr().err


@pytest.mark.parametrize("sigmas", ["0,0.1", "a", "nan"])
def test_noise_diagnostic_refuses_bad_sigmas(sigmas, capsys):
    with pytest.raises(SystemExit):
        noise_success.main(["--sigmas", sigmas])
    assert "--sigmas" in capsys.readouterr().err


@pytest.mark.parametrize("argv, match", [
    (["--sigma-schedule", "1,0.05"], "START,END,UPDATES"),
    (["--sigma-schedule", "1,0.05,x"], "START,END,UPDATES"),
    (["--sigma-schedule", "1,0.05,150", "--log-std-init", "-1"], "drop --log-std-init"),
    (["--sigma-schedule", "1,0.05,150", "--from-model", "m.zip"], "--sigma-schedule applies to a run from scratch"),
    (["--reward-scaling", "--from-model", "m.zip"], "--reward-scaling applies to a run from scratch"),
    (["--squash-mean", "--from-model", "m.zip"], "--squash-mean applies to a run from scratch"),
    (["--k-g", "30", "--from-model", "m.zip"], "--k-g applies to a run from scratch"),
    (["--log-std-init", "-1", "--from-model", "m.zip"], "--log-std-init applies to a run from scratch"),
    (["--grad-clip", "separate", "--from-model", "m.zip"], "--grad-clip applies to a run from scratch"),
    (["--k-g", "30", "--guidance", "none"], "--k-g applies to a guided run"),
    (["--k-g", "0"], "--k-g must be >= 1"),
])
def test_learning_cli_refuses_bad_sigma_schedules_and_fine_tuning_options(argv, match, capsys):
    with pytest.raises(SystemExit):
        learning.main(["--name", "x", *argv])
    assert match in capsys.readouterr().err


def test_failures_are_classed_by_the_final_window_means_over_their_thresholds():
    from benchmarks.failures import classify

    ok = {"success": 1.0, "ape": 0.01, "aoe": 0.02, "abae": 0.01, "collision": 0.0}
    recs = [ok,
            {**ok, "success": 0.0, "abae": 0.055},  # attitude only, within 20 %: near
            {**ok, "success": 0.0, "aoe": 0.3, "abae": 0.2, "collision": 1.0},  # ori+att, far
            {**ok, "success": 0.0, "ape": 0.05},  # every mean within (0.05 is not over 0.05): a step of the window failed
            {**ok, "success": 0.0, "ape": 0.2, "aoe": 0.11, "abae": 0.051}]
    c = classify(recs)
    assert (c["episodes"], c["failures"], c["collided"], c["near"]) == (5, 4, 1, 1)
    assert (c["att"], c["ori+att"], c["window"], c["pos+ori+att"]) == (1, 1, 1, 1)
    assert c["at stop"] is None  # records without the joint-stop diagnostic
    flagged = [{**r, "joint_stop_at_end": float(i in (0, 2, 4))} for i, r in enumerate(recs)]
    assert classify(flagged)["at stop"] == 2  # episodes 2 and 4 failed at a stop; episode 0 succeeded
    assert c["ASR"] == 0.2
    from benchmarks.failures import split
    groups = split(flagged, ["joint_stop_at_end", "collision"])
    assert {k: len(v) for k, v in groups.items()} == {(False, False): 2, (True, False): 2, (True, True): 1}


def test_base_rate_probe_r2_tells_a_recoverable_target_from_a_linear_fit_of_a_nonlinear_one():
    from benchmarks.learner_probes import _r2

    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, (600, 2))
    lin = np.c_[2 * x[:, 0] - x[:, 1], x[:, 1]]
    sq = np.c_[x[:, 0] ** 2, x[:, 0] * x[:, 1]]  # no linear part: a linear fit explains ~nothing
    assert np.all(_r2(x, lin, mlp=False) > 0.999)
    assert np.all(_r2(x, sq, mlp=False) < 0.1)
    assert np.all(_r2(x, sq, mlp=True) > 0.9)


def test_joint_stop_summary_counts_episodes_joints_and_success_on_each_side():
    from benchmarks.learner_probes import stop_summary

    limited = np.zeros((5, 6), bool)
    limited[0, 3] = limited[1, 3] = limited[1, 5] = limited[2, 4] = True  # three episodes end at a stop
    c = stop_summary(limited, [0, 1, 0, 1, 1])
    assert (c["episodes"], c["ending at a stop"]) == (5, 3)
    assert c["per joint"] == {"wrist 1": 2, "wrist 2": 1, "wrist 3": 1}
    assert c["success at a stop"] == pytest.approx(1 / 3) and c["success elsewhere"] == 1.0
    from benchmarks.learner_probes import move_bins
    bins = move_bins(np.array([0.5, 1.5, 1.7, 2.5, 4.0]), np.array([1, 1, 0, 0, 0], bool))
    assert bins == {"0-1": (1, 1.0), "1-2": (2, 0.5), "2-3": (1, 0.0), "3-inf": (1, 0.0)}


def test_joint_stops_probe_moves_the_wrist_stops_only_for_its_episodes(tmp_path, capsys):
    from benchmarks.learner_probes import joint_stops, main
    from envs.space_manipulator import model as arm

    path = tmp_path / "m.zip"
    _trained_once().save(path)
    before = arm.JOINT_LIMITS.copy()
    res = joint_stops(str(path), 2, wrist_stops=2 * np.pi)
    assert res["episodes"] == 2
    np.testing.assert_array_equal(arm.JOINT_LIMITS, before)  # restored for everything after the probe
    with pytest.raises(SystemExit):
        main(["joint-stops", "--model", str(path), "--wrist-stops", "1.0"])
    assert "--wrist-stops must lie in [pi, 4 pi]" in capsys.readouterr().err
    # a model of the 47-D observation (goal_joint_obs) is probed on envs of its own layout
    goal_model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2, goal_joint_obs=True), n_steps=8, batch_size=16,
                         guidance="none", her_updates=0, seed=0, policy_kwargs={"net_arch": [8]})
    goal_model.save(tmp_path / "g.zip")
    assert joint_stops(str(tmp_path / "g.zip"), 2)["episodes"] == 2


def test_base_swap_probe_runs_each_arm_with_each_bus_controller_on_the_same_episodes(tmp_path, capsys):
    from benchmarks.learner_probes import base_swap

    path = tmp_path / "m.zip"
    _trained_once().save(path)
    res = base_swap(str(path), 4)
    assert set(res) == {"arm model, bus model", "arm model, bus pid", "arm model, bus none", "arm rrt, bus model",
                        "arm rrt, bus pid"}
    # the controller is swapped: the PID holds the bus better than no torque under the same arm
    assert res["arm model, bus pid"]["ABAE"] < res["arm model, bus none"]["ABAE"]
    assert res["arm rrt, bus pid"]["collision rate"] == 0.0  # the prior's collision-checked paths


def test_fine_tuning_with_shield_turns_the_shield_on_for_the_loaded_model(tmp_path, monkeypatch):
    # whole 50-step episodes per update: the learning benchmark checkpoints after updates that end episodes
    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=50, batch_size=50, n_epochs=1, guidance="none",
                    her_updates=0, seed=0, policy_kwargs={"net_arch": [8]})
    model.learn(100)
    assert model.shield is None
    model.save(tmp_path / "m.zip")
    monkeypatch.chdir(tmp_path)  # runs/<name>/ and the results folder stay out of the repository
    monkeypatch.setattr(learning, "RESULTS", tmp_path / "results")
    learning.main(["--name", "ft", "--from-model", str(tmp_path / "m.zip"), "--iterations", str(model.n_updates_done + 1),
                   "--n-envs", "2", "--eval-episodes", "0", "--eval-every", "0", "--shield"])
    tuned = DualPPO.load(tmp_path / "runs" / "ft" / "model.zip", device="cpu")
    assert tuned.n_updates_done == model.n_updates_done + 1
    assert tuned.shield is not None
    import csv
    rows = list(csv.DictReader((tmp_path / "results" / "ft_curve.csv").open()))
    assert rows[-1]["shield_fraction"] != ""  # the fine-tuning rollout ran through the shield


def test_log_std_init_per_agent_sets_each_agents_initial_sigma(capsys):
    kw = learning._sigma_policy_kwargs(learning._log_std_init("manipulator=-1"))
    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, guidance="none", her_updates=0,
                    policy_kwargs={**kw, "net_arch": [8]})
    sigma = {a: p.log_std.exp().detach().numpy() for a, p in model.policy.policies.items()}
    np.testing.assert_allclose(sigma["manipulator"], np.exp(-1.0), rtol=1e-6)
    np.testing.assert_allclose(sigma["base"], 1.0)  # not named: SB3's 0
    assert learning._sigma_policy_kwargs(learning._log_std_init("-0.5")) == {"log_std_init": -0.5}
    for bad in ("arm=-1", "manipulator=x", "manipulator=-1,manipulator=0", "nan"):
        with pytest.raises(SystemExit):
            learning.main(["--name", "x", "--log-std-init", bad])
        assert "--log-std-init" in capsys.readouterr().err


def test_resume_takes_the_runs_own_env_options_and_refuses_contradicting_ones(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # runs/<name>/ and the results folder stay out of the repository
    monkeypatch.setattr(learning, "RESULTS", tmp_path / "results")
    common = ["--name", "r", "--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--guidance", "none",
              "--her-updates", "0", "--eval-episodes", "0", "--eval-every", "0"]
    learning.main(common + ["--iterations", "1", "--goal-joints", "--k-arm-attitude", "0.5"])
    saved = json.loads((tmp_path / "runs" / "r" / learning.RUN_CONFIG).read_text())
    assert saved["goal_joints"] is True and saved["k_arm_attitude"] == 0.5 and saved["guidance"] == "none"
    # a contradicting option is refused before anything trains
    with pytest.raises(SystemExit):
        learning.main(["--name", "r", "--n-envs", "2", "--resume", "--iterations", "2", "--k-arm-attitude", "1"])
    err = capsys.readouterr().err
    assert "--k-arm-attitude" in err and "0.5" in err
    assert DualPPO.load(tmp_path / "runs" / "r" / "model.zip", device="cpu").n_updates_done == 1
    # --resume alone continues the run as it was started: the 47-D observation (without it SB3's
    # space check refuses the checkpoint) and the reward term
    seen = {}
    real = learning.SpaceManipulatorVecEnv

    def spy(*a, **kw):
        seen.update(kw)
        return real(*a, **kw)

    monkeypatch.setattr(learning, "SpaceManipulatorVecEnv", spy)
    learning.main(["--name", "r", "--n-envs", "2", "--resume", "--iterations", "2", "--eval-episodes", "0", "--eval-every", "0"])
    assert seen["goal_joint_obs"] is True and seen["reward_config"]["k_arm_attitude"] == 0.5
    resumed = DualPPO.load(tmp_path / "runs" / "r" / "model.zip", device="cpu")
    assert resumed.n_updates_done == 2 and resumed.observation_space["manipulator"].shape == (47,)


def _eval_json(path, seed_env=0, **metrics):
    rec = {"ASR": 0.5, "SSR": 0.4, "collision_rate": 0.1, "APE": 0.02, "AOE": 0.05, "ABAE": 0.03,
           "episodes": 1000.0, "config": {"episodes": 1000, "seed": seed_env, "n_envs": 2,
                                          "env_kwargs": {"backend": "pybullet"}}}
    rec.update(metrics)
    path.write_text(json.dumps(rec))
    return str(path)


def test_seed_summary_gives_the_sample_std_and_refuses_evaluations_over_other_episodes(tmp_path, capsys):
    from benchmarks import seeds

    files = [_eval_json(tmp_path / f"s{k}.json", ASR=a, APE=e)
             for k, (a, e) in enumerate([(0.6, 0.01), (0.7, 0.02), (0.8, 0.03)])]
    s = seeds.summarize(seeds.load(files))
    assert s["ASR"]["mean"] == pytest.approx(0.7) and s["ASR"]["std"] == pytest.approx(0.1)
    assert s["ASR"]["sem"] == pytest.approx(0.1 / math.sqrt(3))
    assert s["APE"]["std"] == pytest.approx(0.01) and s["SSR"]["std"] == pytest.approx(0.0, abs=1e-12)
    seeds.main(files + ["--markdown", "--label", "three"])
    assert "| three | 0.700 ± 0.100 | 0.400 ± 0.000 |" in capsys.readouterr().out
    other = _eval_json(tmp_path / "other.json", seed_env=1)
    with pytest.raises(ValueError, match=r"config\['seed'\] = 1.*same episodes"):
        seeds.load(files[:1] + [other])
    with pytest.raises(ValueError, match="at least 2 seeds"):
        seeds.load(files[:1])


def test_seed_curves_plot_the_mean_and_sample_std_over_the_updates_every_seed_reached(tmp_path, monkeypatch, capsys):
    from benchmarks import plot_learning

    monkeypatch.setattr(plot_learning, "RESULTS", tmp_path)
    head = "update,ASR,ABAE,APE,AOE,eval_ASR,eval_ABAE,eval_APE,eval_AOE\n"
    for name, asr, updates in (("a", 0.2, 4), ("b", 0.4, 3)):
        rows = [f"{u},{asr},0.03,0.02,0.05," + (f"{asr + 0.1},0.03,0.02,0.05" if u % 2 else ",,,") for u in range(updates)]
        (tmp_path / f"{name}_curve.csv").write_text(head + "\n".join(rows) + "\n")
    drawn, mean_std = {}, plot_learning._mean_std

    def recording(cols):  # what each band is computed from, in drawing order
        drawn[len(drawn)] = np.asarray(cols)
        return mean_std(cols)

    monkeypatch.setattr(plot_learning, "_mean_std", recording)
    out = tmp_path / "seeds.png"
    assert plot_learning.main(["a", "b", "--seeds", "cfg", "--baseline", "", "--out", str(out)]) == 0
    assert out.stat().st_size > 0
    asr_rollouts, asr_evals = drawn[0], drawn[1]
    np.testing.assert_allclose(asr_rollouts, [[0.2] * 3, [0.4] * 3])  # update 3 of seed a alone is left out
    np.testing.assert_allclose(asr_evals, [[0.3], [0.5]])  # the one evaluated update both seeds reached
    with pytest.raises(SystemExit):
        plot_learning.main(["a", "--seeds", "cfg"])
    assert "at least 2 seeds" in capsys.readouterr().err


def test_ceiling_table_compares_the_same_episodes_and_classifies_failures():
    from benchmarks.ceiling import failure_class, subset, wilson

    records = [{"i": i} for i in range(1000)]  # a 1000-episode run with 2 envs: env 0's 500, then env 1's
    assert [r["i"] for r in subset(records, 200, 1000)] == list(range(100)) + list(range(500, 600))
    assert [r["i"] for r in subset(records[:200], 200, 200)] == list(range(200))
    base = {"success": 0.0, "collision": 0.0, "ape": 0.01, "aoe": 0.02, "abae": 0.02}
    assert failure_class({**base, "success": 1.0}) == "success"
    assert failure_class({**base, "abae": 0.08}) == "attitude alone"
    assert failure_class({**base, "ape": 0.08, "abae": 0.08}) == "pose"
    assert failure_class({**base, "collision": 1.0}) == "contact"
    assert failure_class({**base, "model_success": False, "collision": 1.0}) == "no feasible plan"
    assert failure_class(base) == "window"
    lo, hi = wilson(200, 200)
    assert 0.980 < lo < 0.982 and hi == pytest.approx(1.0)
