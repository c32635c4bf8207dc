"""Success by how far the goal configuration lies from the start (this folder's diagnosis):
``PYTHONPATH=. python benchmarks/results/goal_reach/goal_distance.py EVAL.json SEED [GOAL_CHOICE]``.

EVAL.json: an evaluation of the shipped reference written with ``--episode-scheme index`` (episode
k seeded by (SEED, k)); each episode's start is re-drawn in a PyBullet env with the model's env
options (or GOAL_CHOICE), and its goal's largest joint displacement from the start binned.
"""
import json
import sys

import numpy as np

from envs.space_manipulator.env import SpaceManipulatorEnv
from sb3_dacmp.evaluation import load_model, model_env_kwargs

path, seed = sys.argv[1], int(sys.argv[2])
kw = model_env_kwargs(load_model("reference"))
if len(sys.argv) > 3:
    kw["goal_choice"] = sys.argv[3]
env = SpaceManipulatorEnv(**kw)
rows = []
for k, e in enumerate(json.load(open(path))["per_episode"]):
    env.set_episode_seeds(seed, k, 100000)
    _, info = env.reset()
    g = info["goal_joint_angles"]
    rows.append((np.abs(np.asarray(g) - info["joint_angles"]).max() if g is not None else np.nan, e["success"], e["ape"]))
env.close()
rows = np.array(rows)
print(f"goal_choice {kw['goal_choice']}, {len(rows)} episodes of seed {seed}")
for lo, hi in ((0, 2), (2, 3), (3, 4), (4, 5), (5, 6), (6, 99)):
    m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
    asr = f"{rows[m, 1].mean():.3f}" if m.any() else "-"
    print(f"largest joint displacement [{lo}, {hi}) rad: {m.sum()} episodes, ASR {asr}, ending > 0.2 m off {(rows[m, 2] > 0.2).sum()}")
print("no goal:", int(np.isnan(rows[:, 0]).sum()))
