"""The plan pool's file and lookup (:class:`PlanPool`): the arrays of a pool of trajectory-optimiser
plans, read by the optimiser's expert (``trajopt.TrajOptExpert(plan_pool=...)``) and written by the
pool's builder (``plan_pool``). Its own module so that the expert and the builder do not import
each other: the builder runs the expert, the expert reads only this file format.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np

TARGET_TOL = 1e-9  # positions (m) and rotation-matrix entries: a pool target is the env's own copy
STATE_TOL = 1e-8  # start state (q, quaternion, L) and centre of mass


@dataclass
class PlanPool:
    """The arrays of a pool file (see the module docstring)."""

    target_pos: np.ndarray
    target_quat: np.ndarray
    x0: np.ndarray
    com0: np.ndarray
    controls: np.ndarray
    feasible: np.ndarray
    planning_time: np.ndarray
    done: np.ndarray
    seed: int
    expert_kwargs: Dict[str, Any]

    FIELDS = ("target_pos", "target_quat", "x0", "com0", "controls", "feasible", "planning_time", "done")

    def __post_init__(self):
        from envs.space_manipulator.kinematics import quat_to_matrix

        p = len(self.target_pos)
        shapes = {"target_pos": (p, 3), "target_quat": (p, 4), "x0": (p, 13), "com0": (p, 3), "feasible": (p,),
                  "planning_time": (p,), "done": (p,)}
        for k, shape in shapes.items():
            if np.shape(getattr(self, k)) != shape:
                raise ValueError(f"plan pool field {k!r} must have shape {shape}, got {np.shape(getattr(self, k))}")
        if self.controls.ndim != 3 or self.controls.shape[0] != p or self.controls.shape[2] != 9:
            raise ValueError(f"plan pool field 'controls' must have shape ({p}, n, 9), got {self.controls.shape}")
        self._rot = np.stack([quat_to_matrix(q) for q in self.target_quat]) if p else np.zeros((0, 3, 3))

    def __len__(self) -> int:
        return len(self.target_pos)

    @classmethod
    def load(cls, path) -> "PlanPool":
        try:
            with np.load(path, allow_pickle=False) as data:
                missing = [k for k in cls.FIELDS + ("seed", "expert_kwargs") if k not in data.files]
                if missing:
                    raise ValueError(f"plan pool {str(path)!r} lacks {missing} (is it a plan pool file?)")
                arrays = {k: data[k] for k in cls.FIELDS}
                seed, kwargs = int(data["seed"]), json.loads(str(data["expert_kwargs"]))
        except OSError as e:
            raise ValueError(f"plan_pool {str(path)!r} is not a readable .npz file ({e})") from None
        arrays["feasible"] = arrays["feasible"].astype(bool)
        arrays["done"] = arrays["done"].astype(bool)
        return cls(**arrays, seed=seed, expert_kwargs=kwargs)

    def save(self, path) -> None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez_compressed(tmp, **{k: getattr(self, k) for k in self.FIELDS}, seed=np.int64(self.seed),
                            expert_kwargs=np.str_(json.dumps(self.expert_kwargs, sort_keys=True)))
        os.replace(tmp, path)  # a build stopped mid-write leaves the previous file whole

    def lookup(self, target_pos, target_rot, x0, com0) -> Optional[int]:
        """The row solved for this target from this start state, or None."""
        if not len(self):
            return None
        hit = (self.done
               & np.all(np.abs(self.target_pos - np.asarray(target_pos, float)) <= TARGET_TOL, axis=1)
               & np.all(np.abs(self._rot - np.asarray(target_rot, float)) <= TARGET_TOL, axis=(1, 2))
               & np.all(np.abs(self.x0 - np.asarray(x0, float)) <= STATE_TOL, axis=1)
               & np.all(np.abs(self.com0 - np.asarray(com0, float)) <= STATE_TOL, axis=1))
        rows = np.flatnonzero(hit)
        return int(rows[0]) if len(rows) else None

    def summary(self) -> Dict[str, Any]:
        d = self.done
        return {"plans": int(d.sum()), "size": len(self), "feasible": int((self.feasible & d).sum()),
                "planning_s_mean": float(self.planning_time[d].mean()) if d.any() else None,
                "planning_s_total": float(self.planning_time[d].sum())}
