"""A policy that acts alone, distilled from a teacher that does not (teacher–student, DAgger).

The paper's form of DACMP uses its prior in training only: at deployment the agents act alone.
The package's best system is residual — a learned correction added on every step to the
forecast-descent rule and the attitude PID — so its prior runs at deployment too. This command
asks whether a policy without the prior can act as that system does:
``python -m sb3_dacmp.distill --teacher reference --out runs/student``.

The student is a :class:`sb3_dacmp.DualPPO` with the teacher's observations, network sizes and
critics, no prior and no guidance (``predict`` acts alone). It is trained by regression of each
agent's actor mean onto the teacher's executed action (mean squared error, Adam, the actor's
parameters only), the observation normalisers updated from the data, in DAgger's rounds (Ross,
Gordon & Bagnell 2011, *A Reduction of Imitation Learning and Structured Prediction to No-Regret
Online Learning*): round 0 runs the teacher and keeps its states and actions; each later round
runs the student — with probability ``beta_r`` per episode the teacher instead — and labels every
state the student visits with the action the teacher would take there (its prior follows the
executed trajectory, as it would in deployment), adds the labelled states to the data and trains
on all of it again. The teacher's episodes are run on the batched momentum env; the student is
evaluated on PyBullet with ``python -m sb3_dacmp.evaluate --model OUT/student.zip``.

Each round writes ``OUT/round_<r>.json`` (data size, training loss, the collection's success rate
under the actor that ran it) and the student so far, ``OUT/student.zip`` (and
``OUT/student_round<r>.zip``); ``OUT/data.npz`` holds
the aggregated data. A run started again on the same ``OUT`` continues from its last finished round.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch as th

from .checks import check_int, check_positive

AGENTS = ("manipulator", "base")


def student_for(teacher, venv, seed: int, sigma: float = 0.03):
    """A DualPPO with the teacher's observation spaces, networks and critics, no prior, no guidance."""
    from . import DualPPO

    kwargs = {k: v for k, v in (teacher.policy_kwargs or {}).items() if k not in ("log_std_init",)}
    student = DualPPO("DualAgentPolicy", venv, guidance="none", her_updates=0, policy_kwargs=kwargs, seed=seed,
                      n_steps=50, batch_size=50 * venv.num_envs, n_epochs=1, train_precision="fp32")
    student.set_sigma(sigma)  # a fine-tuning run would start from here; evaluation uses the mean
    return student


def collect(teacher_actor, venv, episodes: int, student=None, beta: float = 1.0, rng: Optional[np.random.Generator] = None):
    """Run ``episodes`` episodes of ``venv`` (a SpaceManipulatorVecEnv), each by the teacher with
    probability ``beta`` (per episode), else by the student; return every visited state's
    observations, the teacher's action there, and the finished episodes' metrics."""
    rng = rng or np.random.default_rng(0)
    n = venv.num_envs
    obs = venv.reset()
    teacher_actor.start(venv)
    by_teacher = rng.uniform(size=n) < beta if student is not None else np.ones(n, bool)
    rows: Dict[str, List[np.ndarray]] = {f"obs_{a}": [] for a in AGENTS}
    rows.update({f"act_{a}": [] for a in AGENTS})
    metrics: List[Dict[str, Any]] = []
    while len(metrics) < episodes:
        labels = teacher_actor(obs)
        label = {a: np.stack([x[a] for x in labels]).astype(np.float32) for a in AGENTS}
        for a in AGENTS:
            rows[f"obs_{a}"].append(np.asarray(obs[a], np.float32))
            rows[f"act_{a}"].append(label[a])
        act = label
        if student is not None and not by_teacher.all():
            own = student.policy.predict(obs, deterministic=True)[0]
            mine = {a: np.stack([x[a] for x in own]) for a in AGENTS}
            act = {a: np.where(by_teacher[:, None], label[a], mine[a]).astype(np.float32) for a in AGENTS}
        obs, _, dones, infos = venv.step(act)
        teacher_actor.observe(venv, dones, infos)
        for i in np.flatnonzero(dones):
            metrics.append(dict(infos[i]["episode_metrics"], teacher=bool(by_teacher[i])))
            if student is not None:
                by_teacher[i] = rng.uniform() < beta
    data = {k: np.concatenate(v) for k, v in rows.items()}
    return data, metrics[:episodes]


def fit(student, data: Dict[str, np.ndarray], epochs: int, batch: int, lr: float, seed: int) -> Dict[str, float]:
    """Regress each agent's actor mean onto the teacher's actions; the mean squared error per agent
    (summed over the action's dimensions) over the last epoch."""
    policy = student.policy
    policy.update_normalizers({a: data[f"obs_{a}"] for a in AGENTS})
    n = len(data["act_manipulator"])
    gen = th.Generator().manual_seed(seed)
    params = {a: [p for name, p in policy.policies[a].named_parameters()
                  if not name.startswith(("value_net", "mlp_extractor.value_net")) and name != "log_std"] for a in AGENTS}
    opts = {a: th.optim.Adam(params[a], lr=lr) for a in AGENTS}
    inputs = policy.agent_obs({a: data[f"obs_{a}"] for a in AGENTS})  # normalised once: the statistics are fixed now
    targets = {a: th.as_tensor(data[f"act_{a}"]) for a in AGENTS}
    policy.set_training_mode(True)
    last: Dict[str, List[float]] = {a: [] for a in AGENTS}
    for epoch in range(epochs):
        perm = th.randperm(n, generator=gen)
        for start in range(0, n, batch):
            idx = perm[start:start + batch]
            for a in AGENTS:
                mean = policy.policies[a].get_distribution(inputs[a][idx]).distribution.mean
                loss = ((mean - targets[a][idx]) ** 2).sum(dim=-1).mean()
                opts[a].zero_grad()
                loss.backward()
                opts[a].step()
                if epoch == epochs - 1:
                    last[a].append(loss.item())
    policy.set_training_mode(False)
    return {a: float(np.mean(v)) for a, v in last.items()}


def _success(metrics) -> float:
    return float(np.mean([m["success"] for m in metrics])) if metrics else float("nan")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.distill", description=__doc__.split("\n\n")[0])
    parser.add_argument("--teacher", default="reference", help="a residual (or any) DualPPO model zip, or 'reference'")
    parser.add_argument("--out", required=True, help="run folder (continued if it holds finished rounds)")
    parser.add_argument("--rounds", type=int, default=4, help="DAgger rounds after the teacher's (0: behaviour cloning only)")
    parser.add_argument("--episodes", type=int, default=1024, help="teacher episodes of round 0")
    parser.add_argument("--round-episodes", type=int, default=512, help="episodes of each later round")
    parser.add_argument("--beta", type=float, default=0.5, help="the teacher's share of round 1's episodes, halved each round")
    parser.add_argument("--n-envs", type=int, default=64, help="batched momentum envs of the collection")
    parser.add_argument("--epochs", type=int, default=30, help="passes over the data per round")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episode-steps", type=int, default=None, help="episode length (default: the env's)")
    args = parser.parse_args(argv)
    try:
        for name in ("episodes", "round_episodes", "n_envs", "epochs", "batch"):
            check_int(f"--{name.replace('_', '-')}", getattr(args, name), minimum=1)
        check_int("--rounds", args.rounds, minimum=0)
        check_positive("--lr", args.lr)
        if not 0.0 <= args.beta <= 1.0:
            raise ValueError(f"--beta must lie in [0, 1], got {args.beta}")
    except ValueError as e:
        parser.error(str(e))
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    from . import DualPPO
    from .evaluation import ModelActor, load_model, model_env_kwargs

    teacher = load_model(args.teacher)
    env_kwargs = model_env_kwargs(teacher, {"backend": "momentum"})
    if args.episode_steps is not None:
        env_kwargs["episode_steps"] = args.episode_steps
    venv = SpaceManipulatorVecEnv(args.n_envs, **env_kwargs)
    venv.seed(args.seed)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    done = sorted(int(p.stem.split("_")[1]) for p in out.glob("round_*.json"))
    start = done[-1] + 1 if done else 0
    if start:
        student = DualPPO.load(out / "student.zip", env=venv, device="cpu")
        saved = np.load(out / "data.npz")
        data = {k: saved[k] for k in saved.files}
    else:
        student, data = student_for(teacher, venv, args.seed), None
    actor = ModelActor(teacher, args.n_envs)
    for r in range(start, args.rounds + 1):
        rng = np.random.default_rng([args.seed, r])
        beta = 1.0 if r == 0 else args.beta / 2 ** (r - 1)
        new, metrics = collect(actor, venv, args.episodes if r == 0 else args.round_episodes,
                               student=None if r == 0 else student, beta=beta, rng=rng)
        data = new if data is None else {k: np.concatenate([data[k], new[k]]) for k in data}
        loss = fit(student, data, args.epochs, args.batch, args.lr, seed=args.seed + r)
        own = [m for m in metrics if not m["teacher"]]
        row = {"round": r, "beta": beta, "samples": int(len(data["act_manipulator"])), "loss": loss, "epochs": args.epochs,
               "collection_success": _success(metrics), "student_success": _success(own), "student_episodes": len(own),
               "teacher": str(args.teacher), "env_kwargs": env_kwargs}
        np.savez_compressed(out / "data.npz", **data)
        student.save(out / "student.zip")
        student.save(out / f"student_round{r}.zip")  # each round's student, to evaluate on its own
        (out / f"round_{r}.json").write_text(json.dumps(row, indent=1) + "\n")
        print(json.dumps({k: row[k] for k in ("round", "beta", "samples", "loss", "collection_success", "student_success")}),
              flush=True)
    actor.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
