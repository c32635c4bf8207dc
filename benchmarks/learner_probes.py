"""Two diagnostics of a trained DualPPO model on the momentum backend (README, "Why the
reference's episodes fail"):

``python -m benchmarks.learner_probes base-rate [--model M] [--envs 32] [--steps 200]``
    Is the bus angular rate, which the paper's 15-D base state leaves out, recoverable from that
    state? Runs the deterministic policy, collects (base observation, bus angular rate) pairs
    and reports the held-out R² per axis of a linear fit and of a small MLP (Tanh 128-128) fitted
    on 80 % of the pairs; also with the manipulator's observation added.

``python -m benchmarks.learner_probes grad-norms [--model M] [--envs 16] [--steps 100]``
    One rollout with the model's own σ and one pass over it as a single minibatch: each agent's
    actor and critic gradient norms before the clip (``train/<agent>/<group>_grad_norm``) and
    value losses, against ``max_grad_norm``. The model is not saved.
"""

from __future__ import annotations

import argparse
from typing import Dict

import numpy as np
import torch as th

DEFAULT_MODEL = "benchmarks/results/checkpoints/ft_ref_control.zip"


def _r2(features: np.ndarray, target: np.ndarray, mlp: bool, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(features))
    tr, te = idx[: len(idx) * 4 // 5], idx[len(idx) * 4 // 5 :]
    mu, sd = features[tr].mean(0), features[tr].std(0) + 1e-8
    f = (features - mu) / sd
    if mlp:
        th.manual_seed(seed)
        scale = target[tr].std(0)
        ft, yt = th.tensor(f, dtype=th.float32), th.tensor(target / scale, dtype=th.float32)
        net = th.nn.Sequential(th.nn.Linear(f.shape[1], 128), th.nn.Tanh(), th.nn.Linear(128, 128), th.nn.Tanh(),
                               th.nn.Linear(128, target.shape[1]))
        opt = th.optim.Adam(net.parameters(), 1e-3)
        for _ in range(300):
            for b in np.array_split(rng.permutation(tr), 20):
                opt.zero_grad()
                ((net(ft[b]) - yt[b]) ** 2).mean().backward()
                opt.step()
        with th.no_grad():
            pred = net(ft[te]).numpy() * scale
    else:
        a = np.c_[f, np.ones(len(f))]
        pred = a[te] @ np.linalg.lstsq(a[tr], target[tr], rcond=None)[0]
    return 1.0 - ((pred - target[te]) ** 2).sum(0) / ((target[te] - target[te].mean(0)) ** 2).sum(0)


def base_rate(model_path: str, n_envs: int, steps: int, seed: int = 1) -> Dict[str, np.ndarray]:
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    model = DualPPO.load(model_path, device="cpu")
    venv = SpaceManipulatorVecEnv(n_envs)
    venv.seed(seed)
    obs = venv.reset()
    base, arm, rate = [], [], []
    for _ in range(steps):
        act, _ = model.predict(obs, deterministic=True)
        obs, _, _, infos = venv.step(act)
        base.append(obs["base"])
        arm.append(obs["manipulator"])
        rate.append(np.stack([i["base_ang_vel"] for i in infos]))
    base, arm, rate = np.concatenate(base), np.concatenate(arm), np.concatenate(rate)
    both = np.c_[base, arm]
    return {"pairs": np.array(len(base)), "linear, base state": _r2(base, rate, False), "MLP, base state": _r2(base, rate, True),
            "linear, both states": _r2(both, rate, False), "MLP, both states": _r2(both, rate, True)}


def grad_norms(model_path: str, n_envs: int, steps: int) -> Dict[str, float]:
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    venv = SpaceManipulatorVecEnv(n_envs)
    # SB3's load applies these before building the buffers, then loads the weights
    model = DualPPO.load(model_path, env=venv, device="cpu", n_steps=steps, batch_size=steps * n_envs, her_updates=0)
    model.gradient_steps, model.n_epochs = None, 1  # one pass, one minibatch: the whole rollout
    _, callback = model._setup_learn(steps * n_envs, callback=None, reset_num_timesteps=False)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=steps)
    model.train()
    logged = dict(model.logger.name_to_value)
    return {k.replace("train/", ""): v for k, v in logged.items() if k.endswith("grad_norm") or k.endswith("value_loss")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.learner_probes", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="probe", required=True)
    for name, envs, steps in (("base-rate", 32, 200), ("grad-norms", 16, 100)):
        p = sub.add_parser(name)
        p.add_argument("--model", default=DEFAULT_MODEL)
        p.add_argument("--envs", type=int, default=envs)
        p.add_argument("--steps", type=int, default=steps)
    args = parser.parse_args(argv)
    if args.envs < 1 or args.steps < 2:
        parser.error(f"--envs must be >= 1 and --steps >= 2, got {args.envs} and {args.steps}")
    th.set_num_threads(1)
    if args.probe == "base-rate":
        for k, v in base_rate(args.model, args.envs, args.steps).items():
            print(f"{k}: {np.round(v, 3)}" if np.ndim(v) else f"{k}: {int(v)}")
    else:
        res = grad_norms(args.model, args.envs, args.steps)
        for k in sorted(res):
            print(f"{k}: {res[k]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
