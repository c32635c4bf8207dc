"""RRT* joint-space prior for the manipulator (paper, section 3.3.1), with OMPL.

Per episode, under the fixed-base assumption the paper makes:

1. Goal configurations: the robot model's fixed-base inverse kinematics of the target pose
   as the agents observe it (``info["observed_target_*_base"]``, bus frame: the true target
   unless target observation errors offset it), every solution with its 2pi-equivalents of joints 1-2
   (``kinematics.equivalent_configurations``), collision-free ones only, nearest first by the
   largest joint displacement.
2. Path: the nearest goal whose straight joint-space segment is valid (then the path is already
   optimal for the path-length objective and no planning is needed); if there is none, OMPL's
   RRTstar in the 6-D joint space to the nearest goal within ``planning_time`` seconds. Validity = no self-collision and no contact with the bus or
   panels, checked on a PyBullet client of the expert's own holding the same model, the bus at
   rest at the origin; motions are checked at ``resolution`` rad.
3. Time parameterisation: the path is followed at the joint speed limit (each segment takes
   max|dq|/2 s), sampled at the 0.1 s control steps; the action drives the arm from its
   measured joint angles to the next sample (so small tracking errors are corrected), and after
   the path ends keeps steering to the goal configuration (zero once there).

Re-planning: planning is done at reset and again, from the measured joint angles, at every step
where the observed target has moved more than ``replan_pos_tol`` / ``replan_ori_tol`` from the
one the plan was made for (a spinning target, an observation error fading out); in the nominal
task the target never moves and the prior plans once, as the paper's does.
``status[i]["replans"]`` counts them. ``replan_frame="bus"`` (beyond the paper) compares the
observed target in the bus frame instead, so the prior also re-plans when the bus has turned
under the arm: the loop is closed on the fixed-base assumption, whose plan otherwise misses the
target by the bus's rotation.

Failures never raise inside a rollout and are reported in ``status[i]`` (``"no_ik"``: no
collision-free IK solution -> the expert holds the arm still; ``"failed"``: no valid path in the
time budget -> it moves along the straight segment as far as that is collision-free and stops
there, so the prior never drives the arm into the bus or itself).
"""

from __future__ import annotations

import gc
import time
from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np

from envs.space_manipulator import model
from envs.space_manipulator.kinematics import analytic_ik, ik_candidates, quat_to_matrix
from envs.space_manipulator.momentum import check_goal_choice, goal_order
from envs.space_manipulator.robot import SpaceRobotSim

from ..checks import check_positive
from .base import ExpertPolicy

CONTROL_DT = 0.1
VMAX = model.JOINT_VELOCITY_LIMIT


_OMPL_SEEDED = False


def _quiet_ompl(seed: int) -> None:
    """Silence OMPL's console output; seed its sampler once per process (it allows only that)."""
    global _OMPL_SEEDED
    from ompl import util as ou

    ou.setLogLevel(ou.LOG_NONE)
    if not _OMPL_SEEDED:
        ou.RNG.setSeed(int(seed) + 1)  # OMPL rejects seed 0
        _OMPL_SEEDED = True


class GeometryChecker:
    """Fixed-base collision checks from the model's primitive shapes (``envs...collision``),
    vectorised: a whole segment is checked in one call. Same shapes as the URDF; agreement with
    PyBullet's checks is tested. Much faster than a PyBullet query per configuration."""

    def __init__(self):
        from envs.space_manipulator.collision import in_collision

        self._in_collision = in_collision
        self.checks = 0

    def valid(self, q: Sequence[float]) -> bool:
        self.checks += 1
        return not bool(self._in_collision(np.asarray(q, float)[None])[0])

    def valid_many(self, qs: np.ndarray) -> np.ndarray:
        self.checks += len(qs)
        return ~self._in_collision(np.asarray(qs, float).reshape(-1, 6))

    def segment_valid(self, a: np.ndarray, b: np.ndarray, resolution: float) -> bool:
        return self.valid_prefix(a, b, resolution) == 1.0

    def valid_prefix(self, a: np.ndarray, b: np.ndarray, resolution: float) -> float:
        n = max(1, int(np.ceil(np.abs(b - a).max() / resolution)))
        qs = a + (b - a) * (np.arange(n + 1) / n)[:, None]
        self.checks += n + 1
        hit = np.flatnonzero(self._in_collision(qs))
        return 1.0 if len(hit) == 0 else max(0, int(hit[0]) - 1) / n

    def close(self) -> None:
        pass


class JointSpaceChecker:
    """Fixed-base collision checks of arm configurations on a private PyBullet client."""

    def __init__(self):
        self.sim = SpaceRobotSim()
        self.sim.reset(model.HOME_JOINT_ANGLES)
        self.checks = 0

    def valid(self, q: Sequence[float]) -> bool:
        self.checks += 1
        c, sim = self.sim.client, self.sim
        for j, v in zip(sim.joint_indices, q):
            c.resetJointState(sim.body, j, float(v), 0.0)
        return not sim.contacts(refresh=True)

    def valid_many(self, qs: np.ndarray) -> np.ndarray:
        return np.array([self.valid(q) for q in qs], dtype=bool)

    def segment_valid(self, a: np.ndarray, b: np.ndarray, resolution: float) -> bool:
        return self.valid_prefix(a, b, resolution) == 1.0

    def valid_prefix(self, a: np.ndarray, b: np.ndarray, resolution: float) -> float:
        """Largest fraction s in [0, 1] such that the segment a -> a + s (b - a) is valid."""
        n = max(1, int(np.ceil(np.abs(b - a).max() / resolution)))
        for k in range(n + 1):
            if not self.valid(a + (b - a) * k / n):
                return max(0, k - 1) / n
        return 1.0

    def close(self) -> None:
        self.sim.close()


def time_parameterise(path: np.ndarray, steps: int) -> np.ndarray:
    """Joint references at control steps 0..steps along ``path`` at the joint speed limit."""
    seg = np.abs(np.diff(path, axis=0)).max(axis=1) / VMAX  # seconds per segment
    t_knots = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.minimum(np.arange(steps + 1) * CONTROL_DT, t_knots[-1])
    return np.stack([np.interp(t, t_knots, path[:, j]) for j in range(6)], axis=1)


REPLAN_FRAMES = ("inertial", "bus")


def _observed_target(info: Mapping[str, Any], frame: str = "inertial") -> tuple:
    """The observed target's position and unit quaternion from an env info, in the inertial
    frame or the bus frame."""
    suffix = "_base" if frame == "bus" else ""
    return (np.array(info[f"observed_target_pos{suffix}"], dtype=float),
            np.array(info[f"observed_target_quat{suffix}"], dtype=float))


class RRTStarArmExpert(ExpertPolicy):
    """The RRT* arm prior as a batched expert for the ``manipulator`` agent.

    :param planning_time: OMPL time budget per episode (s)
    :param resolution: joint-space collision-check resolution along motions (rad)
    :param max_motion: RRT* range, the longest tree edge (rad)
    :param checker: ``"pybullet"`` (a private PyBullet client, the reference) or ``"geometry"``
        (the batched primitive-shape check, for fast training rollouts)
    :param horizon: control steps of reference kept per episode (>= the episode length)
    :param replan_pos_tol: re-plan when the observed target has moved this far (m) from the one
        planned for
    :param replan_ori_tol: ... or turned this far (rad)
    :param replan_frame: ``"inertial"`` (the target as observed moves: spin, fading observation
        errors) or ``"bus"`` (beyond the paper: also when the bus turns under the arm)
    :param goal_choice: the order in which the goal's IK solutions are tried: ``"nearest"`` (the
        paper's prior: nearest first) or ``"attitude"`` (beyond the paper, the env option of the
        same name: the one whose straight joint path turns the bus least first) or ``"attitude:T"``
        (the nearest first unless its path turns the bus by T rad or more); the first tried is the env's goal
    :param seed: seed, once per process, of OMPL's sampler. Planning
        stops on a time budget, so an RRT* path (not a straight one) can differ between runs.
    """

    agents = ("manipulator",)
    state_attrs = ("refs", "goals", "steps", "planned_for")

    def __init__(
        self,
        n_envs: int = 1,
        planning_time: float = 0.5,
        resolution: float = 0.05,
        max_motion: float = 0.5,
        horizon: int = 200,
        seed: int = 0,
        checker: str = "pybullet",
        replan_pos_tol: float = 0.005,
        replan_ori_tol: float = 0.01,
        replan_frame: str = "inertial",
        goal_choice: str = "nearest",
    ):
        super().__init__(
            n_envs, planning_time=planning_time, resolution=resolution, max_motion=max_motion, horizon=horizon, seed=seed,
            checker=checker, replan_pos_tol=replan_pos_tol, replan_ori_tol=replan_ori_tol, replan_frame=replan_frame,
            goal_choice=goal_choice,
        )
        self.goal_choice = check_goal_choice(goal_choice)
        if replan_frame not in REPLAN_FRAMES:
            raise ValueError(f"replan_frame must be one of {REPLAN_FRAMES}, got {replan_frame!r}")
        self.replan_frame = replan_frame
        self.replan_pos_tol = check_positive("replan_pos_tol", replan_pos_tol)
        self.replan_ori_tol = check_positive("replan_ori_tol", replan_ori_tol)
        if checker not in ("pybullet", "geometry"):
            raise ValueError(f"checker must be 'pybullet' or 'geometry', got {checker!r}")
        if not max_motion > 0:
            raise ValueError(f"max_motion must be > 0 rad, got {max_motion!r}")
        self.max_motion = float(max_motion)
        if not planning_time > 0:
            raise ValueError(f"planning_time must be > 0 s, got {planning_time!r}")
        if not 0 < resolution <= 0.5:
            raise ValueError(f"resolution must be in (0, 0.5] rad, got {resolution!r}")
        self.planning_time = float(planning_time)
        self.resolution = float(resolution)
        self.horizon = int(horizon)
        self.checker = JointSpaceChecker() if checker == "pybullet" else GeometryChecker()
        self.refs: list = [None] * self.n_envs
        self.goals: list = [None] * self.n_envs
        self.steps = [0] * self.n_envs
        self.planned_for: list = [None] * self.n_envs  # (position, quaternion) of the observed target planned for
        _quiet_ompl(seed)

    # ---------------------------------------------------------------------------------------
    def goal_candidates(self, info: Mapping[str, Any], q0: np.ndarray) -> list:
        """Collision-free fixed-base IK solutions of the observed target (bus frame), nearest first
        (with ``goal_choice="attitude"``: the least bus-turning straight path from ``q0`` first)."""
        pos = np.asarray(info["observed_target_pos_base"]) - np.array(model.MOUNT_POS)
        rot = quat_to_matrix(np.asarray(info["observed_target_quat_base"]))
        sols, reached = analytic_ik(pos[None], rot[None])
        cands = ik_candidates(sols[0], reached[0], q0)
        if not cands:
            return []
        ok = self.checker.valid_many(np.stack(cands))
        free = [c for c, v in zip(cands, ok) if v]
        if len(free) > 1:  # the env's rule (momentum.goal_order): its first is the env's goal
            free = [free[k] for k in goal_order(q0, np.stack(free), self.goal_choice)]
        return free

    def goal_configuration(self, info: Mapping[str, Any], q0: np.ndarray) -> Optional[np.ndarray]:
        """The first of ``goal_candidates`` (the nearest collision-free IK solution by the largest
        joint displacement, or the least bus-turning one), or None."""
        cands = self.goal_candidates(info, q0)
        return cands[0] if cands else None

    def plan(self, q0: np.ndarray, goal: np.ndarray) -> tuple:
        """A valid joint-space path from ``q0`` to ``goal``: (path (n, 6), status, seconds)."""
        t0 = time.perf_counter()
        if self.checker.segment_valid(q0, goal, self.resolution):
            return np.stack([q0, goal]), "straight", time.perf_counter() - t0
        path = self._rrtstar(q0, goal)
        status = "rrtstar" if path is not None else "failed"
        if path is None:  # go along the straight segment as far as it is collision-free
            s = self.checker.valid_prefix(q0, goal, self.resolution)
            path = np.stack([q0, q0 + s * (goal - q0)])
        return path, status, time.perf_counter() - t0

    def plan_to_target(self, info: Mapping[str, Any], q0: np.ndarray) -> tuple:
        """Goal choice and plan: the nearest IK solution reachable along a straight segment if
        any (already optimal, no planning), else RRT* to the nearest one.

        :return: (goal or None, path or None, status, seconds)
        """
        t0 = time.perf_counter()
        cands = self.goal_candidates(info, q0)
        if not cands:
            return None, None, "no_ik", time.perf_counter() - t0
        for c in cands:
            if self.checker.segment_valid(q0, c, self.resolution):
                return c, np.stack([q0, c]), "straight", time.perf_counter() - t0
        path, status, _ = self.plan(q0, cands[0])
        return cands[0], path, status, time.perf_counter() - t0

    def _rrtstar(self, q0: np.ndarray, goal: np.ndarray) -> Optional[np.ndarray]:
        from ompl import base as ob
        from ompl import geometric as og

        space = ob.RealVectorStateSpace(6)
        bounds = ob.RealVectorBounds(6)
        for j in range(6):
            bounds.setLow(j, -float(model.JOINT_LIMITS[j]))
            bounds.setHigh(j, float(model.JOINT_LIMITS[j]))
        space.setBounds(bounds)
        ss = og.SimpleSetup(space)
        checker = self.checker
        ss.setStateValidityChecker(lambda s: checker.valid([s[j] for j in range(6)]))
        si = ss.getSpaceInformation()
        si.setStateValidityCheckingResolution(self.resolution / space.getMaximumExtent())
        start, end = space.allocState(), space.allocState()
        for j in range(6):
            start[j], end[j] = float(q0[j]), float(goal[j])
        ss.setStartAndGoalStates(start, end)
        planner = og.RRTstar(si)
        # Tuned for an expensive Python validity checker (about 20 000 checks/s): OMPL's
        # defaults (range = 20 % of the 24 rad extent, k-nearest rewiring of ~300 neighbours)
        # spent the whole budget on long-motion checks and found no path for 7 of 7 hard
        # start/goal pairs in 0.5 s; with these settings all 7 were solved in 0.5 s.
        planner.setRange(self.max_motion)
        planner.setKNearest(False)
        planner.setRewireFactor(0.3)
        planner.setGoalBias(0.1)
        ss.setPlanner(planner)
        ss.solve(self.planning_time)
        path = None
        if ss.haveExactSolutionPath():
            p = ss.getSolutionPath()
            path = np.array([[p.getState(i)[j] for j in range(6)] for i in range(p.getStateCount())])
        # Release every OMPL object now, so nothing is left for nanobind to report at exit.
        del ss, si, space, bounds, start, end, planner
        gc.collect()
        return path

    # ---------------------------------------------------------------------------------------
    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        self._plan_episode(env_index, info, replans=0, spent=0.0)

    def _plan_episode(self, env_index: int, info: Mapping[str, Any], replans: int, spent: float) -> None:
        """(Re-)plan env ``env_index`` from its measured joint angles to the observed target.
        A re-plan that finds no plan (no collision-free IK solution, an error) keeps the plan the
        env had, so the arm does not stop half-way; ``status["replan_failures"]`` counts those."""
        q0 = np.asarray(info["joint_angles"], dtype=float)
        kept = (self.refs[env_index], self.goals[env_index], self.steps[env_index], self.status[env_index])
        self.steps[env_index] = 0
        self.planned_for[env_index] = _observed_target(info, self.replan_frame)
        try:
            goal, path, status, seconds = self.plan_to_target(info, q0)
        except Exception as e:  # never raise inside a rollout: hold still and report
            goal, path, status, seconds = None, None, "error", 0.0
            self.status[env_index] = {"status": status, "planning_time": spent, "error": repr(e)}
        else:
            self.status[env_index] = {"status": status, "planning_time": spent + seconds}
        failures = kept[3].get("replan_failures", 0) if replans else 0
        if replans and path is None and kept[0] is not None:
            self.refs[env_index], self.goals[env_index], self.steps[env_index] = kept[:3]
            self.status[env_index] = {**kept[3], "planning_time": spent + seconds, "replans": replans,
                                      "replan_failures": failures + 1}
            return
        self.status[env_index]["replans"] = replans
        if replans:
            self.status[env_index]["replan_failures"] = failures
        self.goals[env_index] = goal
        self.refs[env_index] = None if path is None else time_parameterise(path, self.horizon)

    def _target_moved(self, i: int, info: Mapping[str, Any]) -> bool:
        pos, quat = _observed_target(info, self.replan_frame)
        pos0, quat0 = self.planned_for[i]
        turned = 2.0 * np.arccos(min(1.0, abs(float(np.dot(quat, quat0)))))
        return bool(np.linalg.norm(pos - pos0) > self.replan_pos_tol or turned > self.replan_ori_tol)

    def set_state(self, state: Mapping[str, Any]) -> None:
        """As the base class; a state saved before re-planning existed (no ``planned_for``)
        resumes its episodes without re-planning them."""
        if "planned_for" not in state and "refs" in state:
            state = {**state, "planned_for": [None] * len(state.get("status", []))}
        super().set_state(state)

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        out = np.zeros((self.n_envs, 6))
        for i, info in enumerate(infos):
            if self.planned_for[i] is not None and self._target_moved(i, info):
                st = self.status[i]
                self._plan_episode(i, info, replans=st.get("replans", 0) + 1, spent=st.get("planning_time", 0.0))
            ref = self.refs[i]
            if ref is None:
                continue  # no IK: hold still
            k = min(self.steps[i] + 1, len(ref) - 1)
            q = np.asarray(info["joint_angles"], dtype=float)
            out[i] = np.clip((ref[k] - q) / CONTROL_DT, -VMAX, VMAX) / VMAX
            self.steps[i] += 1
        return {"manipulator": out}

    def close(self) -> None:
        self.checker.close()
