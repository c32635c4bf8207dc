"""The paper's points, the reference alone against the reference with the optimiser fallback, on
the same 200 PyBullet episodes a point of held-out seed 2027:
``python benchmarks/results/hybrid/points_table.py`` (from the repository root)."""
import json
from pathlib import Path

here = Path(__file__).parent
alone = {p["label"]: p for p in json.loads((here.parent / "goal_reach" / "points_reach5_seed2027.json").read_text())["points"]}
fb = json.loads((here / "points_gate0.07_seed2027.json").read_text())
print("| scenario | paper | alone: ASR (contacts) | + fallback, gate 0.07: ASR (contacts) | handed over | ASR of the handed |")
print("|---|---|---|---|---|---|")
for p in fb["points"]:
    a = alone[p["label"]]
    paper = f"{p['paper']:.2f}" if isinstance(p["paper"], float) else p["paper"]
    f = p["fallback"]
    print(f"| {p['label']} | {paper} | {a['ASR']:.3f} ({a['collision_rate']:.3f}) | {p['ASR']:.3f} ({p['collision_rate']:.3f}) | "
          f"{f['episodes_handed']:.3f} | {f['asr_handed']:.3f} |")
