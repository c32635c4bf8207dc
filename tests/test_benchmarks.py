"""The result-analysis tools: failure classes, seed summaries, paired comparisons, curve plots, the ceiling table."""

import json
import math

import numpy as np
import pytest


def test_failures_are_classed_by_the_final_window_means_over_their_thresholds():
    from sb3_dacmp.analysis.failures import classify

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
    from sb3_dacmp.analysis.failures import split
    groups = split(flagged, ["joint_stop_at_end", "collision"])
    assert {k: len(v) for k, v in groups.items()} == {(False, False): 2, (True, False): 2, (True, True): 1}


def _eval_json(path, seed_env=0, **metrics):
    rec = {"ASR": 0.5, "SSR": 0.4, "collision_rate": 0.1, "APE": 0.02, "AOE": 0.05, "ABAE": 0.03,
           "episodes": 1000.0, "config": {"episodes": 1000, "seed": seed_env, "n_envs": 2,
                                          "env_kwargs": {"backend": "pybullet"}}}
    rec.update(metrics)
    path.write_text(json.dumps(rec))
    return str(path)


def test_seed_summary_gives_the_sample_std_and_refuses_evaluations_over_other_episodes(tmp_path, capsys):
    from sb3_dacmp.analysis import seeds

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
    explicit = json.loads(open(files[1]).read())  # the default goal rule written down: the same episodes
    explicit["config"]["env_kwargs"]["goal_choice"] = "nearest"
    (tmp_path / "explicit.json").write_text(json.dumps(explicit))
    assert len(seeds.load(files[:1] + [str(tmp_path / "explicit.json")])) == 2
    explicit["config"]["env_kwargs"]["goal_choice"] = "attitude"
    (tmp_path / "attitude.json").write_text(json.dumps(explicit))
    with pytest.raises(ValueError, match="goal_choice"):
        seeds.load(files[:1] + [str(tmp_path / "attitude.json")])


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


def test_forecast_descent_bends_a_path_the_bus_is_left_less_turned_by():
    """``benchmarks.forecast_descent``: without a bend the scripted path is the straight one (its bus
    rotation as ``momentum.path_rotation`` of the straight path); bent down the forecast's slope it
    ends at the same goal with the bus turned less, on a path that is longer."""
    from benchmarks.forecast_descent import descend
    from envs.space_manipulator import momentum

    rng = np.random.default_rng(2)
    q0 = rng.uniform(-1.5, 1.5, (3, 6))
    goal = q0 + rng.uniform(-1.5, 1.5, (3, 6))
    s = np.linspace(0.0, 1.0, 41)[None, :, None]  # the descent's legs: 20 steps of 2 segments
    straight = momentum.path_attitude(q0[:, None] + s * (goal - q0)[:, None])
    flat, flat_len = descend(q0, goal, 20, 0.0)
    np.testing.assert_allclose(flat, straight, rtol=1e-9)
    np.testing.assert_allclose(flat_len, np.linalg.norm(goal - q0, axis=1), rtol=1e-9)
    assert straight.min() > 0.02
    gentle, gentle_len = descend(q0, goal, 20, 0.4)
    bent, bent_len = descend(q0, goal, 20, 1.6)
    assert np.all(gentle < 0.9 * straight) and np.all(bent < 0.4 * straight), (gentle, bent, straight)
    assert np.all(flat_len * 1.2 < gentle_len) and np.all(gentle_len < bent_len)


def test_robust_points_evaluates_each_scenario_on_the_nominal_episodes_and_continues_a_table(tmp_path, capsys):
    from benchmarks import robust_points
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO
    from sb3_dacmp.evaluation import evaluate_model

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=1, guidance="none",
                    her_updates=0, seed=0)
    model.save(tmp_path / "m.zip")
    out = tmp_path / "points.json"
    argv = ["--model", str(tmp_path / "m.zip"), "--episodes", "2", "--n-envs", "1", "--seed", "5", "--json", str(out)]
    assert robust_points.main(argv + ["--only", "nominal"]) == 0
    assert [p["label"] for p in json.loads(out.read_text())["points"]] == ["nominal"]
    assert robust_points.main(argv + ["--only", "nominal", "arm"]) == 0  # nominal kept from the file, arm added
    points = {p["label"]: p for p in json.loads(out.read_text())["points"]}
    assert list(points) == ["nominal", "arm efficiency loss 50 %"] and points["arm efficiency loss 50 %"]["paper"] == 0.55
    direct = evaluate_model(DualPPO.load(tmp_path / "m.zip"), 2, seed=5, n_envs=1, env_kwargs={"backend": "pybullet", "arm_efficiency_loss": 0.5})
    assert points["arm efficiency loss 50 %"]["APE"] == direct["APE"] and points["arm efficiency loss 50 %"]["ASR"] == direct["ASR"]
    assert "| arm efficiency loss 50 % | 0.55 |" in capsys.readouterr().out


def test_robust_points_refuses_a_prior_setting_for_a_model_without_a_prior(tmp_path, capsys):
    from benchmarks import robust_points
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=1, guidance="none",
            her_updates=0, seed=0).save(tmp_path / "m.zip")
    argv = ["--model", str(tmp_path / "m.zip"), "--episodes", "2", "--json", str(tmp_path / "p.json"), "--prior-setting", "estimate_speed=true"]
    with pytest.raises(SystemExit):
        robust_points.main(argv)
    assert "has none" in capsys.readouterr().err and not (tmp_path / "p.json").exists()


def test_robust_points_selects_points_by_first_word_or_beginning():
    from benchmarks.robust_points import select_points

    def labels(only):
        return [" ".join(p[0].split()[:2]) for p in select_points(only)]

    assert labels(["target"]) == ["target spin", "target position"]
    assert labels(["target spin"]) == ["target spin"]
    assert labels(["nominal", "base mass"]) == ["nominal", "base mass"]  # not base efficiency
    assert select_points(["target sp"]) == []  # a beginning of whole words only
    assert len(select_points(None)) == 9
