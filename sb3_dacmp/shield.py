"""A clearance shield: a safety filter between the arm agent and the joints.

The manipulator's learned policy has no notion of contact (the paper's reward ignores it), and
about a quarter of its PyBullet episodes touch the spacecraft. The shield projects each joint
velocity command so that, to first order, no pair of the collision model (arm links against the
bus and against each other, the same capsule model the experts and the momentum backend use)
closes below ``stop_distance`` within the control step; commands that keep every watched pair
clear pass unchanged. It is the generalized-Jacobian expert's collision constraint, applied to
any command: each pair closer than ``watch_distance`` gives a one-sided linear constraint
``grad_p . qdot >= (stop_distance - clearance_p) / dt`` on the joint rates, enforced by cyclic
Euclidean projections (Gauss-Seidel over the pairs, closest first), so the motion slides along an
obstacle instead of stopping. Clearance depends on the joint angles alone (the bus moves with the
arm's base), so the filter needs only ``q``.

Used at execution: ``python -m sb3_dacmp.evaluate --model M --shield`` (the records count the
steps on which it acted), or a :class:`ClearanceShield` called on any policy's normalised arm
actions. ``guard_steps=2`` adds the delay guard for an actuator that may run a command a step late
(``--shield-guard-steps 2``).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from envs.space_manipulator import collision, model

CONTROL_DT = 0.1
VMAX = model.JOINT_VELOCITY_LIMIT
_JOINT_LIMITS = np.ascontiguousarray(np.broadcast_to(np.asarray(model.JOINT_LIMITS, float), (6,)))


def project_clearance(clear: np.ndarray, grad: np.ndarray, qdot: np.ndarray, stop_distance: float,
                      watch_distance: float, dt: float = CONTROL_DT, sweeps: int = 10,
                      box: Optional[Tuple[np.ndarray, np.ndarray]] = None) -> Tuple[np.ndarray, bool]:
    """``qdot`` (6,) projected so that no pair closer than ``watch_distance`` has its linearised
    clearance fall below ``stop_distance`` within ``dt``; ``clear`` (P,), ``grad`` (P, 6): one
    configuration's clearances and their joint gradients. With ``box = (lo, hi)`` the rates also
    stay within those bounds (the joint stops and the speed limit): each sweep projects onto the
    pairs' half-spaces, then onto the box (alternating projections onto convex sets), so that a
    joint held at its stop is not asked for the escape motion the joint cannot make. Returns the
    rates and whether any constraint acted."""
    near = np.flatnonzero(clear < watch_distance)
    if not len(near):
        return qdot, False
    acted = False
    order = near[np.argsort(clear[near])]
    for _ in range(sweeps):
        worst = 0.0
        for p in order:
            g = grad[p]
            gg = g @ g
            if gg < 1e-12:
                continue
            deficit = (stop_distance - clear[p]) / dt - g @ qdot  # d clearance / dt must reach the bound
            if deficit > 1e-12:
                qdot = qdot + deficit * g / gg
                worst = max(worst, deficit)
                acted = True
        if box is not None:
            qdot = np.clip(qdot, box[0], box[1])
        if worst < 1e-9:
            break
    return qdot, acted


def rate_box(q: np.ndarray, dt: float = CONTROL_DT) -> Tuple[np.ndarray, np.ndarray]:
    """The joint rates (lo, hi) that keep ``q`` within the joint ranges over ``dt`` and within the
    speed limit (the env stops a joint at its range; a rate beyond it is not executed)."""
    lim = model.JOINT_LIMITS
    lo = np.clip((-lim - q) / dt, -VMAX, VMAX)
    hi = np.clip((lim - q) / dt, -VMAX, VMAX)
    return np.minimum(lo, hi), np.maximum(lo, hi)


def clearance_filter(q: np.ndarray, qdot: np.ndarray, stop_distance: float = 0.01, watch_distance: float = 0.08,
                     engine: str = "numba", respect_limits: bool = False, steps: int = 1) -> Tuple[np.ndarray, np.ndarray]:
    """Joint rates ``qdot`` (n, 6) at joint angles ``q`` (n, 6) projected by
    :func:`project_clearance` for every env with a pair closer than ``watch_distance``; returns
    the rates (clipped to the joint speed limit) and which envs the constraint changed (n,).
    ``engine``: ``"numba"`` (compiled kernels: lower bounds far from contact, exact near it; the
    whole filter one compiled loop over the envs, ``sb3_dacmp.kernels.clearance_filter_batch``)
    or ``"numpy"`` (the reference geometry, every pair exact). ``respect_limits``: keep the rates
    within :func:`rate_box` during the projection (the shield; the GJM expert clamps its joints
    before projecting and keeps its original behaviour with False). ``steps``: the clearance must
    hold after that many control steps at the rate, not only after one (2: safe also if the same
    rate is executed again at the next step, as under an action delay; the joint box stays one
    step's)."""
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ValueError(f"steps must be an integer >= 1, got {steps!r}")
    if not (np.isfinite(stop_distance) and np.isfinite(watch_distance) and 0 < stop_distance < watch_distance):
        raise ValueError(f"need 0 < stop_distance < watch_distance (m), got {stop_distance!r}, {watch_distance!r}")
    if engine not in ("numba", "numpy"):
        raise ValueError(f"engine must be 'numba' or 'numpy', got {engine!r}")
    q = np.ascontiguousarray(q, dtype=float)
    qdot = np.array(qdot, dtype=float)
    if q.ndim != 2 or q.shape[1] != 6 or qdot.shape != q.shape:
        raise ValueError(f"q and qdot must both be (n, 6), got {q.shape} and {qdot.shape}")
    acted = np.zeros(len(q), bool)
    if engine == "numpy":
        clear_all, grad_all = collision.clearance_jacobians(q)
        for i in np.flatnonzero((clear_all < watch_distance).any(1)):
            box = rate_box(q[i]) if respect_limits else None
            qdot[i], acted[i] = project_clearance(clear_all[i], grad_all[i], qdot[i], stop_distance, watch_distance,
                                                  dt=CONTROL_DT * steps, box=box)
    else:  # the compiled twin of the loop above (sb3_dacmp.kernels): the same projections, per env in parallel
        from . import kernels as compiled

        out = np.empty_like(qdot)
        compiled.clearance_filter_batch(q, np.ascontiguousarray(qdot), float(stop_distance), float(watch_distance), bool(respect_limits),
                                        _JOINT_LIMITS, float(VMAX), CONTROL_DT, out, acted, float(steps))
        return out, acted
    return np.clip(qdot, -VMAX, VMAX), acted


class ClearanceShield:
    """The filter with its distances, for normalised arm actions (``qdot / VMAX``, as the env's
    ``manipulator`` action) of a batch of envs.

    :param stop_distance: clearance (m) that no checked pair may close below within a step
    :param watch_distance: pairs closer than this (m) are checked each step; the default 0.3 m
        covers what a point of the wrist can travel in one 0.1 s step at the joint speed limit
        (with 0.08 m, the GJM expert's, fast commands reached the bus between two checks: 3 of 16
        envs driven at constant random full-speed rates touched it, none with 0.3 m)
    :param guard_steps: 1 (default): each command is made safe for the step it is sent for. 2 or
        more (the *delay guard*, for an actuator that may execute a command one step late, as the
        env's ``action_delay`` does): each command is kept clear for that many steps, and also from
        where the command this shield passed at the preceding step leaves the arm were it executed
        once more now (``clearance_filter(..., steps=)`` at both states, alternately, twice). It
        then remembers what it passed per env: call :meth:`reset` for the envs whose episode starts
        (``ShieldVecEnv`` and DualPPO's shield plug-in do). On 200 PyBullet episodes of development
        seed 1 the shipped reference with ``action_delay=0.5`` touched the spacecraft in 16.5 % of
        them with the plain shield and in 1 % with ``guard_steps=2``; nominal the same ASR, no
        contact (``benchmarks/results/shield_guard/``)
    """

    #: the agent whose actions it filters, and the info entry holding the state it filters them at:
    #: what an algorithm holding a shield reads, so that it names neither
    agent = "manipulator"
    state_key = "joint_angles"

    def __init__(self, stop_distance: float = 0.01, watch_distance: float = 0.3, guard_steps: int = 1):
        clearance_filter(np.zeros((0, 6)), np.zeros((0, 6)), stop_distance, watch_distance)  # validates
        if isinstance(guard_steps, bool) or not isinstance(guard_steps, (int, np.integer)) or guard_steps < 1:
            raise ValueError(f"guard_steps must be an integer >= 1 (1: no delay guard), got {guard_steps!r}")
        self.stop_distance, self.watch_distance, self.guard_steps = float(stop_distance), float(watch_distance), int(guard_steps)
        self._passed: Optional[np.ndarray] = None  # (n, 6) rad/s: what it passed last, per env (the delay guard)

    def reset(self, indices=None) -> None:
        """Forget what was passed to the envs ``indices`` (all: None), whose episodes start."""
        if self._passed is not None:
            if indices is None:
                self._passed = None
            else:
                self._passed[np.asarray(list(indices), int)] = 0.0

    def __call__(self, joint_angles: np.ndarray, arm_actions: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """Normalised arm actions (n, 6) at ``joint_angles`` (n, 6): the filtered actions and
        which envs it changed."""
        rates = np.clip(arm_actions, -1.0, 1.0) * VMAX
        if self.guard_steps == 1:
            qdot, acted = clearance_filter(joint_angles, rates, self.stop_distance, self.watch_distance, respect_limits=True)
            return qdot / VMAX, acted
        q = np.asarray(joint_angles, float)
        if self._passed is None or self._passed.shape != q.shape:
            self._passed = np.zeros_like(q)  # nothing passed yet: the first check is the plain one
        acted = np.zeros(len(q), bool)
        qdot = rates
        for _ in range(2):
            qdot, once = clearance_filter(q + self._passed * CONTROL_DT, qdot, self.stop_distance, self.watch_distance, respect_limits=True)
            qdot, held = clearance_filter(q, qdot, self.stop_distance, self.watch_distance, respect_limits=True, steps=self.guard_steps)
            acted |= once | held
        self._passed = qdot.copy()
        return qdot / VMAX, acted

    def config(self) -> dict:
        return {"stop_distance": self.stop_distance, "watch_distance": self.watch_distance,
                **({} if self.guard_steps == 1 else {"guard_steps": self.guard_steps})}


class ShieldVecEnv(VecEnvWrapper):
    """A vector-env wrapper that passes every ``manipulator`` action through a
    :class:`ClearanceShield` before the envs execute it (the joint angles come from the envs'
    infos, so it wraps any SpaceManipulator vector env, PyBullet or momentum, below any agent
    view). Each step's info gets ``shield_acted`` (bool); the info of a finished episode gets
    ``shield_steps``, the number of its steps on which the shield changed the command.

    It works on the true joint angles, also under an observation-delay scenario: it is part of
    the robot, not of the agent's observation.
    """

    def __init__(self, venv, shield: ClearanceShield):
        if not isinstance(shield, ClearanceShield):
            raise ValueError(f"shield must be a ClearanceShield, got {type(shield).__name__}")
        space = getattr(venv.action_space, "spaces", None)
        if space is None or "manipulator" not in space:
            raise ValueError("ShieldVecEnv wraps a SpaceManipulator vector env (Dict action space with 'manipulator')")
        super().__init__(venv)
        self.shield = shield
        self._q = np.zeros((self.num_envs, 6))
        self._counts = np.zeros(self.num_envs, int)
        self._acted = np.zeros(self.num_envs, bool)

    def _q_from_reset(self, indices) -> None:
        self.reset_infos = self.venv.reset_infos
        for i in indices:
            self._q[i] = self.reset_infos[i]["joint_angles"]
        self.shield.reset(indices)  # the delay guard forgets what it passed in the finished episodes

    def reset(self):
        obs = self.venv.reset()
        self._q_from_reset(range(self.num_envs))
        self._counts[:] = 0
        return obs

    def step_async(self, actions) -> None:
        if isinstance(actions, dict):
            arm = np.asarray(actions["manipulator"], float).reshape(self.num_envs, 6)
            safe, acted = self.shield(self._q, arm)
            actions = {**actions, "manipulator": safe}
        else:  # a list of per-env dicts, as DualPPO.predict gives
            arm = np.stack([np.asarray(a["manipulator"], float) for a in actions])
            safe, acted = self.shield(self._q, arm)
            actions = [{**a, "manipulator": safe[i]} for i, a in enumerate(actions)]
        self._acted = acted
        self._counts += acted
        self.venv.step_async(actions)

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for i, info in enumerate(infos):
            info["shield_acted"] = bool(self._acted[i])
            self._q[i] = info["joint_angles"]
        done = np.flatnonzero(dones)
        for i in done:
            infos[i]["shield_steps"] = int(self._counts[i])
            self._counts[i] = 0
        self._q_from_reset(done)  # an auto-reset env starts its next episode from its reset state
        return obs, rewards, dones, infos
