"""How well the rule's own reset-time forecast predicts its failures (this folder's diagnosis):
``PYTHONPATH=. python benchmarks/results/hybrid/gate_analysis.py EVAL.json SEED``.

EVAL.json: an evaluation of the shipped reference written with ``--episode-scheme index``; each
episode's start is re-drawn in a PyBullet env with the model's env options, and the chosen goal's
straight-path bus rotation (``momentum.straight_path_attitude``, nominal mass) and its largest joint
displacement are tabulated against the episode's outcome.
"""
import json
import sys

import numpy as np

from envs.space_manipulator import momentum
from envs.space_manipulator.env import SpaceManipulatorEnv
from sb3_dacmp.evaluation import load_model, model_env_kwargs

path, seed = sys.argv[1], int(sys.argv[2])
kw = model_env_kwargs(load_model("reference"))
env = SpaceManipulatorEnv(**kw)
rows = []
for k, e in enumerate(json.load(open(path))["per_episode"]):
    env.set_episode_seeds(seed, k, 100000)
    _, info = env.reset()
    g, q = info["goal_joint_angles"], info["joint_angles"]
    att = float(momentum.straight_path_attitude(q, np.asarray(g)[None])[0]) if g is not None else np.nan
    rows.append((att, np.abs(np.asarray(g) - q).max() if g is not None else np.nan, e["success"]))
env.close()
rows = np.array(rows)
print(f"goal_choice {kw['goal_choice']}, {len(rows)} episodes of seed {seed}, ASR {rows[:, 2].mean():.3f}")
for lo, hi in ((0, 0.03), (0.03, 0.06), (0.06, 0.08), (0.08, 0.1), (0.1, 9)):
    m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
    print(f"straight-path attitude [{lo}, {hi}) rad: {m.sum()} episodes, failures {int((1 - rows[m, 2]).sum())}")
for t in (0.05, 0.06, 0.07):
    m = rows[:, 0] >= t
    print(f"gate at {t}: {m.sum()} episodes flagged ({m.mean():.3f}), holding {int((1 - rows[m, 2]).sum())} of "
          f"{int((1 - rows[:, 2]).sum())} failures")
