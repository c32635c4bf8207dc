"""One trial of a grid: a method x a seed x a budget, trained in checkpointed chunks, then
evaluated over the same PyBullet episodes as every other trial.

Files in the trial's folder: ``config.json`` (what ran), ``curve.csv`` (one row per update: the
training episodes' ASR, SSR, APE, AOE, ABAE, collision rate, and every ``curve_every`` updates a
deterministic evaluation on the momentum backend, ``eval_*``), ``checkpoint.zip`` (+
``replay_buffer.pkl`` for TD3) after every update, ``tb/`` (TensorBoard, the algorithm's own
tags), ``result.json`` (the final evaluation,
per-episode rows left out) and ``done`` when finished. Started again, a trial resumes from its
checkpoint: DualPPO methods exactly (``DualPPO.load(..., resume=True)``: the same result as
an uninterrupted run), TD3 with fresh episodes and its saved replay buffer.

An "update" is one rollout + optimisation of C = ``n_steps * n_envs`` transitions for the PPO
methods (the paper's epochs), and ``chunk_timesteps`` transitions (default 80 000, the same C) for
TD3, so that every curve shares the x-axis of the paper's Fig. 5.
"""

from __future__ import annotations

import csv
import json
import os
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional

from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.utils import configure_logger

from envs.space_manipulator.task import METRICS

from ..checks import check_int
from ..evaluation import EXPERT_KINDS, planner_kwargs
from .config import algo_kwargs, algorithms, load_hyperparams, make_env

CURVE_KEYS = tuple(METRICS)
EXPERTS = tuple(EXPERT_KINDS)


class EpisodeMetrics(BaseCallback):
    """Collects ``info["episode_metrics"]`` of the training episodes that end (any algorithm)."""

    def __init__(self):
        super().__init__()
        self.episodes: List[Dict[str, float]] = []

    def _on_step(self) -> bool:
        for info, done in zip(self.locals.get("infos", ()), self.locals.get("dones", ())):
            if done and "episode_metrics" in info:
                self.episodes.append(info["episode_metrics"])
        return True


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _write_curve(path: Path, rows: List[Dict[str, Any]]) -> None:
    keys: List[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    tmp = path.with_suffix(".csv.tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, path)


def run_trial(out_dir, method: Mapping[str, Any], seed: int, eval_episodes: int = 1000, eval_env_kwargs=None,
              curve_every: int = 5, curve_episodes: int = 256, threads: int = 1, eval_n_envs: int = 2,
              stop_after: Optional[int] = None) -> Dict[str, Any]:
    """Train (or resume) and evaluate one trial; return its result.

    :param method: ``{"algo": name, "config": zoo YAML, "updates": budget, "hyperparams": {...}
        overrides, "chunk_timesteps": TD3's update size}``, ``{"expert": "rrt" | "gjm" | "rrt-closed"}`` (a
        model-based baseline: evaluated only) or ``{"model": path | "reference"}`` (a trained model,
        e.g. the shipped reference, evaluated only, with the env options it recorded; with
        ``"fallback": {...}`` the hard episodes go to the trajectory optimiser,
        :class:`sb3_dacmp.experts.fallback.OptimiserFallback`)
    :param eval_env_kwargs: the final evaluation's env (default ``{"backend": "pybullet"}``, the reference)
    :param stop_after: stop (without evaluating) once this many updates are done — for tests
        of interruption and resume
    """
    import torch as th

    from ..evaluation import evaluate_expert, evaluate_model

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if (out / "done").exists():
        return json.loads((out / "result.json").read_text())
    eval_env_kwargs = dict(eval_env_kwargs or {"backend": "pybullet"})
    th.set_num_threads(int(threads))
    if "expert" in method:
        if method["expert"] not in EXPERTS:
            raise ValueError(f"expert must be one of {EXPERTS}, got {method['expert']!r}")
        kw = planner_kwargs(method["expert"], seed)
        res = evaluate_expert(eval_episodes, 0, eval_n_envs, eval_env_kwargs, kw, kind=method["expert"])
        res.pop("per_episode")
        _atomic_write(out / "config.json", json.dumps({"method": dict(method), "seed": seed}, indent=2))
        _atomic_write(out / "result.json", json.dumps(res, indent=2, default=float))
        (out / "done").touch()
        return res
    if "model" in method:  # a trained model evaluated as it is (e.g. the shipped reference) on the grid's episodes
        from ..evaluation import load_model

        res = evaluate_model(load_model(method["model"]), eval_episodes, 0, eval_n_envs, eval_env_kwargs,
                             fallback=method.get("fallback"))
        res.pop("per_episode")
        _atomic_write(out / "config.json", json.dumps({"method": dict(method), "seed": seed}, indent=2))
        _atomic_write(out / "result.json", json.dumps(res, indent=2, default=float))
        (out / "done").touch()
        return res

    algos = algorithms()
    name = method.get("algo")
    if name not in algos:
        raise ValueError(f"algo must be one of {sorted(algos)} (or give 'expert'), got {name!r}")
    updates = method.get("updates")
    updates = check_int("updates", updates, minimum=1, note="the budget in updates of C transitions")
    cls = algos[name]
    hp = load_hyperparams(method["config"], method.get("hyperparams"))
    venv = make_env(hp)
    policy, kwargs, dropped = algo_kwargs(hp, venv)
    on_policy = issubclass(cls, OnPolicyAlgorithm)
    chunk = int(hp.get("n_steps", 0)) * venv.num_envs if on_policy else int(method.get("chunk_timesteps", 80_000))
    if chunk < 1:
        raise ValueError("a PPO method's config needs n_steps (the rollout length per env)")
    ckpt, curve_path, state_path = out / "checkpoint.zip", out / "curve.csv", out / "state.json"
    rows: List[Dict[str, Any]] = []
    done_updates = 0
    if ckpt.exists() and state_path.exists():
        state = json.loads(state_path.read_text())
        done_updates = int(state["updates"])
        if on_policy:
            model = cls.load(ckpt, env=venv, device="cpu", resume=True)
        else:
            model = cls.load(ckpt, env=venv, device="cpu")
            if (out / "replay_buffer.pkl").exists():
                model.load_replay_buffer(out / "replay_buffer.pkl")
        rows = list(csv.DictReader(curve_path.open())) if curve_path.exists() else []
        rows = rows[:done_updates]
    else:
        kwargs.setdefault("tensorboard_log", str(out / "tb"))
        model = cls(policy, venv, seed=seed, device="cpu", **kwargs)
        _atomic_write(out / "config.json", json.dumps(
            {"method": dict(method), "seed": seed, "hyperparams": hp, "dropped": {k: str(v) for k, v in dropped.items()},
             "chunk_timesteps": chunk, "eval_env_kwargs": eval_env_kwargs}, indent=2, default=str))
    # one logger for the whole process: SB3 would open a new TensorBoard writer (a new event file in
    # tb/trial_0) at every learn() call, i.e. at every update; resumed runs append to the same run folder
    model.set_logger(configure_logger(model.verbose, model.tensorboard_log, "trial", reset_num_timesteps=False))
    metrics = EpisodeMetrics()
    t0 = time.time()
    while done_updates < updates:
        if stop_after is not None and done_updates >= stop_after:
            model.logger.close()
            return {"stopped_after": done_updates}
        metrics.episodes.clear()
        model.learn(chunk, callback=metrics, reset_num_timesteps=False, tb_log_name="trial")
        done_updates += 1
        row: Dict[str, Any] = {"update": done_updates, "timesteps": int(model.num_timesteps), "wall_s": round(time.time() - t0, 1)}
        if metrics.episodes:
            from envs.space_manipulator import aggregate_metrics

            agg = aggregate_metrics(metrics.episodes)
            row.update({k: agg[k] for k in CURVE_KEYS})
        if curve_every and (done_updates % curve_every == 0 or done_updates == updates):
            from ..callbacks import curve_evaluation

            ev = curve_evaluation(model, curve_episodes, env_kwargs={**hp.get("env_kwargs", {}), "backend": "momentum"})
            row.update({f"eval_{k}": ev[k] for k in CURVE_KEYS})
        rows.append(row)
        model.save(out / "checkpoint.tmp.zip")
        os.replace(out / "checkpoint.tmp.zip", ckpt)
        if not on_policy:
            model.save_replay_buffer(out / "replay_buffer.tmp.pkl")
            os.replace(out / "replay_buffer.tmp.pkl", out / "replay_buffer.pkl")
        _write_curve(curve_path, rows)
        _atomic_write(state_path, json.dumps({"updates": done_updates}))
    res = evaluate_model(model, eval_episodes, seed=0, n_envs=eval_n_envs, env_kwargs=eval_env_kwargs)
    res.pop("per_episode")
    # config.seed stays the evaluation's seed, as `evaluate` writes it; the trial's training seed is train_seed
    res["config"].update(algo=name, train_seed=seed, updates=done_updates, timesteps=int(model.num_timesteps))
    _atomic_write(out / "result.json", json.dumps(res, indent=2, default=float))
    model.save(out / "model.zip")
    model.logger.close()
    (out / "done").touch()
    venv.close()
    return res
