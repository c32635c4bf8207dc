"""Run a declared grid of methods x seeds on Ray (``python -m sb3_dacmp.experiments run GRID``).

A grid file (``experiments/*.yml``)::

    name: table2
    results: benchmarks/results/table2       # one folder per trial: <method>/seed<k>/
    seeds: [0, 1, 2]
    eval_episodes: 1000                      # the same PyBullet episodes (seed 0) for every trial
    curve_every: 5                           # periodic momentum-backend evaluation for the curves
    curve_episodes: 256
    cpus_per_trial: 1
    methods:
      DACMP:    {algo: dualppo, config: zoo_configs/dualppo.yml, updates: 150}
      RTPC:     {algo: rtpc, config: zoo_configs/rtpc.yml, updates: 250, seeds: [0]}
      RRT*+PID: {expert: rrt}                 # evaluated once (seed 0)
      Reference: {model: reference}           # a trained model (a .zip path, or the shipped one), evaluated once
      Hybrid:   {model: reference, fallback: {gate: 0.07}}   # ... with the optimiser for its hard episodes
    tables:                                  # optional: sub-tables the report writes apart, rows in this order
      Table 3: [DACMP, RTPC]

Each trial is one Ray task (``num_cpus = cpus_per_trial``), so Ray runs as many at once as
the cluster has CPUs: ``ray.init()`` on this machine by default, or an existing cluster with
``--address`` (``ray start --head`` on one node, ``ray start --address=HEAD:6379`` on the others).
Trials already finished (``done``) are skipped and interrupted ones resume from their
checkpoint, so re-running the same command after an interruption continues the grid. The
results folder must be reachable from every node (a shared file system) for a cluster run.
"""

from __future__ import annotations

import contextlib
import copy
import json
import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

import numpy as np
import yaml

from ..optional import require
from .report import table_slug

GRID_KEYS = {"name", "results", "seeds", "eval_episodes", "eval_env_kwargs", "curve_every", "curve_episodes",
             "cpus_per_trial", "methods", "eval_n_envs", "tables"}
METHOD_KEYS = {"algo", "config", "updates", "hyperparams", "seeds", "chunk_timesteps", "expert", "model", "fallback"}
EVALUATED_ONLY = ("expert", "model")  # kinds of method that are evaluated, not trained: one trial (seed 0)


def load_grid(path) -> Dict[str, Any]:
    """A grid file, checked (unknown keys refused: a misspelt key must not be ignored)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"grid {path}: no such file")
    grid = yaml.safe_load(path.read_text())
    if not isinstance(grid, dict):
        raise ValueError(f"grid {path} must be a mapping")
    unknown = sorted(set(grid) - GRID_KEYS)
    if unknown:
        raise ValueError(f"grid {path}: unknown key(s) {unknown}; accepted: {sorted(GRID_KEYS)}")
    if not isinstance(grid.get("methods"), dict) or not grid["methods"]:
        raise ValueError(f"grid {path}: 'methods' must map method names to their settings")
    for name, m in grid["methods"].items():
        if not isinstance(m, dict):
            raise ValueError(f"grid {path}: method {name!r} must be a mapping")
        bad = sorted(set(m) - METHOD_KEYS)
        if bad:
            raise ValueError(f"grid {path}: method {name!r} has unknown key(s) {bad}; accepted: {sorted(METHOD_KEYS)}")
        if sum(k in m for k in ("algo", "expert", "model")) != 1:
            raise ValueError(f"grid {path}: method {name!r} needs exactly one of 'algo' (a learner), 'expert' (rrt, gjm) "
                             f"or 'model' (a trained model evaluated as it is: a .zip path or 'reference')")
        if "model" in m and (not isinstance(m["model"], str) or set(m) - {"model", "fallback"}):
            raise ValueError(f"grid {path}: method {name!r}: 'model' takes a model path or 'reference' and no other key "
                             f"but 'fallback', got {m!r}")
        if "fallback" in m:
            if "model" not in m:
                raise ValueError(f"grid {path}: method {name!r}: 'fallback' (the optimiser for the hard episodes) goes with "
                                 f"'model' only, got {m!r}")
            from sb3_dacmp.experts.fallback import OptimiserFallback

            if not isinstance(m["fallback"], dict):
                raise ValueError(f"grid {path}: method {name!r}: 'fallback' must map OptimiserFallback's keywords "
                                 f"(e.g. {{gate: 0.07}}), got {m['fallback']!r}")
            try:
                OptimiserFallback(1, **m["fallback"])
            except (TypeError, ValueError) as e:
                raise ValueError(f"grid {path}: method {name!r}: 'fallback': {e}") from None
    tables = grid.get("tables", {})
    if not isinstance(tables, dict) or not all(isinstance(v, list) and v for v in tables.values()):
        raise ValueError(f"grid {path}: 'tables' must map a table's title to a non-empty list of method names")
    for title, names in tables.items():
        if table_slug(str(title)) in ("", "table"):
            raise ValueError(f"grid {path}: table title {title!r} would overwrite the whole grid's table.md")
        missing = [n for n in names if n not in grid["methods"]]
        if missing:
            raise ValueError(f"grid {path}: table {title!r} names {missing}, not methods of this grid; "
                             f"the methods: {sorted(grid['methods'])}")
    grid.setdefault("name", path.stem)
    grid.setdefault("seeds", [0])
    grid.setdefault("results", str(Path("benchmarks/results") / grid["name"]))
    return grid


def trial_dir(results, method: str, seed: int) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in method)
    return Path(results) / safe / f"seed{seed}"


def trials(grid: Mapping[str, Any], results: Optional[str] = None) -> List[Dict[str, Any]]:
    """The grid's trials: one per method and seed (model-based baselines and given models: seed 0 only), in the
    order they are queued: every method's first seed in the grid's order, then every method's
    second, and so on, so that an interrupted grid has as many whole rows as it can."""
    per_method = []
    results = results or grid["results"]
    for name, m in grid["methods"].items():
        seeds = [0] if any(k in m for k in EVALUATED_ONLY) else m.get("seeds", grid["seeds"])
        method = {k: copy.deepcopy(v) for k, v in m.items() if k != "seeds"}
        per_method.append([])
        for seed in seeds:
            per_method[-1].append({
                "name": name, "seed": int(seed), "out_dir": str(trial_dir(results, name, seed)), "method": method,
                "eval_episodes": int(grid.get("eval_episodes", 1000)), "eval_env_kwargs": grid.get("eval_env_kwargs"),
                "curve_every": int(grid.get("curve_every", 5)), "curve_episodes": int(grid.get("curve_episodes", 256)),
                "threads": int(grid.get("cpus_per_trial", 1)), "eval_n_envs": int(grid.get("eval_n_envs", 2)),
            })
    return [ts[rank] for rank in range(max(map(len, per_method), default=0)) for ts in per_method if rank < len(ts)]


@contextlib.contextmanager
def ray_session(address: Optional[str] = None, num_cpus: Optional[int] = None):
    """Ray for the duration of a command: the cluster at ``address``, else a local instance with
    ``num_cpus`` (default: all); workers get this folder on their path and one OpenMP thread
    (torch's threads are set per task). An already initialised Ray is used as it is."""
    ray = require("ray", "experiments")

    if ray.is_initialized():
        yield
        return
    init = {"address": address} if address else {"num_cpus": num_cpus or os.cpu_count()}
    ray.init(**init, runtime_env={"env_vars": {"PYTHONPATH": str(Path.cwd()), "OMP_NUM_THREADS": "1"}},
             include_dashboard=False, log_to_driver=False)
    try:
        yield
    finally:
        ray.shutdown()


def _run(spec: Dict[str, Any]) -> Dict[str, Any]:
    from .trial import run_trial

    kw = {k: v for k, v in spec.items() if k != "name"}
    res = run_trial(**kw)
    return {"name": spec["name"], "seed": spec["seed"], "ASR": res.get("ASR")}


def _grid_specs(grid_path, results: Optional[str], only: Optional[List[str]]):
    """A grid file and its trials (those of the methods in ``only``, where given)."""
    grid = load_grid(grid_path)
    specs = trials(grid, results)
    if only:
        unknown = sorted(set(only) - set(grid["methods"]))
        if unknown:
            raise ValueError(f"--only names unknown methods {unknown}; the grid has {sorted(grid['methods'])}")
        specs = [s for s in specs if s["name"] in only]
    return grid, specs


def run_grid(grid_path, results: Optional[str] = None, address: Optional[str] = None, num_cpus: Optional[int] = None,
             only: Optional[List[str]] = None, local: bool = False) -> List[Dict[str, Any]]:
    """Run (or continue) every trial of a grid on Ray; return one summary per trial.

    ``local``: no Ray; the trials one after another in this process, in the queue's order (one
    heavy job at a time on a small machine; the process can be paused with SIGSTOP and continued
    with SIGCONT, which a Ray worker does not survive: its raylet declares it dead)."""
    if local and (address or num_cpus):
        raise ValueError("local runs the trials in this process: it takes neither --address nor --num-cpus")
    grid, specs = _grid_specs(grid_path, results, only)
    root = Path.cwd()
    res_root = Path(results or grid["results"])
    res_root.mkdir(parents=True, exist_ok=True)
    index = {name: trial_dir(res_root, name, 0).parent.name for name in grid["methods"]}
    (res_root / "index.json").write_text(json.dumps(
        {"grid": str(grid_path), "methods": index, "tables": grid.get("tables", {})}, indent=2))
    for s in specs:  # paths as seen from here: workers may start elsewhere
        s["out_dir"] = str((root / s["out_dir"]).resolve())
        if "config" in s["method"]:
            s["method"]["config"] = str((root / s["method"]["config"]).resolve())
    if local:
        return [_run(s) for s in specs]
    ray = require("ray", "experiments")
    with ray_session(address, num_cpus):
        task = ray.remote(_run)
        refs = [task.options(num_cpus=s["threads"], max_retries=0).remote(s) for s in specs]
        return ray.get(refs)


def grid_status(grid_path, results: Optional[str] = None, only: Optional[List[str]] = None) -> List[Dict[str, Any]]:
    """Where each trial of a grid stands, read from its folder: ``state`` is ``done``,
    ``part-way`` (``updates`` of ``budget`` checkpointed) or ``not started``; ``s_per_update`` is
    the trial's own median wall clock per update (``curve.csv``), or, for a trial not yet timed,
    the mean of that over the grid's timed trials of the same algorithm and config; ``hours_left`` what the rest
    of its budget costs at that rate (None where nothing of its kind has been timed). Model-based
    baselines have no budget: ``done`` or ``not started``."""
    import csv

    grid, specs = _grid_specs(grid_path, results, only)
    rows = []
    for s in specs:
        out = Path(s["out_dir"])
        budget = s["method"].get("updates")
        row = {"method": s["name"], "seed": s["seed"], "budget": budget, "updates": 0, "s_per_update": None,
               "hours_left": 0.0 if (out / "done").exists() else None}
        if (out / "done").exists():
            row["state"] = "done"
            row["updates"] = budget
        elif (out / "state.json").exists():
            row["state"] = "part-way"
            row["updates"] = int(json.loads((out / "state.json").read_text())["updates"])
        else:
            row["state"] = "not started"
        curve = out / "curve.csv"
        if curve.exists():
            walls = [float(r["wall_s"]) for r in csv.DictReader(curve.open()) if r.get("wall_s")]
            # wall_s restarts at 0 when a trial resumes: the per-update times are the positive steps
            steps = [b - a for a, b in zip([0.0] + walls, walls) if b - a > 0]
            # the median: a paused or shared stretch (kill -STOP, another job) inflates a few steps only
            row["s_per_update"] = float(np.median(steps)) if steps else None
        rows.append(row)
    for row, s in zip(rows, specs):
        if row["s_per_update"] is None and row["budget"]:
            kin = [r["s_per_update"] for r, t in zip(rows, specs) if r["s_per_update"] is not None
                   and t["method"].get("algo") == s["method"].get("algo") and t["method"].get("config") == s["method"].get("config")]
            row["s_per_update"] = sum(kin) / len(kin) if kin else None
        if row["state"] != "done" and row["budget"] and row["s_per_update"] is not None:
            row["hours_left"] = (row["budget"] - row["updates"]) * row["s_per_update"] / 3600
    return rows
