"""The paper's points: the reference alone against the reference with one or more optimiser
fallbacks, on the same 200 PyBullet episodes a point of one evaluation seed:
``python benchmarks/results/hybrid/points_table.py [--seed S] [FALLBACK_JSON ...]`` (from the
repository root; default: held-out seed 2027 and the open-loop fallback at gate 0.07).

The episodes a fallback does not take over are the model's own to the bit, so the reference
alone's ASR on the taken-over ones follows from the two runs: (ASR_alone - (1 - h) ASR_kept) / h,
with h the share taken over. The table gives it beside the fallback's ASR on the same episodes."""
import argparse
import json
from pathlib import Path

here = Path(__file__).parent
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--seed", type=int, default=2027)
parser.add_argument("runs", nargs="*", type=Path)
args = parser.parse_args()
runs = args.runs or [here / f"points_gate0.07_seed{args.seed}.json"]
alone = {p["label"]: p for p in json.loads((here.parent / "goal_reach" / f"points_reach5_seed{args.seed}.json").read_text())["points"]}


def name(fb):
    parts = [f"gate {fb['gate']}"]
    if fb.get("replan_every"):
        parts.append(f"re-solved every {fb['replan_every']}")
    if fb.get("target_tolerance") is not None:
        parts.append(f"on the target moving {fb['target_tolerance']}: {fb['on_target_motion'].replace('_', ' ')}")
    return ", ".join(parts)


for path in runs:
    run = json.loads(path.read_text())
    assert run["seed"] == args.seed, f"{path} is of seed {run['seed']}"
    print(f"\n{path.name} ({name(run['fallback'])}; {run['episodes']} episodes a point, seed {args.seed})\n")
    watch = run["fallback"].get("target_tolerance") is not None
    print("| scenario | paper | alone: ASR (contacts) | + fallback: ASR (contacts) | handed over | handed: alone → fallback |"
          + (" handed back / re-solves per handed |" if watch else ""))
    print("|---|---|---|---|---|---|" + ("---|" if watch else ""))
    for p in run["points"]:
        a, f = alone[p["label"]], p["fallback"]
        paper = f"{p['paper']:.2f}" if isinstance(p["paper"], float) else p["paper"]
        h = f["episodes_handed"]
        if h > 0:
            kept = f["asr_kept"] if f["asr_kept"] is not None else 0.0
            handed = f"{(a['ASR'] - (1 - h) * kept) / h:.3f} → {f['asr_handed']:.3f} ({round(h * run['episodes'])} episodes)"
        else:
            handed = "none"
        back = ""
        if watch:
            hb, rs = f.get("handed_back"), f.get("motion_replans")
            back = f" {'–' if hb is None else f'{hb:.2f}'} / {'–' if rs is None else f'{rs:.2f}'} |"
        print(f"| {p['label']} | {paper} | {a['ASR']:.3f} ({a['collision_rate']:.3f}) | {p['ASR']:.3f} ({p['collision_rate']:.3f}) | "
              f"{h:.3f} | {handed} |{back}")
