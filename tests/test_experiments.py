"""The experiment runner: a tiny grid through Ray, its report, and a trial killed and resumed."""

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch as th

ROOT = Path(__file__).resolve().parents[1]
TINY_DACMP = {"n_envs": 4, "n_steps": 25, "batch_size": 50, "n_epochs": 1, "her_updates": 1, "policy_kwargs": "dict(net_arch=[16])",
              "env_kwargs": {"episode_steps": 25}}
TINY_RTPC = {"n_envs": 4, "n_steps": 25, "batch_size": 50, "gradient_steps": 2, "policy_kwargs": "dict(net_arch=[16])",
             "env_kwargs": {"episode_steps": 25}}


def _grid(tmp_path, updates=2):
    grid = {
        "name": "tiny", "results": str(tmp_path / "results"), "seeds": [0, 1], "eval_episodes": 4,
        "eval_env_kwargs": {"backend": "momentum", "episode_steps": 25}, "curve_every": 1, "curve_episodes": 4,
        "methods": {
            "DACMP": {"algo": "dualppo", "config": str(ROOT / "zoo_configs/dualppo_cc.yml"), "updates": updates, "hyperparams": TINY_DACMP},
            "RTPC": {"algo": "rtpc", "config": str(ROOT / "zoo_configs/rtpc.yml"), "updates": updates, "hyperparams": TINY_RTPC},
        },
        "tables": {"Table 9 (RTPC first)": ["RTPC", "DACMP"], "only DACMP": ["DACMP"]},
    }
    import yaml

    path = tmp_path / "tiny.yml"
    path.write_text(yaml.safe_dump(grid))
    return path


def test_a_tiny_grid_runs_on_ray_and_reports_mean_and_std(tmp_path):
    from sb3_dacmp.experiments import run_grid, write_report

    summaries = run_grid(_grid(tmp_path), num_cpus=2)
    assert sorted((s["name"], s["seed"]) for s in summaries) == [("DACMP", 0), ("DACMP", 1), ("RTPC", 0), ("RTPC", 1)]
    results = tmp_path / "results"
    asr = {}
    for name in ("DACMP", "RTPC"):
        for seed in (0, 1):
            trial = results / name / f"seed{seed}"
            assert (trial / "done").exists()
            rows = list(csv.DictReader((trial / "curve.csv").open()))
            assert [int(r["update"]) for r in rows] == [1, 2] and all(r["eval_ASR"] != "" for r in rows)
            res = json.loads((trial / "result.json").read_text())
            assert res["episodes"] == 4 and res["config"]["train_seed"] == seed and res["config"]["seed"] == 0
            asr[(name, seed)] = (res["ASR"], res["APE"])
    paths = write_report(results)
    table = list(csv.DictReader(paths["table_csv"].open()))
    by = {r["method"]: r for r in table}
    for name in ("DACMP", "RTPC"):
        apes = [asr[(name, s)][1] for s in (0, 1)]
        assert float(by[name]["APE"]) == pytest.approx(np.mean(apes))
        assert float(by[name]["APE_std"]) == pytest.approx(np.std(apes, ddof=1))
        assert by[name]["seeds"] == "2"
    assert float(by["DACMP"]["paper_ASR"]) == pytest.approx(0.908)
    assert paths["figure"].stat().st_size > 10_000 and "± " in paths["table_md"].read_text()
    # the grid's sub-tables, each its own table and figure with its rows in the declared order
    sub = list(csv.DictReader((results / "table_9__rtpc_first.csv").open()))
    assert [r["method"] for r in sub] == ["RTPC", "DACMP"] and sub[1] == by["DACMP"] and sub[0] == by["RTPC"]
    assert [r["method"] for r in csv.DictReader((results / "only_dacmp.csv").open())] == ["DACMP"]
    assert (results / "curves_only_dacmp.png").stat().st_size > 10_000
    assert "| RTPC |" not in (results / "only_dacmp.md").read_text()
    # the second seed is a different run
    assert asr[("DACMP", 0)][1] != asr[("DACMP", 1)][1]
    # a finished grid run again does nothing new
    before = (results / "DACMP" / "seed0" / "result.json").stat().st_mtime
    run_grid(_grid(tmp_path), num_cpus=2, only=["DACMP"])
    assert (results / "DACMP" / "seed0" / "result.json").stat().st_mtime == before


def test_a_killed_trial_resumes_and_ends_as_an_uninterrupted_one(tmp_path):
    from sb3_dacmp import DualPPO
    from sb3_dacmp.experiments.runner import load_grid, trials
    from sb3_dacmp.experiments.trial import run_trial

    grid = _grid(tmp_path, updates=3)
    spec = [s for s in trials(load_grid(grid)) if s["name"] == "DACMP" and s["seed"] == 0][0]
    spec.pop("name")
    straight = dict(spec, out_dir=str(tmp_path / "straight"))
    run_trial(**straight)
    # the same trial in a process of its own, killed once its first update is checkpointed
    script = textwrap.dedent(f"""
        import json, time
        from sb3_dacmp.experiments.trial import run_trial
        spec = json.loads({json.dumps(json.dumps(spec))})
        run_trial(**spec)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, env={**os.environ, "OMP_NUM_THREADS": "1"})
    state = Path(spec["out_dir"]) / "state.json"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if state.exists() and json.loads(state.read_text())["updates"] >= 1:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the trial ended before it could be interrupted"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = json.loads(state.read_text())["updates"]
    assert 1 <= done < 3 and not (Path(spec["out_dir"]) / "done").exists()
    run_trial(**spec)  # resumes from the checkpoint
    a = DualPPO.load(Path(straight["out_dir"]) / "model.zip").policy.state_dict()
    b = DualPPO.load(Path(spec["out_dir"]) / "model.zip").policy.state_dict()
    for k in a:
        assert th.equal(a[k], b[k]), k
    curve_a = list(csv.DictReader((Path(straight["out_dir"]) / "curve.csv").open()))
    curve_b = list(csv.DictReader((Path(spec["out_dir"]) / "curve.csv").open()))
    drop = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert drop(curve_a) == drop(curve_b)
    ra = json.loads((Path(straight["out_dir"]) / "result.json").read_text())
    rb = json.loads((Path(spec["out_dir"]) / "result.json").read_text())
    assert ra["APE"] == rb["APE"] and ra["ASR"] == rb["ASR"]
    # TensorBoard: one run folder and one event file per process (not one per update)
    events = lambda out: sorted(p.parent.name for p in (Path(out) / "tb").rglob("events.out.tfevents*"))  # noqa: E731
    assert events(straight["out_dir"]) == ["trial_0"] and events(spec["out_dir"]) == ["trial_0", "trial_0"]


def test_trials_are_queued_seed_rank_first_so_rows_complete_early(tmp_path):
    from sb3_dacmp.experiments import load_grid
    from sb3_dacmp.experiments.runner import trials

    grid = tmp_path / "g.yml"
    grid.write_text("seeds: [0]\nmethods:\n"
                    "  A: {algo: dualppo, config: x.yml, updates: 1, seeds: [0, 1, 2]}\n"
                    "  B: {algo: dualppo, config: x.yml, updates: 1}\n"
                    "  C: {algo: rtpc, config: y.yml, updates: 1, seeds: [4, 5]}\n"
                    "  E: {expert: rrt}\n")
    order = [(t["name"], t["seed"]) for t in trials(load_grid(grid))]
    assert order == [("A", 0), ("B", 0), ("C", 4), ("E", 0), ("A", 1), ("C", 5), ("A", 2)]
    assert all("seeds" not in t["method"] for t in trials(load_grid(grid)))


def test_the_ablation_grid_s_dacmp_row_is_table2_reduced_s_trial_so_its_results_can_be_shared():
    """table3_reduced's DACMP results are copied from table2_reduced's (the yml says so): that is
    honest only while both grids define the same trials, apart from the folder they write to."""
    from sb3_dacmp.experiments import load_grid
    from sb3_dacmp.experiments.runner import trials

    def dacmp(path):
        specs = [dict(t) for t in trials(load_grid(path)) if t["name"] == "DACMP"]
        for t in specs:
            t.pop("out_dir")
        return specs

    t2, t3 = dacmp("experiments/table2_reduced.yml"), dacmp("experiments/table3_reduced.yml")
    assert [t["seed"] for t in t3] == [0, 1, 2]
    assert t3 == t2


def test_a_given_model_is_a_row_evaluated_once_on_the_grid_s_episodes(tmp_path):
    """``{model: PATH}``: a trained model (e.g. the shipped reference) evaluated as it is, one trial
    (seed 0, whatever the grid's seeds), with the env options it recorded; its result is the
    evaluation's own."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO
    from sb3_dacmp.evaluation import evaluate_model, load_model
    from sb3_dacmp.experiments import load_grid
    from sb3_dacmp.experiments.runner import trials
    from sb3_dacmp.experiments.trial import run_trial

    path = tmp_path / "m.zip"
    DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2, episode_steps=4, goal_joint_obs=True, goal_choice="attitude:0.06:5"),
            n_steps=4, batch_size=8, guidance="none", policy_kwargs=dict(net_arch=[8]), seed=0).save(path)
    grid = tmp_path / "g.yml"
    grid.write_text(f"seeds: [0, 1, 2]\neval_episodes: 3\neval_env_kwargs: {{backend: momentum, episode_steps: 6}}\n"
                    f"results: {tmp_path / 'out'}\nmethods:\n  M: {{model: {path}}}\n")
    specs = trials(load_grid(grid))
    assert [(t["name"], t["seed"]) for t in specs] == [("M", 0)]
    res = run_trial(**{k: v for k, v in specs[0].items() if k != "name"})
    direct = evaluate_model(load_model(path), 3, 0, 2, {"backend": "momentum", "episode_steps": 6})
    assert res["ASR"] == direct["ASR"] and res["APE"] == direct["APE"] and res["config"]["env_kwargs"]["goal_choice"] == "attitude:0.06:5"
    assert (Path(specs[0]["out_dir"]) / "done").exists()
    grid.write_text(grid.read_text().replace(f"M: {{model: {path}}}", f"M: {{model: {path}, fallback: {{gate: 1.0e+9}}}}"))
    (spec,) = trials(load_grid(grid))
    spec["out_dir"] = str(tmp_path / "out_fb")
    res = run_trial(**{k: v for k, v in spec.items() if k != "name"})
    assert res["fallback"]["gate"] == 1e9 and res["fallback"]["episodes_handed"] == 0.0  # the grid's keywords reach it
    assert res["APE"] == direct["APE"]  # nothing handed over: the model's own episodes


def test_a_one_seed_row_has_no_std_rather_than_a_zero_one(tmp_path):
    from sb3_dacmp.experiments.report import METRICS, write_report

    for name, seeds in (("A", (0, 1)), ("B", (0,))):
        for seed in seeds:
            d = tmp_path / name / f"seed{seed}"
            d.mkdir(parents=True)
            res = {k: 0.1 * (seed + 1) for k in METRICS}
            res["config"] = {"updates": 3}
            (d / "result.json").write_text(json.dumps(res))
            (d / "done").touch()
    (tmp_path / "index.json").write_text(json.dumps({"grid": "g.yml", "methods": {"A": "A", "B": "B"}}))
    paths = write_report(tmp_path)
    lines = paths["table_md"].read_text().splitlines()
    row_a = next(x for x in lines if x.startswith("| A |"))
    row_b = next(x for x in lines if x.startswith("| B |"))
    assert "0.1500 ± 0.0707" in row_a and "±" not in row_b and "0.1000" in row_b
    rows = {r["method"]: r for r in csv.DictReader(paths["table_csv"].open())}
    assert rows["B"]["ASR_std"] == "" and float(rows["A"]["ASR_std"]) == pytest.approx(np.std([0.1, 0.2], ddof=1))


@pytest.mark.parametrize("text, error", [
    ("methods: {A: {algo: dualppo, config: x.yml, updates: 1, sedes: [0]}}\n", "unknown key"),
    ("methods: {A: {algo: dualppo, expert: rrt}}\n", "exactly one"),
    ("methods: {A: {model: reference, expert: rrt}}\n", "exactly one"),
    ("methods: {A: {model: reference, updates: 3}}\n", "'model' takes a model path or 'reference' and no other key"),
    ("methods: {A: {expert: rrt, fallback: {gate: 0.07}}}\n", "goes with 'model' only"),
    ("methods: {A: {model: reference, fallback: 0.07}}\n", "'fallback' must map"),
    ("methods: {A: {model: reference, fallback: {gate: -1}}}\n", "gate must be"),
    ("methods: {A: {model: reference, fallback: {gait: 0.07}}}\n", "gait"),
    ("methods: {A: {model: 3}}\n", "'model' takes a model path"),
    ("methods: {A: {expert: rrt}}\ntables: {T: [A, B]}\n", r"table 'T' names \['B'\]"),
    ("methods: {A: {expert: rrt}}\ntables: {Table: [A]}\n", "overwrite"),
    ("methods: {A: {expert: rrt}}\ntables: {T: A}\n", "non-empty list"),
    ("metods: {}\n", "unknown key"),
])
def test_grid_files_with_unknown_keys_or_bad_tables_are_refused(tmp_path, text, error):
    from sb3_dacmp.experiments import load_grid

    bad = tmp_path / "bad.yml"
    bad.write_text(text)
    with pytest.raises(ValueError, match=error):
        load_grid(bad)


def test_a_sweep_evaluates_every_value_in_parallel_and_draws_the_figure(tmp_path):
    from sb3_dacmp.experiments.sweep import run_sweep

    rep = run_sweep("disturbance_torque", [0.0, 10.0], expert="gjm", episodes=4, out=str(tmp_path), num_cpus=2, label="gjm.pid",
                    backend="momentum", extra={"episode_steps": 20})
    assert [p["value"] for p in rep["points"]] == [0.0, 10.0]
    # the points are real evaluations: each equals the same evaluation run directly
    from sb3_dacmp.evaluate import evaluate_expert

    direct = evaluate_expert(4, 0, 1, {"backend": "momentum", "episode_steps": 20, "disturbance_torque": 10.0}, {}, kind="gjm")
    assert rep["points"][1]["ABAE"] == pytest.approx(direct["ABAE"])
    assert rep["points"][1]["ABAE"] > rep["points"][0]["ABAE"]  # a 1 N m s kick tips the bus more than none
    assert (tmp_path / "gjm.pid_disturbance_torque.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "gjm.pid_disturbance_torque.json").read_text())
    assert saved["points"] == rep["points"]
    with pytest.raises(ValueError, match="scenario must be one of"):
        run_sweep("gravity", [0.0], expert="gjm", out=str(tmp_path))
    with pytest.raises(ValueError, match="exactly one"):
        run_sweep("disturbance_torque", [0.0], out=str(tmp_path))


def test_a_suite_runs_every_sweep_skips_finished_ones_and_puts_the_paper_beside(tmp_path, monkeypatch):
    from sb3_dacmp.experiments import sweep as sw

    suite = tmp_path / "suite.yml"
    suite.write_text(
        "episodes: 3\nsweeps:\n"
        "  disturbance_torque: {values: [0, 10], extra: {episode_steps: 20}, paper: {10: 0.66}}\n"
        "  wheels_budget: {scenario: wheel_saturation, values: [0, 1], extra: {episode_steps: 20, wheel_capacity: 3.0, wheel_model: budget}}\n")
    out = tmp_path / "out"
    summary = sw.run_suite(suite, expert="gjm", out=str(out), num_cpus=2, backend="momentum")
    assert list(summary["sweeps"]) == ["disturbance_torque", "wheels_budget"]
    # each point is the evaluation a single sweep gives
    single = sw.run_sweep("wheel_saturation", [1.0], expert="gjm", episodes=3, out=str(tmp_path / "single"), num_cpus=1,
                          backend="momentum", extra={"episode_steps": 20, "wheel_capacity": 3.0, "wheel_model": "budget"})
    assert summary["sweeps"]["wheels_budget"]["points"][1] == single["points"][0]
    md = (out / "gjm_pid_summary.md").read_text()
    kick = summary["sweeps"]["disturbance_torque"]["points"][1]["ASR"]
    nominal = summary["sweeps"]["disturbance_torque"]["points"][0]["ASR"]
    assert f"| disturbance_torque | 10 | 0.66 | {kick:.3f} | {nominal:.3f} |" in md
    assert (out / "gjm_pid_wheels_budget.png").exists() and (out / "gjm_pid_wheels_budget.json").exists()

    def no_ray(*a, **k):
        raise AssertionError("a finished sweep was evaluated again")
    monkeypatch.setattr(sw, "ray_session", no_ray)
    again = sw.run_suite(suite, expert="gjm", out=str(out), backend="momentum")  # everything on file: nothing runs
    assert again["sweeps"] == summary["sweeps"]
    with pytest.raises(ValueError, match="unknown sweeps"):
        sw.run_suite(suite, expert="gjm", out=str(out), only=["spin"], backend="momentum")
    suite.write_text("sweeps:\n  target_spin: {values: [0], colour: red}\n")
    with pytest.raises(ValueError, match="unknown key"):
        sw.load_suite(suite)


def test_a_suite_of_a_model_is_evaluated_again_when_the_file_holds_another_model(tmp_path, monkeypatch):
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO
    from sb3_dacmp.experiments import sweep as sw

    def tiny(seed):
        return DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=16, guidance="none", her_updates=0,
                       seed=seed, policy_kwargs={"net_arch": [8]})

    model = tmp_path / "m.zip"
    tiny(0).save(model)
    suite = tmp_path / "suite.yml"
    suite.write_text("episodes: 2\nsweeps:\n  disturbance_torque: {values: [0], extra: {episode_steps: 10}}\n")
    out = str(tmp_path / "out")
    first = sw.run_suite(suite, model=str(model), out=out, num_cpus=1, backend="momentum")
    assert first["sweeps"]["disturbance_torque"]["model_sha256"] == sw._sha256(str(model))

    def no_ray(*a, **k):
        raise AssertionError("evaluated again")
    with monkeypatch.context() as m:
        m.setattr(sw, "ray_session", no_ray)
        sw.run_suite(suite, model=str(model), out=out, backend="momentum")  # the same file: skipped
        tiny(1).save(model)  # the same argument, another model
        with pytest.raises(AssertionError, match="evaluated again"):
            sw.run_suite(suite, model=str(model), out=out, backend="momentum")


def test_the_committed_robustness_suite_names_real_scenarios_with_a_nominal_point():
    from sb3_dacmp.experiments.sweep import load_suite, scenario_names

    suite = load_suite("experiments/robustness.yml")
    assert len(suite["sweeps"]) == 11
    for name, s in suite["sweeps"].items():
        assert s["scenario"] in scenario_names(), name
        assert 0.0 in s["values"], name  # the nominal point the figure marks
    # "--model reference" names the shipped model in sweeps too
    from sb3_dacmp.experiments.sweep import _check_subject
    from sb3_dacmp.reference import reference_model_path

    assert _check_subject("reference", None) == str(reference_model_path().resolve())
    with pytest.raises(ValueError, match="no such file"):
        _check_subject("nowhere.zip", None)


def test_compare_puts_subjects_side_by_side_relative_to_their_own_nominal(tmp_path):
    import json

    from sb3_dacmp.experiments.sweep import compare_sweeps

    suite = tmp_path / "suite.yml"
    suite.write_text("paper_nominal: 0.8\nsweeps:\n"
                     "  target_spin: {values: [0, 0.2], paper: {0.2: 0.6}}\n"
                     "  base_mass_variation: {values: [-0.5, 0], paper: {-0.5: about 0.7}}\n")

    def rep(asrs, values):
        pts = [{"value": v, "ASR": a, "SSR": a, "APE": 0.01, "AOE": 0.05, "ABAE": 0.03, "collision_rate": 0.0} for v, a in zip(values, asrs)]
        return json.dumps({"label": "x", "scenario": "s", "episodes": 10, "points": pts})
    (tmp_path / "dacmp_target_spin.json").write_text(rep([0.5, 0.25], [0.0, 0.2]))
    (tmp_path / "rrt_pid_target_spin.json").write_text(rep([0.4, 0.36], [0.0, 0.2]))
    (tmp_path / "dacmp_base_mass_variation.json").write_text(rep([0.3, 0.6], [-0.5, 0.0]))
    res = compare_sweeps(suite, ["dacmp", "rrt_pid"], str(tmp_path))
    md = (tmp_path / "compare.md").read_text()
    assert "| target_spin | 0.2 | 0.6 | 0.75 | 0.250 | 0.50 | 0.360 | 0.90 |" in md  # 0.6/0.8, 0.25/0.5, 0.36/0.4
    assert "| base_mass_variation | -0.5 | about 0.7 |  | 0.300 | 0.50 | not run |  |" in md  # a text read-off has no ratio
    assert res["missing"] == ["rrt_pid_base_mass_variation"] and "Not on file: rrt_pid_base_mass_variation" in md
    assert (tmp_path / "compare.png").stat().st_size > 0
    (tmp_path / "rrt_pid_target_spin.json").write_text(rep([0.4, 0.36], [0.0, 0.1]))
    with pytest.raises(ValueError, match="not the suite's"):
        compare_sweeps(suite, ["rrt_pid"], str(tmp_path))
    with pytest.raises(ValueError, match="no sweep of"):
        compare_sweeps(suite, ["gjm_pid"], str(tmp_path))
    suite.write_text("paper_nominal: 90.8\nsweeps:\n  target_spin: {values: [0]}\n")
    with pytest.raises(ValueError, match="paper_nominal must be an ASR"):
        compare_sweeps(suite, ["dacmp"], str(tmp_path))


def test_a_local_grid_runs_without_ray_and_status_says_where_each_trial_stands(tmp_path, capsys):
    from sb3_dacmp.experiments.__main__ import main
    from sb3_dacmp.experiments.runner import grid_status, load_grid, run_grid, trials
    from sb3_dacmp.experiments.trial import run_trial

    grid = _grid(tmp_path)
    summaries = run_grid(grid, only=["DACMP"], local=True)
    assert sorted((s["name"], s["seed"]) for s in summaries) == [("DACMP", 0), ("DACMP", 1)]
    spec = [s for s in trials(load_grid(grid)) if s["name"] == "RTPC" and s["seed"] == 0][0]
    spec.pop("name")
    assert run_trial(**spec, stop_after=1) == {"stopped_after": 1}  # RTPC seed 0 part-way
    rows = {(r["method"], r["seed"]): r for r in grid_status(grid)}
    assert rows["DACMP", 0]["state"] == rows["DACMP", 1]["state"] == "done" and rows["DACMP", 0]["hours_left"] == 0.0
    part = rows["RTPC", 0]
    wall = float(list(csv.DictReader((Path(spec["out_dir"]) / "curve.csv").open()))[0]["wall_s"])
    assert part["state"] == "part-way" and part["updates"] == 1 and part["budget"] == 2
    assert part["s_per_update"] == pytest.approx(wall) and part["hours_left"] == pytest.approx(wall / 3600)
    fresh = rows["RTPC", 1]  # not started: timed by its timed sibling
    assert fresh["state"] == "not started" and fresh["hours_left"] == pytest.approx(2 * wall / 3600)
    assert main(["status", str(grid)]) == 0
    out = capsys.readouterr().out
    assert "RTPC seed 0: part-way (update 1 of 2" in out and "2 of 4 trials done" in out
    with pytest.raises(ValueError, match="local"):
        run_grid(grid, local=True, address="auto")
