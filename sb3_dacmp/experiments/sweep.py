"""Robustness sweeps (paper section 4.4, Figs. 9-13): one trained model (or a model-based
baseline), evaluated without fine-tuning on the PyBullet env at each value of one scenario
keyword, the points in parallel as Ray tasks.

``python -m sb3_dacmp.experiments sweep (--model M.zip | --expert rrt|gjm|rrt-closed) --scenario NAME
--values 0,1,2 [--episodes 1000] [--extra KEY=VALUE ...] [--out DIR] [--address ADDR]`` writes
``<out>/<label>_<scenario>.json`` (every point's metrics) and ``.png``: the paper's form — bars
for ABAE, APE, AOE per value, the ASR as a curve on its own axis, the nominal ASR (value 0 or
the scenario's default) as a marker.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import fields
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

from envs.space_manipulator.task import METRICS

from ..evaluation import EXPERT_KINDS
from ..optional import require
from .runner import ray_session

EXPERTS = tuple(EXPERT_KINDS)


def scenario_names() -> List[str]:
    from envs.space_manipulator import Scenario

    return [f.name for f in fields(Scenario) if f.name != "randomize"]  # a sweep varies one fixed scenario's value


def _point(model_path: Optional[str], expert: Optional[str], env_kwargs: Dict[str, Any], episodes: int, seed: int,
           n_envs: int) -> Dict[str, Any]:
    import torch as th

    from ..evaluation import evaluate_expert, evaluate_model, load_model, planner_kwargs

    th.set_num_threads(1)
    if expert is not None:
        kw = planner_kwargs(expert, seed)
        res = evaluate_expert(episodes, seed, n_envs, env_kwargs, kw, kind=expert)
    else:
        res = evaluate_model(load_model(Path(model_path)), episodes, seed, n_envs, env_kwargs)
    res.pop("per_episode")
    return res


def _check_subject(model: Optional[str], expert: Optional[str]) -> Optional[str]:
    """The model's path (``"reference"`` resolved to the shipped model), after checking that
    exactly one of model and expert is given."""
    if (model is None) == (expert is None):
        raise ValueError(f"give exactly one of model (a saved model) or expert (one of {EXPERTS})")
    if expert is not None and expert not in EXPERTS:
        raise ValueError(f"expert must be one of {EXPERTS}, got {expert!r}")
    if model is None:
        return None
    from ..reference import resolve_model_argument

    path = resolve_model_argument(model)
    if not path.exists():
        raise ValueError(f"model {model}: no such file")
    return str(path.resolve())


def _points(scenario: str, values: Sequence[float], extra: Dict[str, Any], backend: str) -> List[Dict[str, Any]]:
    """The env keywords of every point, each checked by building the env here (a bad value is
    refused before any worker starts)."""
    from envs.space_manipulator import SpaceManipulatorEnv

    names = scenario_names()
    if scenario not in names:
        raise ValueError(f"scenario must be one of {names}, got {scenario!r}")
    if not values:
        raise ValueError("values must hold at least one value")
    bad = sorted(set(extra) - set(names) - {"episode_steps"})
    if bad:
        raise ValueError(f"extra keywords {bad} are not scenario keywords ({names})")
    points = []
    for v in values:
        kw = {"backend": backend, **extra, scenario: v}
        SpaceManipulatorEnv(**kw).close()
        points.append(kw)
    return points


def _write(report: Dict[str, Any], out: str, stem: str) -> None:
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"{stem}.json").write_text(json.dumps(report, indent=2))  # stem, not with_suffix: labels hold dots
    plot_sweep(report, out_dir / f"{stem}.png")


def _sha256(path: Optional[str]) -> Optional[str]:
    """The model file's digest: a report names its model by the argument given (``reference``, a
    path), which may later hold another model; the digest says which one was evaluated."""
    return None if path is None else hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _report(label, scenario, values, extra, episodes, seed, backend, model, expert, results, sha=None) -> Dict[str, Any]:
    rows = [{"value": v, **{k: r[k] for k in METRICS}} for v, r in zip(values, results)]
    return {"label": label, "scenario": scenario, "extra": extra, "episodes": episodes, "seed": seed, "backend": backend,
            "model": model, "model_sha256": sha, "expert": expert, "points": rows}


def run_sweep(scenario: str, values: Sequence[float], model: Optional[str] = None, expert: Optional[str] = None,
              episodes: int = 1000, seed: int = 0, extra: Optional[Dict[str, Any]] = None, out: str = "benchmarks/results/sweeps",
              label: Optional[str] = None, address: Optional[str] = None, num_cpus: Optional[int] = None,
              n_envs_per_point: int = 1, backend: str = "pybullet") -> Dict[str, Any]:
    """Evaluate at each value of ``scenario`` (plus ``extra`` keywords fixed), write JSON + figure."""
    ray = require("ray", "experiments")

    path = _check_subject(model, expert)
    extra = dict(extra or {})
    points = _points(scenario, values, extra, backend)
    label = label or (Path(path).stem if model else f"{expert}_pid")
    with ray_session(address, num_cpus):
        task = ray.remote(_point)
        refs = [task.options(num_cpus=n_envs_per_point).remote(path, expert, kw, episodes, seed, n_envs_per_point) for kw in points]
        results = ray.get(refs)
    report = _report(label, scenario, list(values), extra, episodes, seed, backend, model, expert, results, _sha256(path))
    _write(report, out, f"{label}_{scenario}")
    return report


# --- a suite of sweeps (experiments/robustness.yml) --------------------------------------------
_SUITE_KEYS = {"name", "episodes", "seed", "out", "sweeps", "paper_nominal"}
_SWEEP_KEYS = {"scenario", "values", "extra", "paper"}


def load_suite(path) -> Dict[str, Any]:
    """A suite file: ``episodes``, ``seed``, ``out``, ``paper_nominal`` (the paper's ASR without any
    scenario, for the comparison's relative ASR; optional) and ``sweeps: {name: {scenario
    (default: the name), values, extra, paper: {value: read-off ASR or text}}}``; unknown keys
    refused."""
    import yaml

    path = Path(path)
    if not path.exists():
        raise ValueError(f"suite file {path}: no such file")
    data = yaml.safe_load(path.read_text()) or {}
    bad = sorted(set(data) - _SUITE_KEYS)
    if bad:
        raise ValueError(f"suite {path}: unknown key(s) {bad}; accepted: {sorted(_SUITE_KEYS)}")
    sweeps = data.get("sweeps")
    if not isinstance(sweeps, dict) or not sweeps:
        raise ValueError(f"suite {path}: 'sweeps' must map sweep names to {{values: [...], ...}}")
    for name, sw in sweeps.items():
        if not isinstance(sw, dict) or "values" not in sw:
            raise ValueError(f"suite {path}: sweep {name!r} needs 'values'")
        bad = sorted(set(sw) - _SWEEP_KEYS)
        if bad:
            raise ValueError(f"suite {path}: sweep {name!r} has unknown key(s) {bad}; accepted: {sorted(_SWEEP_KEYS)}")
        sw.setdefault("scenario", name)
        sw["values"] = [float(v) for v in sw["values"]]
        sw.setdefault("extra", {})
        sw.setdefault("paper", {})
        sw["paper"] = {float(k): v for k, v in sw["paper"].items()}
    nominal = data.get("paper_nominal")
    if nominal is not None and (isinstance(nominal, bool) or not isinstance(nominal, (int, float)) or not 0 < nominal <= 1):
        raise ValueError(f"suite {path}: paper_nominal must be an ASR in (0, 1], got {nominal!r}")
    return {"name": data.get("name", path.stem), "episodes": int(data.get("episodes", 1000)), "seed": int(data.get("seed", 0)),
            "out": data.get("out", "benchmarks/results/sweeps"), "sweeps": sweeps,
            "paper_nominal": None if nominal is None else float(nominal)}


def run_suite(suite_path, model: Optional[str] = None, expert: Optional[str] = None, episodes: Optional[int] = None,
              only: Optional[Sequence[str]] = None, label: Optional[str] = None, out: Optional[str] = None,
              address: Optional[str] = None, num_cpus: Optional[int] = None, backend: str = "pybullet") -> Dict[str, Any]:
    """Every sweep of a suite for one model or baseline, all points queued on Ray at once (so the
    cores stay busy across sweeps); each sweep's JSON and figure written as soon as its points are
    in, a sweep whose file already holds the same evaluation skipped (an interrupted suite
    continues); then ``<label>_summary.md`` / ``.json``: every point, and the paper's read-off
    points beside ours."""
    ray = require("ray", "experiments")

    suite = load_suite(suite_path)
    path = _check_subject(model, expert)
    episodes = int(episodes or suite["episodes"])
    seed, out = suite["seed"], out or suite["out"]
    label = label or (Path(path).stem if model else f"{expert}_pid")
    names = list(suite["sweeps"])
    if only:
        unknown = sorted(set(only) - set(names))
        if unknown:
            raise ValueError(f"--only names unknown sweeps {unknown}; the suite has {names}")
        names = [n for n in names if n in only]
    sha = _sha256(path)
    plan = {}
    for name in names:
        sw = suite["sweeps"][name]
        plan[name] = (sw, _points(sw["scenario"], sw["values"], dict(sw["extra"]), backend))
    reports, todo = {}, []
    for name, (sw, pts) in plan.items():
        f = Path(out) / f"{label}_{name}.json"
        if f.exists():
            old = json.loads(f.read_text())
            same = (old.get("episodes"), old.get("seed"), old.get("backend"), old.get("extra"), [p["value"] for p in old["points"]]) \
                == (episodes, seed, backend, sw["extra"], sw["values"]) and old.get("model") == model and old.get("expert") == expert \
                and old.get("model_sha256") == sha  # the same model file: "reference" may name another model by now
            if same:
                reports[name] = old
                continue
        todo.append(name)
    if todo:
        with ray_session(address, num_cpus):
            task = ray.remote(_point)
            refs = {name: [task.options(num_cpus=1).remote(path, expert, kw, episodes, seed, 1) for kw in plan[name][1]] for name in todo}
            for name in todo:  # in suite order; the later sweeps' points run meanwhile
                sw = plan[name][0]
                rep = _report(label, sw["scenario"], sw["values"], sw["extra"], episodes, seed, backend, model, expert, ray.get(refs[name]),
                              sha)
                rep["sweep"] = name
                _write(rep, out, f"{label}_{name}")
                reports[name] = rep
    summary = {"label": label, "suite": str(suite_path), "episodes": episodes, "seed": seed, "backend": backend,
               "model": model, "expert": expert, "sweeps": {n: reports[n] for n in names}}
    Path(out, f"{label}_summary.json").write_text(json.dumps(summary, indent=2))
    Path(out, f"{label}_summary.md").write_text(summary_markdown(summary, {n: suite["sweeps"][n]["paper"] for n in names}))
    return summary


def _nominal_asr(rep: Dict[str, Any]) -> Optional[float]:
    """The ASR at the sweep's nominal value 0, or None if it was not swept."""
    pts = [p for p in rep["points"] if p["value"] == 0.0]
    return pts[0]["ASR"] if pts else None


def summary_markdown(summary: Dict[str, Any], paper: Dict[str, Dict[float, Any]]) -> str:
    """The paper's read-off points beside ours, then every point of every sweep."""
    lines = [f"# Robustness sweeps: {summary['label']} ({summary['episodes']} {summary['backend']} episodes per point, seed {summary['seed']})", ""]
    lines += ["| sweep | value | paper ASR (read off) | ASR here | nominal ASR here |", "|---|---|---|---|---|"]
    for name, rep in summary["sweeps"].items():
        pts = {p["value"]: p for p in rep["points"]}
        nominal = _nominal_asr(rep)
        for v, ref in paper.get(name, {}).items():
            ours = f"{pts[v]['ASR']:.3f}" if v in pts else "not run"
            lines.append(f"| {name} | {v:g} | {ref} | {ours} | {'—' if nominal is None else f'{nominal:.3f}'} |")
    lines += ["", "| sweep | value | ASR | SSR | collision rate | APE [m] | AOE [rad] | ABAE [rad] |", "|---|---|---|---|---|---|---|---|"]
    for name, rep in summary["sweeps"].items():
        for p in rep["points"]:
            lines.append(f"| {name} | {p['value']:g} | {p['ASR']:.3f} | {p['SSR']:.3f} | {p['collision_rate']:.3f} | "
                         f"{p['APE']:.4f} | {p['AOE']:.4f} | {p['ABAE']:.4f} |")
    return "\n".join(lines) + "\n"


def plot_sweep(report: Dict[str, Any], path: Path) -> None:
    """Bars for ABAE, APE, AOE per value; ASR as a curve on a second axis; the nominal ASR as a marker."""
    matplotlib = require("matplotlib", "plots")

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
    nominal = [p for p in pts if p["value"] == 0]  # every suite sweep holds its nominal value 0
    if nominal:
        ax2.axhline(nominal[0]["ASR"], color="k", ls=":", lw=1)
        ax2.plot([x[pts.index(nominal[0])]], [nominal[0]["ASR"]], "r*", ms=12, label="nominal ASR")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("ASR")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8, loc="upper left")
    extra = ", ".join(f"{k}={v}" for k, v in report.get("extra", {}).items())
    ax.set_title(f"{report['label']}: {report['scenario']}{f' ({extra})' if extra else ''}, {report['episodes']} episodes per point",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- several subjects side by side --------------------------------------------------------------
def compare_sweeps(suite_path, labels: Sequence[str], folder: Optional[str] = None, stem: str = "compare") -> Dict[str, Any]:
    """The suite's sweeps of several subjects (``labels``: the file prefixes ``sweeps`` wrote in
    ``folder``) side by side: ``<stem>.md`` (per point each subject's ASR and its ASR relative to
    its own nominal one, beside the paper's read-off ASR and, where the suite gives the paper's
    nominal ASR, the paper's relative one) and ``<stem>.png`` (one panel per sweep: relative ASR
    against the value, one line per subject, the paper's numeric read-offs as stars). The relative
    ASR compares the shape of a curve when the nominal ASRs differ (the paper's DACMP starts at
    0.908). A sweep no subject has on file is left out; a subject missing one sweep is named."""
    suite = load_suite(suite_path)
    folder = Path(folder or suite["out"])
    if not labels:
        raise ValueError("labels must name at least one subject (the prefix of its sweep files)")
    reports: Dict[str, Dict[str, Dict[str, Any]]] = {}
    missing = []
    for name, sw in suite["sweeps"].items():
        for label in labels:
            f = folder / f"{label}_{name}.json"
            if f.exists():
                rep = json.loads(f.read_text())
                if [p["value"] for p in rep["points"]] != sw["values"]:
                    raise ValueError(f"{f}: its values {[p['value'] for p in rep['points']]} are not the suite's {sw['values']}")
                reports.setdefault(name, {})[label] = rep
            else:
                missing.append((label, name))
    missing = [f"{label}_{name}" for label, name in missing if name in reports]  # a sweep no subject has is simply left out
    if not reports:
        raise ValueError(f"no sweep of {list(labels)} in {folder} (run `python -m sb3_dacmp.experiments sweeps {suite_path} ...` first)")
    pn = suite["paper_nominal"]
    rel = lambda asr, nom: f"{asr / nom:.2f}" if nom else "—"  # noqa: E731
    head = "| sweep | value | paper ASR | paper ÷ nominal |" + "".join(f" {lb} ASR | {lb} ÷ nominal |" for lb in labels)
    lines = [f"# Robustness sweeps side by side ({', '.join(labels)})", "",
             "ASR at each point and ASR ÷ the subject's own nominal ASR (value 0)"
             + (f"; the paper's nominal ASR is {pn:g} (Table 2)." if pn else "."), "",
             head, "|" + "---|" * (4 + 2 * len(labels))]
    for name, by_label in reports.items():
        paper = suite["sweeps"][name]["paper"]
        for v in suite["sweeps"][name]["values"]:
            ref = paper.get(v)
            cells = [name, f"{v:g}", "" if ref is None else str(ref),
                     rel(ref, pn) if isinstance(ref, (int, float)) and pn else ""]
            for label in labels:
                rep = by_label.get(label)
                if rep is None:
                    cells += ["not run", ""]
                    continue
                asr = next(p["ASR"] for p in rep["points"] if p["value"] == v)
                cells += [f"{asr:.3f}", rel(asr, _nominal_asr(rep))]
            lines.append("| " + " | ".join(cells) + " |")
    if missing:
        lines += ["", "Not on file: " + ", ".join(missing)]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{stem}.md").write_text("\n".join(lines) + "\n")
    _plot_compare(reports, suite, labels, folder / f"{stem}.png")
    return {"sweeps": reports, "missing": missing}


def _plot_compare(reports, suite, labels, path: Path) -> None:
    matplotlib = require("matplotlib", "plots")

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(reports)
    cols = min(4, len(names))
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.3 * cols, 2.7 * rows), squeeze=False)
    pn = suite["paper_nominal"]
    curves = {}  # (sweep, label) -> (values, ASR / the subject's nominal ASR)
    for name in names:
        for label in labels:
            rep = reports[name].get(label)
            nom = _nominal_asr(rep) if rep else None
            if nom:
                curves[name, label] = ([p["value"] for p in rep["points"]], [p["ASR"] / nom for p in rep["points"]])
    # every panel the same scale, raised to hold the highest ratio (a subject above its nominal)
    top = max([1.3] + [1.05 * max(r) for _, r in curves.values()])
    for ax, name in zip(axes.flat, names):
        for label in labels:
            if (name, label) in curves:
                ax.plot(*curves[name, label], "-o", ms=3, label=label)
        if pn:
            pts = [(v, a / pn) for v, a in suite["sweeps"][name]["paper"].items() if isinstance(a, (int, float))]
            if pts:
                ax.plot(*zip(*pts), "k*", ms=9, label="paper (read off)")
        ax.set_title(name, fontsize=8)
        ax.set_ylim(0, top)
        ax.axhline(1.0, color="grey", lw=0.5, ls=":")
        ax.tick_params(labelsize=7)
    spare = list(axes.flat)[len(names):]
    for ax in spare:
        ax.axis("off")
    axes.flat[0].set_ylabel("ASR ÷ nominal ASR", fontsize=8)
    handles, labs = [], []
    for ax in axes.flat:
        for h, lb in zip(*ax.get_legend_handles_labels()):
            if lb not in labs:
                handles.append(h)
                labs.append(lb)
    if spare:  # the legend in an empty panel, else inside a lone panel, else below the grid
        spare[0].legend(handles, labs, loc="center", fontsize=8)
        fig.tight_layout()
    elif len(names) == 1:
        axes.flat[0].legend(handles, labs, loc="lower left", fontsize=7)
        fig.tight_layout()
    else:
        fig.tight_layout(rect=(0, 0.08, 1, 1))
        fig.legend(handles, labs, loc="lower center", ncol=min(len(labs), 3), fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
