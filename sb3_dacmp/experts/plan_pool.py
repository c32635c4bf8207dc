"""Plan pools: trajectory-optimisation plans solved once for a fixed set of targets, reused.

Guiding training with the optimiser (``TrajOptExpert`` as the TESG prior) needs a plan for every
guided episode: the paper's 16 guided updates of 1600 episodes are ~25 600 plans, about 26 hours
of IPOPT on two cores at the 7.8 s a plan takes here. A pool turns that into a one-time cost: P
targets are drawn the env's way, their plans solved once (in parallel, resumably) and saved, and
during the guided episodes the env draws its targets from the pool
(``SpaceManipulatorVecEnv(target_pool=FILE, target_pool_episodes=N)``) while the expert looks the
plans up instead of solving (``TrajOptExpert(plan_pool=FILE)``; a target or start state the pool
does not hold is solved as usual). Both sides read the same ``.npz`` file; an RRT*-guided control
run uses the same targets through the env option alone, so an A/B differs only in the teacher.

File layout (``numpy.savez_compressed``; P plans of n steps):

* ``target_pos`` (P, 3), ``target_quat`` (P, 4, x-y-z-w): the targets (the env reads these two);
* ``x0`` (P, 13), ``com0`` (P, 3): the start state the plan was solved from
  (``trajopt.state_from_info``), matched at lookup, so a plan is reused only from its own start;
* ``controls`` (P, n, 9): the plan in physical units (joint velocities rad/s, bus torque N m);
* ``feasible`` (P,): whether the plan met all three thresholds without contact in its model
  check; ``planning_time`` (P,) seconds; ``done`` (P,): which rows are solved (a pool being
  built is saved as it grows, and ``build`` resumes it);
* ``seed``, ``expert_kwargs`` (JSON): how it was made.

Build one: ``python -m sb3_dacmp.experts.plan_pool --size 256 --seed 100 --out POOL.npz``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from ..checks import check_int

from .plan_store import STATE_TOL, TARGET_TOL, PlanPool  # noqa: F401  (the file format, re-exported for its users)


def pool_targets(size: int, seed: int) -> List[Dict[str, Any]]:
    """The reset infos of ``size`` consecutive episodes of the momentum env reset with ``seed``
    (the targets training would meet, from a stream of their own)."""
    from envs.space_manipulator.env import SpaceManipulatorEnv

    env = SpaceManipulatorEnv(backend="momentum")
    infos = [env.reset(seed=seed)[1]] + [env.reset()[1] for _ in range(size - 1)]
    env.close()
    return infos


_WORKER: Dict[str, Any] = {}


def _solve_one(job: Tuple[int, Mapping[str, Any], Mapping[str, Any]]):
    from .trajopt import TrajOptExpert, state_from_info

    k, info, kwargs = job
    if "expert" not in _WORKER:
        _WORKER["expert"] = TrajOptExpert(1, **kwargs)
    expert = _WORKER["expert"]
    expert.reset(0, info)
    st = expert.status[0]
    x0, com0 = state_from_info(info)
    return k, x0, com0, np.asarray(expert.plans[0]), st["status"] == "feasible", float(st["planning_time"])


def build(out, size: int, seed: int, workers: int = 2, expert_kwargs: Optional[Mapping[str, Any]] = None,
          save_every: int = 8, log=print) -> PlanPool:
    """Solve (or finish solving) the pool ``out``: ``size`` targets from ``pool_targets(size,
    seed)``, planned by ``TrajOptExpert(1, **expert_kwargs)`` in ``workers`` processes; saved
    every ``save_every`` plans, so a stopped build resumes where it was."""
    check_int("size", size, minimum=1)
    check_int("workers", workers, minimum=1)
    check_int("save_every", save_every, minimum=1)
    kwargs = dict(expert_kwargs or {})
    if "replan_every" in kwargs:
        raise ValueError("expert_kwargs: a pool holds the reset's open-loop plans; replan_every is the executing expert's")
    infos = pool_targets(size, seed)
    from .trajopt import state_from_info

    pos = np.stack([np.asarray(i["observed_target_pos"], float) for i in infos])
    quat = np.stack([np.asarray(i["observed_target_quat"], float) for i in infos])
    n = int(kwargs.get("episode_steps", 50))
    out = Path(out)
    if out.exists():
        pool = PlanPool.load(out)
        if pool.seed != seed or len(pool) != size or pool.expert_kwargs != json.loads(json.dumps(kwargs, sort_keys=True)):
            raise ValueError(f"{out} holds a pool of {len(pool)} targets (seed {pool.seed}, expert_kwargs {pool.expert_kwargs}); "
                             f"asked for {size} (seed {seed}, {kwargs}): give another --out")
        if not (np.allclose(pool.target_pos, pos, atol=TARGET_TOL, rtol=0) and np.allclose(pool.target_quat, quat, atol=TARGET_TOL, rtol=0)):
            raise ValueError(f"{out}'s targets differ from the ones seed {seed} draws now (the env's target sampling changed)")
    else:
        starts = [state_from_info(i) for i in infos]
        pool = PlanPool(pos, quat, np.stack([s[0] for s in starts]), np.stack([s[1] for s in starts]), np.zeros((size, n, 9)),
                        np.zeros(size, bool), np.zeros(size), np.zeros(size, bool), int(seed), json.loads(json.dumps(kwargs, sort_keys=True)))
    todo = [k for k in range(size) if not pool.done[k]]
    log(f"plan pool {out}: {size - len(todo)} of {size} solved; solving {len(todo)} in {workers} process(es)")
    t0, since_save = time.time(), 0
    jobs = [(k, dict(infos[k]), kwargs) for k in todo]
    ctx = mp.get_context("spawn")  # CasADi and OMPL are not fork-safe
    with (ctx.Pool(workers) if workers > 1 else _Serial()) as workers_pool:
        for k, x0, com0, controls, feasible, seconds in workers_pool.imap_unordered(_solve_one, jobs):
            if not (np.allclose(x0, pool.x0[k], atol=STATE_TOL, rtol=0) and np.allclose(com0, pool.com0[k], atol=STATE_TOL, rtol=0)):
                raise RuntimeError(f"target {k}: the start state differs from the pool's")
            pool.controls[k], pool.feasible[k], pool.planning_time[k], pool.done[k] = controls, feasible, seconds, True
            since_save += 1
            if since_save >= save_every:
                pool.save(out)
                since_save = 0
                s = pool.summary()
                log(f"  {s['plans']}/{size} plans, {s['feasible']} feasible, {time.time() - t0:.0f} s")
    pool.save(out)
    log(json.dumps(pool.summary()))
    return pool


class _Serial:
    """A one-process stand-in for ``multiprocessing.Pool`` (``workers=1``)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    @staticmethod
    def imap_unordered(fn, jobs):
        return map(fn, jobs)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.experts.plan_pool", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="the pool file (.npz); an unfinished one is resumed")
    parser.add_argument("--size", type=int, required=True, help="targets in the pool")
    parser.add_argument("--seed", type=int, default=100, help="the targets' seed (default 100: a stream of its own; a training run of seed s seeds its 64 envs s..s+63, "
                             "the evaluations 0, 1 and 777+)")
    parser.add_argument("--workers", type=int, default=2, help="solver processes (default 2)")
    parser.add_argument("--goals", type=int, default=2, help="TrajOptExpert goals: IK goal configurations tried as warm starts")
    args = parser.parse_args(argv)
    for name in ("size", "workers", "goals"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    build(args.out, args.size, args.seed, args.workers, {"goals": args.goals})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
