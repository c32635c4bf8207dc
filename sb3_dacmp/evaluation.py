"""Evaluation's core: run a policy or a model-based baseline over episodes of
``SpaceManipulator-v0`` and compute the paper's metrics (section 4.1) — the functions the
``evaluate`` command, the periodic-evaluation callback, the training command and the experiment
runner share.

``evaluate_model`` and ``evaluate_expert`` are deterministic for a given seed and, under the
default episode scheme ``"env"``, number of envs (environment i is seeded with seed + i; each env
runs a fixed share of the episodes; with more than one PyBullet env each runs in a forked worker
with its own copy of the policy), up to RRT* paths planned under a time budget. Under the scheme
``"index"`` episode k is seeded by (seed, k) alone (env i of n runs episodes i, i + n, ...; the
records are in episode order), so any number of envs runs the same episodes. ``"env"`` stays the
default because every evaluation the docs quote was made with it. ``load_model`` / ``find_zoo_model`` / ``model_env_kwargs`` find a
saved model and the env options it was trained with; ``format_table`` prints a result.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv

from envs.space_manipulator import SpaceManipulatorEnv, aggregate_metrics
from envs.space_manipulator.task import METRICS

from .checks import check_int

_LABELS = {"SSR": "safe success rate (SSR)", "collision_rate": "collision rate"}
METRIC_ROWS = tuple((_LABELS.get(k, k), k, unit) for k, unit in METRICS.items()) + (
    ("mean first success step", "mean_first_success_step", "step"),)


def _make_env(env_kwargs: Dict[str, Any]):
    return lambda: SpaceManipulatorEnv(**env_kwargs)


class OneEnvVecEnv(DummyVecEnv):
    """SB3's ``DummyVecEnv`` of one env, without its per-step deep copy of the infos.

    ``DummyVecEnv`` deep-copies every step's info dicts so that a caller keeping them cannot see
    them change; ``SpaceManipulatorEnv`` returns new dicts of new arrays each step, so the copy
    protects nothing and cost ~5 % of an evaluation worker's time.
    """

    def __init__(self, env_fn):
        super().__init__([env_fn])

    def step_wait(self):
        env = self.envs[0]
        obs, reward, terminated, truncated, info = env.step(self.actions[0])
        info["TimeLimit.truncated"] = truncated and not terminated
        done = terminated or truncated
        if done:
            info["terminal_observation"] = obs
            obs, self.reset_infos[0] = env.reset()
        self.buf_rews[0], self.buf_dones[0], self.buf_infos[0] = reward, done, info
        self._save_obs(0, obs)
        return self._obs_from_buf(), self.buf_rews.copy(), self.buf_dones.copy(), [info]


def make_vec_env(n_envs: int, env_kwargs: Dict[str, Any]):
    from stable_baselines3.common.vec_env import SubprocVecEnv

    if env_kwargs.get("backend") == "momentum":  # one batched env; env i seeded like SpaceManipulatorEnv(seed + i)
        from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

        return SpaceManipulatorVecEnv(n_envs, **env_kwargs)
    fns = [_make_env(env_kwargs) for _ in range(n_envs)]
    return OneEnvVecEnv(fns[0]) if n_envs == 1 else SubprocVecEnv(fns, start_method="fork")


def _use_workers(workers: Optional[bool], n_envs: int, env_kwargs: Dict[str, Any]) -> bool:
    pybullet = env_kwargs.get("backend", "pybullet") != "momentum"
    if workers is None:
        return pybullet and n_envs > 1
    if not isinstance(workers, bool):
        raise ValueError(f"workers must be True, False or None (auto), got {workers!r}")
    if workers and not pybullet:
        raise ValueError("workers=True needs the PyBullet backend; the momentum backend batches its envs in one process")
    return workers


EPISODE_SCHEMES = ("env", "index")


def check_episode_scheme(scheme) -> str:
    if scheme not in EPISODE_SCHEMES:
        raise ValueError(f"episode_scheme must be one of {EPISODE_SCHEMES} ('env': env i seeded with seed + i; 'index': "
                         f"episode k seeded by (seed, k), the same episodes for any n_envs), got {scheme!r}")
    return scheme


def _seed_episodes(venv, seed: int, first: int, stride: int) -> None:
    """Put every env below ``venv`` (its wrappers passed through) on the per-episode scheme: the
    task's env j of them runs episodes ``first + j``, ``first + j + stride``, ... of ``seed``."""
    base = venv
    while not hasattr(base, "set_episode_seeds") and hasattr(base, "venv"):
        base = base.venv
    if hasattr(base, "set_episode_seeds"):  # the batched momentum env
        if stride != base.num_envs:
            raise ValueError(f"a batched env of {base.num_envs} envs strides its episodes by {base.num_envs}, not {stride}")
        base.set_episode_seeds(seed, first)
        return
    for j in range(base.num_envs):  # DummyVecEnv / SubprocVecEnv of SpaceManipulatorEnv
        base.env_method("set_episode_seeds", seed, first + j, stride, indices=[j])


def _by_index(per_env: List[List[Dict[str, Any]]]) -> List[Dict[str, Any]]:
    """Records of env i's j-th episode (episode i + j n under the "index" scheme) in episode order."""
    n = len(per_env)
    out = {i + j * n: r for i, rows in enumerate(per_env) for j, r in enumerate(rows)}
    return [out[k] for k in sorted(out)]


def _episodes(setup, episodes: int, seed: int, n_envs: int, env_kwargs: Dict[str, Any], progress: bool,
              workers: Optional[bool], scheme: str = "env") -> List[Dict[str, Any]]:
    """Per-episode records of ``episodes`` episodes over ``n_envs`` envs; env i is seeded with
    ``seed + i`` and runs a fixed share of the episodes (records ordered by env, then episode);
    under ``scheme="index"`` env i runs episodes i, i + n_envs, ... seeded by (seed, k) (records in
    episode order).

    ``setup(venv, n)`` builds the policy for a vector env of ``n`` envs and returns
    ``(venv, act, on_reset, on_done, close)`` (``venv`` possibly wrapped). With ``workers``
    (default for PyBullet with several envs) each env runs in its own forked process with its own
    copy of the policy (torch on one thread there), so that no env waits for the policy's
    inference or planning for another env; else one vector env in this process.
    """
    if episodes < 1 or n_envs < 1:
        raise ValueError(f"episodes and n_envs must be >= 1, got {episodes}, {n_envs}")
    check_episode_scheme(scheme)
    if _use_workers(workers, n_envs, env_kwargs):
        return _episodes_in_workers(setup, episodes, seed, n_envs, env_kwargs, progress, scheme)
    venv, act, on_reset, on_done, close = setup(make_vec_env(n_envs, env_kwargs), n_envs)
    try:
        venv.seed(seed)
        if scheme == "index":
            _seed_episodes(venv, seed, 0, n_envs)
        per_env = _run_episodes(venv, episodes, n_envs, act, on_reset, on_done, progress)
        return _by_index(per_env) if scheme == "index" else [r for rows in per_env for r in rows]
    finally:
        venv.close()
        close()


def _quota(episodes: int, n_envs: int) -> List[int]:
    return [episodes // n_envs + (i < episodes % n_envs) for i in range(n_envs)]


def _worker(setup, i: int, quota: int, seed: int, env_kwargs: Dict[str, Any], conn, done_counter, scheme: str, stride: int) -> None:
    import torch as th

    try:
        th.set_num_threads(1)
        venv, act, on_reset, on_done, close = setup(make_vec_env(1, env_kwargs), 1)

        def counted(j, info):
            record = on_done(j, info)
            with done_counter.get_lock():
                done_counter.value += 1
            return record

        try:
            venv.seed(seed + i)
            if scheme == "index":
                _seed_episodes(venv, seed, i, stride)
            records = _run_episodes(venv, quota, 1, act, on_reset, counted, False)[0]
        finally:
            venv.close()
            close()
        conn.send(("ok", records))
    except BaseException:  # report to the parent, which raises it
        import traceback

        conn.send(("error", traceback.format_exc()))
    finally:
        conn.close()


def _episodes_in_workers(setup, episodes: int, seed: int, n_envs: int, env_kwargs: Dict[str, Any],
                         progress: bool, scheme: str = "env") -> List[Dict[str, Any]]:
    import multiprocessing as mp

    ctx = mp.get_context("fork")  # the children inherit the policy: nothing to pickle or reload
    counter = ctx.Value("i", 0)
    quota = _quota(episodes, n_envs)
    jobs = []
    for i in range(n_envs):
        recv, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_worker, args=(setup, i, quota[i], seed, env_kwargs, send, counter, scheme, n_envs), daemon=True)
        proc.start()
        send.close()
        jobs.append((proc, recv))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", file=sys.stderr)
    results: Dict[int, Any] = {}
    try:
        while len(results) < n_envs:
            for i, (proc, recv) in enumerate(jobs):
                if i not in results and recv.poll(0.2 / n_envs):
                    try:
                        results[i] = recv.recv()
                    except EOFError:
                        results[i] = ("error", f"evaluation worker {i} died (exit code {proc.exitcode})")
                elif i not in results and not proc.is_alive() and not recv.poll():
                    results[i] = ("error", f"evaluation worker {i} died (exit code {proc.exitcode})")
            if bar is not None:
                bar.n = counter.value
                bar.refresh()
    finally:
        if bar is not None:
            bar.close()
        for proc, recv in jobs:
            proc.join(timeout=5)
            if proc.is_alive():
                proc.terminate()
            recv.close()
    errors = [msg for kind, msg in results.values() if kind == "error"]
    if errors:
        raise RuntimeError("evaluation worker failed:\n" + errors[0])
    per_env = [results[i][1] for i in range(n_envs)]
    return _by_index(per_env) if scheme == "index" else [r for rows in per_env for r in rows]


def _run_episodes(venv, episodes: int, n_envs: int, act, on_reset, on_done, progress: bool) -> List[List[Dict[str, Any]]]:
    """Step ``venv`` until each env has finished its share of ``episodes``; each env's per-episode metrics."""
    quota = _quota(episodes, n_envs)
    per_env: List[List[Dict[str, Any]]] = [[] for _ in range(n_envs)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", file=sys.stderr)
    try:
        obs = venv.reset()
        infos = list(venv.reset_infos)
        for i in range(n_envs):
            on_reset(i, infos[i])
        while any(len(per_env[i]) < quota[i] for i in range(n_envs)):
            obs, _, dones, step_infos = venv.step(act(obs, infos))
            infos = list(step_infos)
            for i in np.flatnonzero(dones):
                if len(per_env[i]) < quota[i]:
                    per_env[i].append(on_done(i, step_infos[i]))
                    if bar is not None:
                        bar.update(1)
                infos[i] = venv.reset_infos[i]
                if any(len(per_env[j]) < quota[j] for j in range(n_envs)):  # else no step follows: nothing to prepare
                    on_reset(i, infos[i])  # (the optimiser fallback would plan an episode never run)
    finally:
        if bar is not None:
            bar.close()
    return per_env


def _metrics(i: int, info: Dict[str, Any]) -> Dict[str, Any]:
    return dict(info["episode_metrics"])


EXPERT_KINDS = {"rrt": "RRT*+PID", "gjm": "GJM+PID", "rrt-closed": "RRT*+PID, closed loop",
                "trajopt": "Trajectory optimisation, open loop", "trajopt-mpc": "Trajectory optimisation, receding horizon",
                "descent": "Forecast descent+PID", "descent-clear": "Forecast descent+PID, wide bends kept clear"}
TRAJOPT_KINDS = ("trajopt", "trajopt-mpc")  # the kinds of sb3_dacmp.experts.trajopt (one expert for both agents)
PLANNING_KINDS = ("rrt", "rrt-closed")  # the kinds whose arm plans with RRT* (a time budget and a seed)
GOAL_READING_KINDS = ("descent", "descent-clear")  # the kinds whose arm walks to the env's goal configuration (goal_choice)


def planner_kwargs(kind: str, seed: int, planning_time: float = 0.5) -> Dict[str, Any]:
    """The expert keywords of an evaluation of ``kind``: RRT*'s time budget and seed where it plans."""
    if kind not in EXPERT_KINDS:
        raise ValueError(f"expert must be one of {tuple(EXPERT_KINDS)}, got {kind!r}")
    return {"planning_time": planning_time, "seed": seed} if kind in PLANNING_KINDS else {}


def gjm_failure_cause(record: Dict[str, Any], info: Dict[str, Any], counts: Dict[str, int]) -> str:
    """Why a generalized-Jacobian episode failed, from its final step and the limits that acted:
    ``success``; ``collision`` (a contact happened); ``bus_drift`` (the flange ended within the pose
    thresholds but the bus attitude did not); else the first limit that acted — ``collision_avoid``,
    ``joint_limit``, ``singular`` (damping on) — or ``slow`` (none did: not converged in time)."""
    from envs.space_manipulator.task import DEFAULT_REWARD as cfg

    if record["success"]:
        return "success"
    if record["collision"]:
        return "collision"
    if info["e_pos"] <= cfg.eps_pos and info["e_ori"] <= cfg.eps_ori:
        return "bus_drift"
    for k in ("collision_avoid", "joint_limit", "singular"):
        if counts[k]:
            return k
    return "slow"


def evaluate_expert(
    episodes: int = 1000,
    seed: int = 0,
    n_envs: int = 1,
    env_kwargs: Optional[Dict[str, Any]] = None,
    expert_kwargs: Optional[Dict[str, Any]] = None,
    progress: bool = False,
    kind: str = "rrt",
    workers: Optional[bool] = None,
    episode_scheme: str = "env",
) -> Dict[str, Any]:
    """Run a model-based baseline for ``episodes`` episodes; return aggregate and per-episode
    metrics. ``kind``: ``"rrt"`` — the paper's RRT*+PID prior; ``"gjm"`` — the generalized-
    Jacobian servo with the PID (``sb3_dacmp/experts/gjm.py``), each episode with its failure
    cause (``failure_causes`` counts them); ``"rrt-closed"`` — RRT*+PID re-planning whenever the
    target has moved in the bus frame (``replan_frame="bus"``, beyond the paper). ``workers``: see :func:`_episodes` (default: one
    process per env on PyBullet with several envs, each planning its own episodes); ``episode_scheme``:
    ``"env"`` or ``"index"`` (see the module docstring)."""
    from sb3_dacmp.experts import paper_prior
    from sb3_dacmp.experts.gjm import gjm_prior

    if kind not in EXPERT_KINDS:
        raise ValueError(f"kind must be one of {tuple(EXPERT_KINDS)}, got {kind!r}")
    env_kwargs = dict(env_kwargs or {})
    if kind == "rrt-closed":
        if "replan_frame" in (expert_kwargs or {}):
            raise ValueError("kind='rrt-closed' sets replan_frame='bus'; pass kind='rrt' to choose replan_frame yourself")
        expert_kwargs = {**dict(expert_kwargs or {}), "replan_frame": "bus"}
    if kind in TRAJOPT_KINDS:
        from sb3_dacmp.experts.trajopt import trajopt_prior

        if kind == "trajopt-mpc":
            expert_kwargs = {"replan_every": 10, **dict(expert_kwargs or {})}
        make_expert = trajopt_prior
    else:
        from sb3_dacmp.experts.descent import CLEAR, descent_prior

        if kind == "descent-clear":
            expert_kwargs = {**CLEAR, **dict(expert_kwargs or {})}
        make_expert = {"gjm": gjm_prior, "descent": descent_prior, "descent-clear": descent_prior}.get(kind, paper_prior)

    def arm_status(expert, i):  # the arm's planner status (the trajectory optimiser plans for both agents)
        return expert.status[i] if kind in TRAJOPT_KINDS else expert.parts["manipulator"].status[i]

    def setup(venv, n):
        expert = make_expert(n, **dict(expert_kwargs or {}))
        status: List[Dict[str, Any]] = [{} for _ in range(n)]

        def on_reset(i, info):
            expert.reset(i, info)
            status[i] = dict(arm_status(expert, i))

        def act(obs, infos):
            proposal = expert.act(infos)
            return [{k: v[i] for k, v in proposal.items()} for i in range(n)]

        def with_plan(i, info):  # at the episode's end, before the next reset
            record = _metrics(i, info)
            final = arm_status(expert, i)  # the arm's own, after any re-plans of the episode
            record["planning_status"] = status[i]["status"]  # the reset's plan
            record["planning_time"] = final["planning_time"]  # all of the episode's planning
            record["replans"] = int(final.get("replans", 0))
            if kind in TRAJOPT_KINDS:  # the reset plan's check on the momentum model, and IPOPT's status
                record["model_success"] = bool(status[i]["model_check"]["success"])
                record["model_check"] = dict(status[i]["model_check"])
                record["solver_status"] = status[i]["solver"]
            if kind == "gjm":
                counts = dict(expert.parts["manipulator"].counts[i])
                record.update({f"{k}_steps": v for k, v in counts.items() if k != "steps"})
                record["failure_cause"] = gjm_failure_cause(record, info, counts)
            return record

        return venv, act, on_reset, with_plan, expert.close

    records = _episodes(setup, episodes, seed, n_envs, env_kwargs, progress, workers, check_episode_scheme(episode_scheme))
    result = aggregate_metrics(records)
    times = np.array([r["planning_time"] for r in records])
    statuses = [r["planning_status"] for r in records]
    result["planning"] = {
        "status_counts": {s: statuses.count(s) for s in sorted(set(statuses))},
        "median_time_s": float(np.median(times)),
        "p95_time_s": float(np.percentile(times, 95)),
        "mean_replans": float(np.mean([r["replans"] for r in records])),
    }
    if kind in TRAJOPT_KINDS:  # the model's ceiling: plans that meet all three thresholds on the momentum model
        result["model_success_rate"] = float(np.mean([r["model_success"] for r in records]))
        result["planning"]["mean_time_s"] = float(times.mean())
    if kind == "gjm":
        causes = [r["failure_cause"] for r in records]
        result["failure_causes"] = {c: causes.count(c) for c in sorted(set(causes))}
    result["config"] = {"policy": EXPERT_KINDS[kind], "episodes": episodes, "seed": seed, "n_envs": n_envs, "env_kwargs": env_kwargs,
                        "expert_kwargs": dict(expert_kwargs or {}), "workers": _use_workers(workers, n_envs, env_kwargs),
                        "episode_scheme": episode_scheme}
    result["per_episode"] = records
    return result


def load_model(path: Path):
    """A saved model of an algorithm this package provides (DualPPO and the baselines on it, or
    SplitTD3), with a clear error; ``"reference"`` is the shipped reference model
    (:mod:`sb3_dacmp.reference`)."""
    from sb3_dacmp import DualPPO
    from sb3_dacmp.baselines import SplitTD3
    from sb3_dacmp.reference import resolve_model_argument

    try:
        path = resolve_model_argument(path)
    except FileNotFoundError as e:
        raise ValueError(f"--model reference: {e}") from None
    if not path.exists():
        raise ValueError(f"--model {path}: no such file")
    errors = []
    for cls in (DualPPO, SplitTD3):
        try:
            return cls.load(path, device="cpu")
        except Exception as e:  # SB3 raises many kinds for a foreign or damaged zip
            errors.append(f"{cls.__name__}: {type(e).__name__}: {e}")
    raise ValueError(f"--model {path}: not a model saved by this package ({'; '.join(errors)})")


def find_zoo_model(folder: Path, algo: str, env_id: str, exp_id: Optional[int] = None) -> Path:
    """``folder/algo/env_id_<exp_id>/env_id.zip`` as rl-zoo3 writes it; the latest experiment if
    ``exp_id`` is None."""
    base = Path(folder) / algo
    pattern = re.compile(rf"^{re.escape(env_id)}_(\d+)$")
    runs = sorted((int(m.group(1)), p) for p in base.glob(f"{env_id}_*") if (m := pattern.match(p.name)))
    if exp_id is not None:
        runs = [r for r in runs if r[0] == exp_id]
    if not runs:
        what = f"experiment {exp_id}" if exp_id is not None else "experiment"
        raise ValueError(f"--folder {folder}: no {what} of {algo} on {env_id} under {base}")
    path = runs[-1][1] / f"{env_id}.zip"
    if not path.exists():
        raise ValueError(f"--folder {folder}: {path} does not exist (did the run finish?)")
    return path


class ModelActor:
    """A model's actions for a vector env of ``n_envs``: ``actor(obs, infos)`` is ``model.predict``
    (a list of per-env action dicts), with a residual model's prior (``DualPPO(residual=...)``)
    added as in training; ``actor.reset(i, info)`` at each episode start of env ``i`` (with its
    reset info) resets that prior. ``start(venv)`` after ``venv.reset()`` and ``observe(venv,
    dones, infos)`` after each step keep the infos for a caller that steps the env itself.

    ``fallback``: an :class:`sb3_dacmp.experts.fallback.OptimiserFallback` (or its config) that
    takes over, at reset, the episodes its gate flags: their actions are the trajectory
    optimiser's (the model still runs on them, so its prior's state stays what it would be)."""

    def __init__(self, model, n_envs: int, deterministic: bool = True, fallback=None):
        from sb3_dacmp.experts.base import make_expert
        from sb3_dacmp.experts.fallback import OptimiserFallback, make_fallback

        config = getattr(model, "residual_config", None)
        self.model, self.n_envs, self.deterministic = model, n_envs, deterministic
        self.prior = None if config is None else make_expert(config, n_envs)
        self.fallback = fallback if isinstance(fallback, OptimiserFallback) else make_fallback(fallback, n_envs)
        if self.fallback is not None and self.fallback.n_envs != n_envs:
            raise ValueError(f"fallback serves {self.fallback.n_envs} envs, the actor {n_envs}")
        self.infos: List[Dict[str, Any]] = []

    def reset(self, i: int, info: Dict[str, Any]) -> None:
        if self.prior is not None:
            self.prior.reset(i, info)
        if self.fallback is not None:
            self.fallback.reset(i, info)

    def __call__(self, obs, infos=None):
        infos = self.infos if infos is None else infos
        if self.prior is None:
            acts = self.model.predict(obs, deterministic=self.deterministic)[0]
            if self.fallback is None or not (self.fallback.active.any() or self.fallback.watch_step):
                return acts  # (a world watch reads every step's infos)
            sent = {a: np.stack([x[a] for x in acts]) for a in acts[0]}
        else:
            acts = self.model.policy.predict(obs, deterministic=self.deterministic)[0]  # the corrections
            batch = {a: np.stack([x[a] for x in acts]) for a in acts[0]}
            sent = self.model.residual_actions(batch, infos, self.prior)
        if self.fallback is not None:
            sent = self.fallback.override(sent, infos)
        return [{a: sent[a][i] for a in sent} for i in range(self.n_envs)]

    def start(self, venv) -> None:
        self.infos = list(venv.reset_infos)
        for i, info in enumerate(self.infos):
            self.reset(i, info)

    def observe(self, venv, dones, infos) -> None:
        self.infos = list(infos)
        for i in np.flatnonzero(dones):
            self.infos[i] = venv.reset_infos[i]
            self.reset(int(i), self.infos[i])

    def close(self) -> None:
        if self.prior is not None:
            self.prior.close()
        if self.fallback is not None:
            self.fallback.close()


def model_env_kwargs(model, env_kwargs: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """``env_kwargs`` completed with what the model depends on: the options a DualPPO model
    recorded from its training env (``env_options``: ``goal_choice``, ``observation``) fill in what
    ``env_kwargs`` leaves out (a goal choice given is kept: evaluating with another one is an
    experiment, not a misfit); and the observation config is the one the model's spaces were built
    with (``envs.space_manipulator.layout.observation_of``; how a model saved before it was recorded
    is read), as ``observation`` — an observation given otherwise, by ``observation`` or the legacy
    boolean keywords, is refused (it would not fit the model)."""
    from envs.space_manipulator.layout import LEGACY_OBSERVATION_KEYWORDS, ObservationConfig, observation_of

    env_kwargs = dict(env_kwargs or {})
    for key, value in (getattr(model, "env_options", None) or {}).items():
        env_kwargs.setdefault(key, value)
    space = getattr(model, "observation_space", None)
    if getattr(model, "view_spec", None) is not None or not hasattr(space, "spaces") or "manipulator" not in space.spaces:
        return env_kwargs
    dims = (space["manipulator"].shape[0], space["base"].shape[0] if "base" in space.spaces else 15)
    fits = observation_of(*dims)
    for key in [k for k in LEGACY_OBSERVATION_KEYWORDS if k in env_kwargs]:
        if bool(env_kwargs.pop(key)) != fits.flags()[key]:
            raise ValueError(f"env_kwargs[{key!r}] does not fit the model, whose observation ({dims[0]}-D manipulator, "
                             f"{dims[1]}-D base state) is {fits} ({key}={fits.flags()[key]})")
    if "observation" in env_kwargs and ObservationConfig.parse(env_kwargs["observation"]) != fits:
        raise ValueError(f"env_kwargs['observation']={env_kwargs['observation']!r} does not fit the model, whose observation "
                         f"({dims[0]}-D manipulator, {dims[1]}-D base state) is {fits}")
    env_kwargs["observation"] = fits.to_list()
    return env_kwargs


def evaluate_model(
    model, episodes: int = 1000, seed: int = 0, n_envs: int = 1, env_kwargs: Optional[Dict[str, Any]] = None,
    deterministic: bool = True, progress: bool = False, threads: Optional[int] = None,
    workers: Optional[bool] = None, shield=None, episode_scheme: str = "env", fallback: Optional[Dict[str, Any]] = None,
) -> Dict[str, Any]:
    """Evaluate a trained dual-agent model (its ``predict``) with the paper's metrics.

    :param model: a trained model with ``predict`` (a DualPPO, a baseline on its view)
    :param episodes: number of episodes (the paper's tables: 1000)
    :param seed: evaluation seed: the same seed gives the same targets for every model
    :param n_envs: envs run side by side
    :param env_kwargs: keywords of the evaluation env (default: PyBullet, with the observation
        options the model was trained with)
    :param deterministic: the policy's mean action (True, the paper's evaluation) or samples
    :param progress: show a progress bar
    :param shield: a :class:`sb3_dacmp.shield.ClearanceShield` between the policy and the
        joints (``True``: one with its default distances); None (default): the model's own
        (``DualPPO(shield=...)``), if it was trained with one; False: none. Each record then
        holds ``shield_steps`` and the result ``shield`` (its distances, the share of episodes
        and of steps on which it acted)
    :param threads: torch threads of this process while it evaluates (restored after); None:
        1 when the envs run in subprocesses (PyBullet, ``n_envs`` > 1), whose cores torch's
        own threads would otherwise compete for, else unchanged; 0: unchanged
    :param workers: None (default): on PyBullet with ``n_envs`` > 1 each env runs in a forked
        worker with its own copy of the policy (one torch thread each), so the envs never wait
        for inference; False: one vector env in this process (subprocess envs, inference here);
        True is refused with the momentum backend, which batches its envs in one process
    :param episode_scheme: ``"env"`` (default: env i seeded with seed + i, the scheme of every
        committed evaluation) or ``"index"`` (episode k seeded by (seed, k): the same episodes for
        any ``n_envs``, so evaluations with different env counts pair episode by episode)
    :param fallback: keywords of an :class:`sb3_dacmp.experts.fallback.OptimiserFallback` (e.g.
        ``{"gate": 0.07}``): the episodes its gate flags at reset are executed by the trajectory
        optimiser instead of the model (a deployment option; needs the ``trajopt`` extra). Each
        record then holds ``fallback`` (handed over or not), ``fallback_forecast`` and, where handed
        over, ``fallback_planning_time`` (and with ``target_tolerance`` ``fallback_handed_back``: the
        step the episode went back to the model, or None; or ``fallback_motion_replans``); the result
        ``fallback`` (its keywords, the share handed over, their ASR and planning time, the share of
        those handed back or the re-solves per handed episode)
    """
    import torch as th

    env_kwargs = model_env_kwargs(model, env_kwargs)
    if threads is None:
        threads = 1 if n_envs > 1 and env_kwargs.get("backend", "pybullet") != "momentum" else 0
    check_int("threads", threads, minimum=0, note="0: leave torch's setting")
    before = th.get_num_threads()
    spec = getattr(model, "view_spec", None)  # a baseline trained on a single-agent view: the same view here
    if shield is None:
        shield = getattr(model, "shield", None)
    if shield is not None and shield is not False:
        from sb3_dacmp.shield import ClearanceShield, ShieldVecEnv

        shield = ClearanceShield() if shield is True else shield
        if not isinstance(shield, ClearanceShield):
            raise ValueError(f"shield must be None, True or a ClearanceShield, got {shield!r}")
    else:
        shield = None

    if fallback is not None:
        from sb3_dacmp.experts.fallback import OptimiserFallback

        probe = OptimiserFallback(1, **dict(fallback))  # checked before any worker starts
        fallback = probe.config()
        if _use_workers(workers, n_envs, env_kwargs):
            # The optimiser's problem built here, once (~1 min), into the process's solver cache,
            # which the forked workers and later evaluations of this process (robust_points' nine)
            # share, instead of in every worker of every evaluation. In-process it is built on the
            # first handed-over episode.
            probe.expert.optimizer._build(probe.expert.episode_steps)
    actors: List[ModelActor] = []

    def on_done(i, info):
        record = _metrics(i, info)
        if shield is not None:
            record["shield_steps"] = info["shield_steps"]
        if fallback is not None:
            record.update(actors[-1].fallback.status(i))
        return record

    def setup(venv, n):
        if shield is not None:
            venv = ShieldVecEnv(venv, shield)
        if spec is not None:
            from envs.wrappers import AgentView

            venv = AgentView(venv, **spec)
        actor = ModelActor(model, n, deterministic, fallback=fallback)
        actors.append(actor)
        return venv, actor, actor.reset, on_done, actor.close

    try:
        if threads:
            th.set_num_threads(threads)
        records = _episodes(setup, episodes, seed, n_envs, env_kwargs, progress, workers, check_episode_scheme(episode_scheme))
    finally:
        th.set_num_threads(before)
    result = aggregate_metrics(records)
    result["config"] = {"policy": type(model).__name__, "episodes": episodes, "seed": seed, "n_envs": n_envs,
                        "env_kwargs": env_kwargs, "deterministic": deterministic, "view": spec,
                        "workers": _use_workers(workers, n_envs, env_kwargs), "episode_scheme": episode_scheme,
                        "shield": shield.config() if shield is not None else None,
                        "residual": getattr(model, "residual_config", None), "fallback": fallback}
    if fallback is not None:
        handed = np.array([r["fallback"] for r in records], bool)
        times = np.array([r.get("fallback_planning_time", 0.0) for r in records], float)
        result["fallback"] = {**fallback, "episodes_handed": float(handed.mean()),
                              "asr_handed": float(np.mean([r["success"] for r, h in zip(records, handed) if h])) if handed.any() else None,
                              "asr_kept": float(np.mean([r["success"] for r, h in zip(records, handed) if not h])) if not handed.all() else None,
                              "planning_s_per_handed": float(times[handed].mean()) if handed.any() else None,
                              "planning_s_per_episode": float(times.mean())}
        if fallback.get("target_tolerance") is not None:
            rows = [r for r, h in zip(records, handed) if h]
            # handed back: on a shift, or where a re-solve touched in the model check
            result["fallback"]["handed_back"] = float(np.mean([r["fallback_handed_back"] is not None for r in rows])) if rows else None
            if fallback["on_target_motion"] != "hand_back":
                result["fallback"]["motion_replans"] = float(np.mean([r["fallback_motion_replans"] for r in rows])) if rows else None
        if fallback.get("watch_step"):
            late = [r for r in records if r["fallback_late"] is not None]
            mass = [r["fallback_mass_estimate"] for r in records if r["fallback_mass_estimate"] is not None]
            speed = [r["fallback_speed_estimate"] for r in records if r["fallback_speed_estimate"] is not None]
            result["fallback"].update(
                handed_late=len(late) / len(records), asr_handed_late=float(np.mean([r["success"] for r in late])) if late else None,
                watch_replans=float(np.mean([r["fallback_watch_replan"] for r in records])),
                mass_estimate_median=float(np.median(mass)) if mass else None,
                speed_estimate_median=float(np.median(speed)) if speed else None)
    if shield is not None:
        steps = np.array([r["shield_steps"] for r in records], float)
        result["shield"] = {**shield.config(), "episodes_acted": float(np.mean(steps > 0)),
                            "steps_acted": float(steps.sum() / (len(steps) * env_kwargs.get("episode_steps", 50)))}
    result["per_episode"] = records
    return result


def format_table(result: Dict[str, Any], title: str) -> str:
    lines = [title, f"{'metric':<26}{'value':>12}  unit"]
    for label, key, unit in METRIC_ROWS:
        lines.append(f"{label:<26}{result[key]:>12.4f}  {unit}")
    if "planning" in result:
        p = result["planning"]
        lines.append(f"{'planning median / p95':<26}{p['median_time_s']:>7.3f} / {p['p95_time_s']:.3f}  s")
        lines.append(f"{'planning outcomes':<26}{json.dumps(p['status_counts'])}  (the reset's plans)")
        if "mean_replans" in p:
            lines.append(f"{'re-plans per episode':<26}{p['mean_replans']:>12.2f}")
    if "failure_causes" in result:
        lines.append(f"{'episodes by outcome':<26}{json.dumps(result['failure_causes'])}")
    if "shield" in result:
        sh = result["shield"]
        lines.append(f"{'shield acted':<26}{sh['episodes_acted']:>12.4f}  of episodes ({sh['steps_acted']:.4f} of steps)")
    if "fallback" in result:
        fb = result["fallback"]
        lines.append(f"{'handed to the optimiser':<26}{fb['episodes_handed']:>12.4f}  of episodes (gate {fb['gate']} rad)")
        if fb["asr_handed"] is not None:
            lines.append(f"{'  ASR handed / kept':<26}{fb['asr_handed']:>7.3f} / {fb['asr_kept'] if fb['asr_kept'] is not None else float('nan'):.3f}")
            lines.append(f"{'  planning per handed':<26}{fb['planning_s_per_handed']:>12.2f}  s ({fb['planning_s_per_episode']:.2f} s per episode)")
        if fb.get("handed_back") is not None:
            lines.append(f"{'  handed back to model':<26}{fb['handed_back']:>12.4f}  of those (target moved > {fb['target_tolerance']})")
        if fb.get("motion_replans") is not None:
            lines.append(f"{'  re-solves, target moved':<26}{fb['motion_replans']:>12.2f}  per handed episode (> {fb['target_tolerance']})")
        if fb.get("watch_step"):
            late = f" (ASR {fb['asr_handed_late']:.3f})" if fb["asr_handed_late"] is not None else ""
            nan = float("nan")
            lines.append(f"{'  handed late (watch)':<26}{fb['handed_late']:>12.4f}  of episodes at step {fb['watch_step']}{late}")
            lines.append(f"{'  re-solved (watch)':<26}{fb['watch_replans']:>12.4f}  of episodes (median estimates: bus mass "
                         f"{fb['mass_estimate_median'] if fb['mass_estimate_median'] is not None else nan:.3f}, arm speed "
                         f"{fb['speed_estimate_median'] if fb['speed_estimate_median'] is not None else nan:.3f} x nominal)")
    return "\n".join(lines)
