"""The held-out table of this folder: each seed's model alone and with the optimiser fallback on the
same 1000 index-scheme PyBullet episodes of evaluation seed 2027, paired, and the mean +- std over
the seeds: ``python benchmarks/results/hybrid/summary.py`` (from the repository root)."""
import json
from pathlib import Path

import numpy as np

here = Path(__file__).parent
rows, asr = [], {"alone": [], "fallback": []}
print("| model (default config, 50 updates) | alone: ASR | contacts | + fallback (gate 0.07): ASR | contacts | handed over | "
      "ASR of the handed | won / lost | planning per handed [s] |")
print("|---|---|---|---|---|---|---|---|---|")
for s in (0, 1, 2):
    a_path, f_path = here / f"nominal_alone_s{s}_seed2027_index1000.json", here / f"nominal_gate0.07_s{s}_seed2027_index1000.json"
    if not (a_path.exists() and f_path.exists()):
        continue
    a, f = json.loads(a_path.read_text()), json.loads(f_path.read_text())
    ok_a = np.array([r["success"] for r in a["per_episode"]], bool)
    ok_f = np.array([r["success"] for r in f["per_episode"]], bool)
    fb = f["fallback"]
    asr["alone"].append(a["ASR"])
    asr["fallback"].append(f["ASR"])
    t = np.array([r["fallback_planning_time"] for r in f["per_episode"] if r["fallback"]])
    print(f"| seed {s} | {a['ASR']:.3f} | {a['collision_rate']:.3f} | {f['ASR']:.3f} | {f['collision_rate']:.3f} | "
          f"{fb['episodes_handed']:.3f} | {fb['asr_handed']:.3f} | {int((ok_f & ~ok_a).sum())} / {int((ok_a & ~ok_f).sum())} | "
          f"{np.median(t):.1f} (median), {t.mean():.1f} (mean) |")
if len(asr["alone"]) > 1:
    m = {k: (np.mean(v), np.std(v, ddof=1)) for k, v in asr.items()}  # the sample std, as the grid report
    print(f"| mean ± std over {len(asr['alone'])} seeds | {m['alone'][0]:.3f} ± {m['alone'][1]:.3f} | | "
          f"{m['fallback'][0]:.3f} ± {m['fallback'][1]:.3f} | | | | | |")
