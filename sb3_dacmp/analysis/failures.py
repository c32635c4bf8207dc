"""Why the episodes of an evaluation failed: ``python -m sb3_dacmp.analysis.failures EVAL.json [EVAL.json ...]``.

An episode succeeds when the position, orientation and bus-attitude thresholds (0.05 m, 0.1 rad,
0.05 rad; section 4.1) hold on each of its final 10 steps. The per-episode APE, AOE and ABAE of an
evaluation JSON (``python -m sb3_dacmp.evaluate ... --json``) are the means of the errors over
those same 10 steps, so a failed episode can be told apart by which means lie above their
thresholds: each failure falls in one class — the set of criteria whose mean is over (``att``,
``ori``, ``pos`` and their combinations), or ``window`` when every mean is within its threshold
and the episode failed only because some step of the window was not. ``near`` counts the
failures whose every exceeded mean is within 20 % of its threshold (a small improvement of that
criterion would turn them into successes). Collisions are counted among the failures too, and,
where the records hold it (evaluations made since the diagnostic exists), ``at stop``: failures
whose last step pushed a joint into its stop (``joint_stop_at_end``); ``—`` where they do not.
"""

from __future__ import annotations

import argparse
import itertools
import json
from pathlib import Path
from typing import Dict, List, Sequence

from envs.space_manipulator.task import DEFAULT_REWARD

THRESHOLDS = {"pos": ("ape", DEFAULT_REWARD.eps_pos), "ori": ("aoe", DEFAULT_REWARD.eps_ori), "att": ("abae", DEFAULT_REWARD.eps_att)}
CLASSES = ["+".join(c) for k in (1, 2, 3) for c in itertools.combinations(("pos", "ori", "att"), k)] + ["window"]


def read_evaluation(path: Path) -> dict:
    """An evaluation JSON (``python -m sb3_dacmp.evaluate ... --json``) that holds per-episode
    records; ValueError naming the file otherwise."""
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    data = json.loads(path.read_text())
    if "per_episode" not in data:
        raise ValueError(f"{path}: no per-episode records (write them with `python -m sb3_dacmp.evaluate ... --json`)")
    return data


def failure_class(record: dict) -> str:
    """``"success"``, or the failure's class: the criteria whose final-window mean lies over its
    threshold joined by ``+`` (``"att"``, ``"pos+ori"``, ...), ``"window"`` if none does."""
    if record["success"]:
        return "success"
    over = [name for name, (key, eps) in THRESHOLDS.items() if record[key] > eps]
    return "+".join(over) if over else "window"


def classify(records: Sequence[dict], near: float = 1.2) -> Dict[str, int]:
    """Counts of the failures of ``records`` (per-episode dicts) by class; also ``episodes``,
    ``failures``, ``near`` and ``collided`` (failures that touched the bus)."""
    out = {"episodes": len(records), "failures": 0, "near": 0, "collided": 0, **{c: 0 for c in CLASSES}}
    has_stop = bool(records) and all("joint_stop_at_end" in r for r in records)
    out["at stop"] = 0 if has_stop else None
    out["ASR"] = round(sum(bool(r["success"]) for r in records) / len(records), 3) if records else None
    for r in records:
        if r["success"]:
            continue
        out["failures"] += 1
        out["collided"] += int(bool(r.get("collision", 0.0)))
        if has_stop:
            out["at stop"] += int(bool(r["joint_stop_at_end"]))
        cls = failure_class(r)
        out[cls] += 1
        over = [] if cls == "window" else cls.split("+")
        if over and all(r[THRESHOLDS[n][0]] <= near * THRESHOLDS[n][1] for n in over):
            out["near"] += 1
    return out


def table(results: Dict[str, Dict[str, int]]) -> str:
    cols = ["episodes", "ASR", "failures", *CLASSES, "near", "collided", "at stop"]
    lines = ["| evaluation | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    for name, c in results.items():
        lines.append(f"| {name} | " + " | ".join("—" if c.get(k) is None else str(c[k]) for k in cols) + " |")
    return "\n".join(lines)


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.analysis.failures", description=__doc__.splitlines()[0])
    parser.add_argument("evaluations", nargs="+", type=Path, help="evaluation JSONs with per-episode records")
    parser.add_argument("--by", nargs="+", default=[], metavar="KEY",
                        help="also split each evaluation's episodes by these per-episode flags (e.g. collision "
                             "joint_stop_at_end): one row per combination, with its success rate")
    args = parser.parse_args(argv)
    results = {}
    for path in args.evaluations:
        try:
            data = read_evaluation(path)
        except ValueError as e:
            parser.error(str(e))
        records = data["per_episode"]
        results[path.stem] = classify(records)
        missing = [k for k in args.by if not all(k in r for r in records)]
        if missing:
            parser.error(f"{path}: --by {missing}: not in every per-episode record (keys: {sorted(records[0])})")
        for flags, group in split(records, args.by).items():
            results[f"{path.stem}, " + ", ".join(f"{k}={int(v)}" for k, v in zip(args.by, flags))] = classify(group)
    print(table(results))
    return 0


def split(records: Sequence[dict], keys: Sequence[str]) -> Dict[tuple, List[dict]]:
    """``records`` grouped by the truth values of ``keys`` (sorted combinations, empty ones left out)."""
    groups: Dict[tuple, List[dict]] = {}
    if keys:
        for r in records:
            groups.setdefault(tuple(bool(r[k]) for k in keys), []).append(r)
    return dict(sorted(groups.items()))


if __name__ == "__main__":
    raise SystemExit(main())
