"""Each gate's result from two evaluations of the same episodes (``--episode-scheme index``): the
model alone (BASE.json) and with the optimiser fallback at the lowest gate (FALLBACK.json). A
higher gate hands over a subset of FALLBACK's episodes, each of which plays out as it did there
(episodes are independent and deterministic); the others as in BASE:
``python benchmarks/results/hybrid/gates.py BASE.json FALLBACK.json 0.06 0.07 0.08``.
"""
import json
import sys

import numpy as np

base = json.load(open(sys.argv[1]))["per_episode"]
fb = json.load(open(sys.argv[2]))
lowest = fb["config"]["fallback"]["gate"]
fb = fb["per_episode"]
assert len(base) == len(fb)
for b, f in zip(base, fb):  # an episode not handed over is the model's own, to the bit
    if not f["fallback"]:
        assert (b["success"], b["ape"], b["abae"]) == (f["success"], f["ape"], f["abae"]), "not the same episodes"
ok_base = np.array([b["success"] for b in base], float)
print(f"{len(base)} episodes; the model alone: ASR {ok_base.mean():.3f}, contacts {np.mean([b['collision'] for b in base]):.3f}")
for g in [float(x) for x in sys.argv[3:]]:
    if g < lowest:
        raise SystemExit(f"gate {g} is below the fallback run's {lowest}")
    hand = np.array([f["fallback"] and f["fallback_forecast"] >= g for f in fb])
    ok = np.where(hand, [f["success"] for f in fb], ok_base)
    col = np.where(hand, [f["collision"] for f in fb], [b["collision"] for b in base])
    plan = np.array([f.get("fallback_planning_time", 0.0) if h else 0.0 for f, h in zip(fb, hand)])
    won, lost = int(((ok == 1) & (ok_base == 0)).sum()), int(((ok == 0) & (ok_base == 1)).sum())
    print(f"gate {g:.3f}: handed {hand.mean():.3f}, ASR {ok.mean():.3f} ({won} won / {lost} lost), contacts {col.mean():.3f}, "
          f"planning {plan.sum() / len(fb):.2f} s per episode ({plan[hand].mean() if hand.any() else 0:.1f} s per handed)")
