"""Ship a trained model as the package's reference policy:
``python -m benchmarks.ship_reference --model runs/<name>/model.zip --eval benchmarks/results/<name>_eval.json
--train-command "..." --description "..."``.

Copies the model to ``sb3_dacmp/models/reference.zip`` and writes its card
``sb3_dacmp/models/reference.json``: what it is, the command that trained it, the model's own
hyperparameters (read from the saved model), and the 1000-episode PyBullet evaluation it is held
to (summary, the command that reproduces it, and the committed per-episode file, which
``tests/test_reference.py`` replays the first episodes of).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from sb3_dacmp.evaluation import load_model
from sb3_dacmp.reference import MODELS_DIR, REFERENCE_NAME

SUMMARY = ("ASR", "SSR", "APE", "AOE", "ABAE", "collision_rate", "episodes")
HYPER = ("n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range", "guidance_mode", "k_g", "her_updates",
         "her_minibatches", "grad_clip", "sigma_schedule", "residual_config", "seed", "policy_kwargs")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, required=True)
    parser.add_argument("--eval", type=Path, required=True, help="evaluate --json output of this model (PyBullet, per episode)")
    parser.add_argument("--train-command", required=True)
    parser.add_argument("--description", required=True)
    args = parser.parse_args(argv)
    model = load_model(args.model)
    ev = json.loads(args.eval.read_text())
    cfg = ev["config"]
    if cfg.get("env_kwargs", {}).get("backend", "pybullet") != "pybullet" or not cfg.get("deterministic", False):
        raise SystemExit(f"--eval {args.eval}: needs a deterministic PyBullet evaluation, got {cfg}")
    choice = cfg.get("env_kwargs", {}).get("goal_choice", "nearest")  # not in the model: the command must say it
    goal = "" if choice == "nearest" else f" --goal-choice {choice}"
    hyper = {}
    for k in HYPER:
        v = getattr(model, k, None)
        hyper[k] = v if isinstance(v, (int, float, str, bool, type(None))) else repr(v)
    card = {
        "name": REFERENCE_NAME,
        "description": args.description,
        "algorithm": type(model).__name__,
        "updates": int(getattr(model, "n_updates_done", 0)),
        "timesteps": int(model.num_timesteps),
        "train_command": args.train_command,
        "hyperparameters": hyper,
        "evaluation": {
            "command": (f"python -m sb3_dacmp.evaluate --model reference --episodes {cfg['episodes']} "
                        f"--seed {cfg['seed']} --n-envs {cfg['n_envs']}" + goal),
            "config": {k: cfg[k] for k in ("episodes", "seed", "n_envs", "env_kwargs", "deterministic")},
            "results": {k: ev[k] for k in SUMMARY},
            "per_episode_file": str(args.eval),
        },
    }
    MODELS_DIR.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(args.model, MODELS_DIR / f"{REFERENCE_NAME}.zip")
    (MODELS_DIR / f"{REFERENCE_NAME}.json").write_text(json.dumps(card, indent=2) + "\n")
    print(json.dumps(card, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
