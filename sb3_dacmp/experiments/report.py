"""Turn a results folder into the paper's comparison: a table (markdown + CSV, mean +- std over
seeds, the paper's numbers beside) and the learning-curve figure (mean lines, std bands, the
model-based baselines as horizontal lines, as the paper's Fig. 5)."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from envs.space_manipulator.task import METRICS as TASK_METRICS

from ..optional import require

# The paper's Table 2 (ASR, ABAE, APE, AOE: mean +- std over its seeds), for the comparison column.
PAPER_TABLE2 = {
    "DACMP": (0.9080, 0.0322, 0.0156, 0.0457),
    "TD3": (0.0740, 0.0442, 0.0166, 0.1621),
    "RTPC": (0.7187, 0.0407, 0.0311, 0.0372),
    "RTPC-9D": (0.7273, 0.0450, 0.0294, 0.0360),
    "PPO": (0.0093, 0.0690, 0.2532, 0.1636),
    "RRT*+PID": (0.3367, 0.0632, 0.0929, 0.0814),
}
# Tables 3-4 (ablations), same columns; keys as the method names of experiments/table3.yml.
PAPER_ABLATIONS = {
    "w/o dual-agent": (0.0000, 0.0062, 0.4498, 1.6027),
    "w/o TESG": (0.5645, 0.0451, 0.0306, 0.0718),
    "w/o RRT*": (0.7467, 0.0382, 0.0296, 0.0687),
    "w/o PID": (0.6447, 0.0553, 0.0192, 0.0535),
    "linear blending": (0.4813, 0.0500, 0.0360, 0.0797),
}
PAPER = {**PAPER_TABLE2, **PAPER_ABLATIONS}
METRICS = tuple(TASK_METRICS)
CURVE_PANELS = (("ASR", ""), ("ABAE", "rad"), ("APE", "m"), ("AOE", "rad"))


def collect(results) -> Dict[str, Dict[str, Any]]:
    """Per method: the finished seeds' results and curves (unfinished trials are listed apart)."""
    results = Path(results)
    index_path = results / "index.json"
    if not index_path.exists():
        raise ValueError(f"{results}: no index.json (not a results folder written by 'experiments run')")
    index = json.loads(index_path.read_text())["methods"]
    out: Dict[str, Dict[str, Any]] = {}
    for name, folder in index.items():
        entry = {"results": [], "curves": [], "seeds": [], "unfinished": [], "updates": set()}
        for trial in sorted((results / folder).glob("seed*")):
            seed = int(trial.name[4:])
            if not (trial / "done").exists():
                entry["unfinished"].append(seed)
                continue
            res = json.loads((trial / "result.json").read_text())
            entry["results"].append(res)
            entry["seeds"].append(seed)
            entry["updates"].add(res.get("config", {}).get("updates"))
            if (trial / "curve.csv").exists():
                entry["curves"].append(list(csv.DictReader((trial / "curve.csv").open())))
        out[name] = entry
    return out


def _mean_std(values: List[float]):
    """Mean and sample std; the std is None for one seed (undefined, not zero)."""
    v = np.asarray(values, float)
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else None


def table(data: Dict[str, Dict[str, Any]]) -> List[Dict[str, Any]]:
    rows = []
    for name, e in data.items():
        if not e["results"]:
            continue
        row = {"method": name, "seeds": len(e["results"]),
               "updates": "/".join(str(u) for u in sorted(x for x in e["updates"] if x is not None)) or "-"}
        for k in METRICS:
            row[k], row[f"{k}_std"] = _mean_std([r[k] for r in e["results"]])
        paper = PAPER.get(name)
        row["paper_ASR"] = paper[0] if paper else None
        rows.append(row)
    return rows


def table_slug(title: str) -> str:
    """The file stem of a sub-table: the title in lower case, other characters than letters and
    digits as ``_`` (``Table 3`` -> ``table_3``)."""
    return "".join(c if c.isalnum() else "_" for c in title.lower()).strip("_")


def write_report(results, out: Optional[str] = None) -> Dict[str, Path]:
    """Write ``table.md``, ``table.csv`` and ``curves.png`` into ``out`` (default: the results folder),
    and for each sub-table the grid declares (``tables:``, e.g. the paper's Tables 3 and 4 from one
    ablation grid) ``<stem>.md``, ``.csv`` and ``curves_<stem>.png`` (stem: :func:`table_slug`) with
    its rows in order."""
    data = collect(results)
    out = Path(out or results)
    written = _write(data, out, "table", "curves")
    if written is None:
        raise ValueError(f"{results}: no finished trial yet")
    tables = json.loads((Path(results) / "index.json").read_text()).get("tables", {})
    for title, names in tables.items():
        missing = [n for n in names if n not in data]
        if missing:
            raise ValueError(f"{results}: table {title!r} names {missing}, not methods of this results folder")
        part = _write({n: data[n] for n in names}, out, table_slug(title), f"curves_{table_slug(title)}")
        if part is not None:
            written.update({f"{k} ({title})": v for k, v in part.items()})
    return written


def _write(data: Dict[str, Dict[str, Any]], out: Path, table_name: str, figure_name: str) -> Optional[Dict[str, Path]]:
    rows = table(data)
    if not rows:
        return None
    out.mkdir(parents=True, exist_ok=True)
    md, csv_path, fig = out / f"{table_name}.md", out / f"{table_name}.csv", out / f"{figure_name}.png"
    keys = ["method", "seeds", "updates"] + [x for k in METRICS for x in (k, f"{k}_std")] + ["paper_ASR"]
    with csv_path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    head = "| method | seeds | updates | ASR | SSR | ABAE [rad] | APE [m] | AOE [rad] | collision rate | paper ASR |"
    lines = [head, "|" + "---|" * 10]
    for r in rows:
        cells = [f"{r[k]:.4f}" + (f" ± {r[k + '_std']:.4f}" if r[k + "_std"] is not None else "") for k in METRICS]
        paper = f"{r['paper_ASR']:.4f}" if r["paper_ASR"] is not None else "-"
        lines.append(f"| {r['method']} | {r['seeds']} | {r['updates']} | " + " | ".join(cells) + f" | {paper} |")
    pending = {n: e["unfinished"] for n, e in data.items() if e["unfinished"]}
    if pending:
        lines.append("")
        lines.append("Unfinished (not in the table): " + ", ".join(f"{n} seeds {s}" for n, s in pending.items()))
    md.write_text("\n".join(lines) + "\n")
    _figure(data, fig)
    return {"table_md": md, "table_csv": csv_path, "figure": fig}


def _figure(data: Dict[str, Dict[str, Any]], path: Path) -> None:
    matplotlib = require("matplotlib", "plots")

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    # the model-based baselines as horizontal lines, each its own dash pattern and shade of grey
    levels = [name for name, e in data.items() if e["results"] and not e["curves"]]
    styles = {name: (("--", ":", "-.", (0, (5, 1, 1, 1)))[k % 4], str(0.2 + 0.5 * k / max(1, len(levels) - 1)))
              for k, name in enumerate(levels)}
    for ax, (metric, unit) in zip(axes.flat, CURVE_PANELS):
        for name, e in data.items():
            if not e["results"]:
                continue
            if not e["curves"]:  # a model-based baseline: its evaluated level
                level = float(np.mean([r[metric] for r in e["results"]]))
                ls, grey = styles[name]
                ax.axhline(level, ls=ls, color=grey, label=name)
                continue
            col = f"eval_{metric}"
            series = []
            for curve in e["curves"]:
                pts = [(int(r["update"]), float(r[col])) for r in curve if r.get(col) not in (None, "")]
                if not pts:  # no periodic evaluation: the training episodes
                    pts = [(int(r["update"]), float(r[metric])) for r in curve if r.get(metric) not in (None, "")]
                series.append(dict(pts))
            common = sorted(set.intersection(*(set(s) for s in series))) if series else []
            if not common:
                continue
            y = np.array([[s[u] for u in common] for s in series])
            mean, std = y.mean(0), y.std(0, ddof=1) if len(y) > 1 else np.zeros(len(common))
            marker = "o" if len(common) < 3 else None  # a curve of one or two points (TD3's short budget) shows
            (line,) = ax.plot(common, mean, marker=marker, label=f"{name} ({len(y)} seed{'s' if len(y) > 1 else ''})")
            ax.fill_between(common, mean - std, mean + std, color=line.get_color(), alpha=0.2)
        ax.set_xlabel("update (epoch)")
        ax.set_ylabel(f"{metric} [{unit}]" if unit else metric)
        ax.grid(alpha=0.3)
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
