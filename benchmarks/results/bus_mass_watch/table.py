"""The paper's points on one evaluation seed: the reference alone, with the fallback as deployed
before the world watch (gate 0.07, the target watched with ``replan_turn``) and with the world
watch at step 3: ``python benchmarks/results/bus_mass_watch/table.py [--seed 2027]`` (from the
repository root). Every number is read from the committed runs named below."""
import argparse
import json
from pathlib import Path

here = Path(__file__).parent
parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--seed", type=int, default=2027)
args = parser.parse_args()


def points(path):
    return {p["label"]: p for p in json.loads(path.read_text())["points"]}


hybrid = here.parent / "hybrid"
alone = points(here.parent / "goal_reach" / f"points_reach5_seed{args.seed}.json")
before = points(hybrid / f"points_gate0.07_seed{args.seed}.json")  # open loop; the target points re-run watching it:
before.update(points(hybrid / f"points_gate0.07_replan_turn0.01_seed{args.seed}.json"))
before.update(points(hybrid / f"points_gate0.07_replan_turn0.01_checked_seed{args.seed}.json"))
watched = points(here / f"points_watch3_seed{args.seed}.json")


def cell(p):
    return f"{p['ASR']:.3f} ({p['collision_rate']:.3f})"


print(f"| scenario (200 PyBullet episodes, seed {args.seed}) | paper | alone | + fallback | + fallback watching the world | "
      "handed at reset / late | median estimates: bus mass, arm speed |")
print("|---|---|---|---|---|---|---|")
for label, p in watched.items():
    f = p["fallback"]
    paper = f"{p['paper']:.2f}" if isinstance(p["paper"], float) else p["paper"]
    print(f"| {label} | {paper} | {cell(alone[label])} | {cell(before[label])} | **{cell(p)}** | "
          f"{f['episodes_handed']:.3f} / {f['handed_late']:.3f} | {f['mass_estimate_median']:.2f}, {f['speed_estimate_median']:.2f} |")
