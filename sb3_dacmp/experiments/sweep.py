"""Robustness sweeps (paper section 4.4, Figs. 9-13): one trained model (or a model-based
baseline), evaluated without fine-tuning on the PyBullet env at each value of one scenario
keyword, the points in parallel as Ray tasks.

``python -m sb3_dacmp.experiments sweep (--model M.zip | --expert rrt|gjm) --scenario NAME
--values 0,1,2 [--episodes 1000] [--extra KEY=VALUE ...] [--out DIR] [--address ADDR]`` writes
``<out>/<label>_<scenario>.json`` (every point's metrics) and ``.png``: the paper's form — bars
for ABAE, APE, AOE per value, the ASR as a curve on its own axis, the nominal ASR (value 0 or
the scenario's default) as a marker.
"""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from .runner import ray_session


def scenario_names() -> List[str]:
    from envs.space_manipulator import Scenario

    return [f.name for f in fields(Scenario)]


def _point(model_path: Optional[str], expert: Optional[str], env_kwargs: Dict[str, Any], episodes: int, seed: int,
           n_envs: int) -> Dict[str, Any]:
    import torch as th

    from ..evaluate import evaluate_expert, evaluate_model, load_model

    th.set_num_threads(1)
    if expert is not None:
        kw = {"planning_time": 0.5, "seed": seed} if expert == "rrt" else {}
        res = evaluate_expert(episodes, seed, n_envs, env_kwargs, kw, kind=expert)
    else:
        res = evaluate_model(load_model(Path(model_path)), episodes, seed, n_envs, env_kwargs)
    res.pop("per_episode")
    return res


def run_sweep(scenario: str, values: Sequence[float], model: Optional[str] = None, expert: Optional[str] = None,
              episodes: int = 1000, seed: int = 0, extra: Optional[Dict[str, Any]] = None, out: str = "benchmarks/results/sweeps",
              label: Optional[str] = None, address: Optional[str] = None, num_cpus: Optional[int] = None,
              n_envs_per_point: int = 1, backend: str = "pybullet") -> Dict[str, Any]:
    """Evaluate at each value of ``scenario`` (plus ``extra`` keywords fixed), write JSON + figure."""
    import ray

    if (model is None) == (expert is None):
        raise ValueError("give exactly one of model (a saved model) or expert ('rrt' or 'gjm')")
    if expert is not None and expert not in ("rrt", "gjm"):
        raise ValueError(f"expert must be 'rrt' or 'gjm', got {expert!r}")
    if model is not None and not Path(model).exists():
        raise ValueError(f"model {model}: no such file")
    names = scenario_names()
    if scenario not in names:
        raise ValueError(f"scenario must be one of {names}, got {scenario!r}")
    if not values:
        raise ValueError("values must hold at least one value")
    extra = dict(extra or {})
    bad = sorted(set(extra) - set(names) - {"episode_steps"})
    if bad:
        raise ValueError(f"extra keywords {bad} are not scenario keywords ({names})")
    from envs.space_manipulator import SpaceManipulatorEnv

    points = []
    for v in values:
        kw = {"backend": backend, **extra, scenario: v}
        SpaceManipulatorEnv(**kw).close()  # refuse a bad value here, not in a worker
        points.append(kw)
    label = label or (Path(model).stem if model else f"{expert}_pid")
    with ray_session(address, num_cpus):
        task = ray.remote(_point)
        path = str(Path(model).resolve()) if model else None
        refs = [task.options(num_cpus=n_envs_per_point).remote(path, expert, kw, episodes, seed, n_envs_per_point) for kw in points]
        results = ray.get(refs)
    rows = [{"value": v, **{k: r[k] for k in ("ASR", "SSR", "APE", "AOE", "ABAE", "collision_rate")}} for v, r in zip(values, results)]
    report = {"label": label, "scenario": scenario, "extra": extra, "episodes": episodes, "seed": seed, "backend": backend,
              "model": model, "expert": expert, "points": rows}
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{label}_{scenario}"  # not Path.with_suffix: a label such as "pulse0.1s" holds a dot
    (out_dir / f"{stem}.json").write_text(json.dumps(report, indent=2))
    plot_sweep(report, out_dir / f"{stem}.png")
    return report


def plot_sweep(report: Dict[str, Any], path: Path) -> None:
    """Bars for ABAE, APE, AOE per value; ASR as a curve on a second axis; the nominal ASR as a marker."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = report["points"]
    x = np.arange(len(pts))
    fig, ax = plt.subplots(figsize=(7, 4))
    width = 0.26
    for k, (key, unit) in enumerate((("ABAE", "rad"), ("APE", "m"), ("AOE", "rad"))):
        ax.bar(x + (k - 1) * width, [p[key] for p in pts], width, label=f"{key} [{unit}]")
    ax.set_xticks(x, [f"{p['value']:g}" for p in pts])
    ax.set_xlabel(report["scenario"])
    ax.set_ylabel("error")
    ax2 = ax.twinx()
    ax2.plot(x, [p["ASR"] for p in pts], "k-o", label="ASR")
    nominal = [p for p in pts if p["value"] == 0]
    if nominal:
        ax2.axhline(nominal[0]["ASR"], color="k", ls=":", lw=1)
        ax2.plot([x[pts.index(nominal[0])]], [nominal[0]["ASR"]], "r*", ms=12, label="nominal ASR")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("ASR")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper left")
    ax.set_title(f"{report['label']}: {report['scenario']} ({report['episodes']} episodes per point)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
