"""``SpaceManipulator-v0``: a UR5 on a free-floating 100 kg bus, one observation and one action
per agent (paper, sections 2.2 and 3.2).

Frames and conventions
----------------------
* Inertial frame I: the bus frame at reset (the bus starts at rest at the origin, identity
  attitude). Target poses are fixed in I. All positions in the observations are relative to
  the arm mount point at reset (the centre of the target workspace), in I axes.
* End effector: the UR5 flange (``tool0``).
* CPR (9-D) = position (3) + the first two columns of the rotation matrix (6), the continuous
  pose representation of the predecessor method; CRR = the rotation part alone.
* Orientation error e_ori = angle of R_ee^T R_target in [0, pi]; bus attitude error e_att = angle of
  the bus rotation from its initial attitude; bus Euler angles are Z-Y-X (roll, pitch, yaw).
* Joint angles are observed unwrapped, as the joints hold them (within their ranges
  +-2pi, +-2pi, +-2pi, +-pi, +-pi, +-pi), so a policy can see how close a joint is to its stop;
  joint velocities are the measured ones.

Observation ``Dict``:
* ``manipulator`` (41): CPR_ee (9), CPR_target (9), CPR_err (9: target - ee position, rot6 of
  R_ee^T R_target), e_pos, e_ori, q (6), q_dot (6).
* ``base`` (15): CRR_bus (6), q_1:3, q_dot_1:3, bus torque delivered in the previous step (N m).

Action ``Dict`` in [-1, 1]: ``manipulator`` (6) scaled to +-2 rad/s joint velocities, ``base``
(3) scaled to +-0.1 N m bus torques in the bus frame. Values outside [-1, 1] are rejected, not
clipped. A joint at its stop cannot be driven further: the command is limited so that the joint
ends the step at its limit (reported in ``info["joint_limited"]``).

The scalar reward is r_m + r_b; ``info["rewards"]`` holds both and ``info["reward_terms"]`` their
terms. Episodes are truncated after ``episode_steps`` (default 50) and never terminate early.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional, Tuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import model, task
from .kinematics import equivalent_configurations, inverse_kinematics, matrix_to_quat, quat_to_matrix, rot6
from .robot import DEFAULT_PHYSICS_DT, SpaceRobotSim
from .scenario import EpisodeScenario, Scenario

AGENTS = ("manipulator", "base")
ACTION_DIMS = {"manipulator": 6, "base": 3}
OBS_DIMS = {"manipulator": 41, "base": 15}
RESET_OPTIONS = ("target_pos", "target_quat", "joint_angles")
CONTROL_DT = 0.1  # s (paper, section 4.1)


class SpaceManipulatorEnv(gym.Env):
    """Coordinated manipulation planning of a spacecraft–manipulator system.

    :param render_mode: ``None`` or ``"rgb_array"`` (PyBullet's software renderer, headless)
    :param episode_steps: steps per episode (50 for training, the paper shows 100 for evaluation)
    :param physics_dt: physics substep in seconds (default 1 ms; see ``robot.DEFAULT_PHYSICS_DT``)
    :param actuation: ``"kinematic"`` (commanded joint velocities are realised) or ``"ur5"``
        (velocity motors limited to the UR5's joint torques)
    :param workspace: (inner, outer) radius in metres of the hollow upper hemisphere of targets
        around the arm mount
    :param initial_joint_angles: arm configuration at reset (default ``model.HOME_JOINT_ANGLES``)
    :param reward_config: reward coefficients (default: the paper's Appendix C)
    :param max_target_tries: targets drawn per reset before giving up on a reachable one
    :param render_size: (width, height) of rendered frames
    :param scenario_kwargs: robustness scenarios, see :class:`~envs.space_manipulator.scenario.Scenario`
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        render_mode: Optional[str] = None,
        episode_steps: int = 50,
        physics_dt: float = DEFAULT_PHYSICS_DT,
        actuation: str = "kinematic",
        workspace: Tuple[float, float] = (0.25, 0.65),
        initial_joint_angles: Optional[np.ndarray] = None,
        reward_config: Optional[task.RewardConfig] = None,
        max_target_tries: int = 200,
        render_size: Tuple[int, int] = (320, 240),
        **scenario_kwargs: Any,
    ):
        unknown = sorted(set(scenario_kwargs) - set(Scenario.keywords()))
        if unknown:
            raise ValueError(
                f"unknown keyword(s) {unknown} for SpaceManipulatorEnv; scenario keywords are {list(Scenario.keywords())}"
            )
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if isinstance(episode_steps, bool) or not isinstance(episode_steps, (int, np.integer)) or episode_steps < 1:
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps!r}")
        if not (len(workspace) == 2 and 0 <= workspace[0] < workspace[1]):
            raise ValueError(f"workspace must be (inner, outer) radii with 0 <= inner < outer, got {workspace!r}")
        self.scenario = Scenario(**scenario_kwargs)
        self.render_mode = render_mode
        self.episode_steps = int(episode_steps)
        self.workspace = (float(workspace[0]), float(workspace[1]))
        self.reward_config = reward_config or task.DEFAULT_REWARD
        self.max_target_tries = int(max_target_tries)
        self.render_size = tuple(render_size)
        q0 = model.HOME_JOINT_ANGLES if initial_joint_angles is None else initial_joint_angles
        self.initial_joint_angles = self._check_joint_angles(q0, "initial_joint_angles")

        self.sim = SpaceRobotSim(physics_dt=physics_dt, control_dt=CONTROL_DT, actuation=actuation)
        self.observation_space = spaces.Dict(
            {k: spaces.Box(-np.inf, np.inf, (OBS_DIMS[k],), np.float32) for k in AGENTS}
        )
        self.action_space = spaces.Dict({k: spaces.Box(-1.0, 1.0, (ACTION_DIMS[k],), np.float32) for k in AGENTS})
        self.origin = np.array(model.MOUNT_POS)  # arm mount at reset, in the inertial frame
        self._marker = None
        self._ep: Optional[EpisodeScenario] = None

    # =========================================================================================
    # reset
    # =========================================================================================
    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {unknown}; accepted options are {list(RESET_OPTIONS)}")
        if ("target_pos" in options) != ("target_quat" in options):
            raise ValueError("reset options 'target_pos' and 'target_quat' must be given together")
        q0 = self.initial_joint_angles
        if "joint_angles" in options:
            q0 = self._check_joint_angles(options["joint_angles"], "options['joint_angles']")

        rng = self.np_random
        self._ep = EpisodeScenario(self.scenario, rng, CONTROL_DT, self.sim.n_substeps)
        self.sim.set_bus_mass_scale(1.0 + self.scenario.base_mass_variation)
        self.sim.reset(q0)
        if self.sim.in_collision_at(q0):
            raise ValueError(f"the initial joint angles {np.round(q0, 4).tolist()} put the arm in collision")

        if "target_pos" in options:
            pos = self._check_vector(options["target_pos"], 3, "options['target_pos']")
            quat = self._check_vector(options["target_quat"], 4, "options['target_quat']")
            if abs(np.linalg.norm(quat) - 1.0) > 1e-3:
                raise ValueError(f"options['target_quat'] must be a unit quaternion (x, y, z, w), got {quat.tolist()}")
            rot = quat_to_matrix(quat)
            goal = self._reachable(pos, rot, q0)
        else:
            for _ in range(self.max_target_tries):
                pos, rot = task.sample_target(rng, self.origin, *self.workspace)
                goal = self._reachable(pos, rot, q0)
                if goal is not None:
                    break
            else:
                raise RuntimeError(f"no reachable target found in {self.max_target_tries} draws")
        self._target_pos0, self._target_rot0 = pos, rot
        self._goal_joint_angles = goal

        self._t = 0
        self._qdot_cmd = np.zeros(6)
        self._action = {k: np.zeros(ACTION_DIMS[k]) for k in AGENTS}
        self._bus_torque = np.zeros(3)
        self._success_run = 0
        self._history: Dict[str, List[float]] = {"e_pos": [], "e_ori": [], "e_att": [], "collision": []}
        state = self._read_state()
        self._prev = state
        self._obs = self._observe(state)
        if self.render_mode == "rgb_array":
            if self._marker is None:
                self._marker = self.sim.add_marker(pos, rot)
            self.sim.move_marker(self._marker, pos)
        info = self._info(state, collision=[], joint_limited=np.zeros(6, bool), joint_torques=np.zeros(6))
        return self._copy_obs(self._obs), info

    def _reachable(self, pos: np.ndarray, rot: np.ndarray, q0: np.ndarray) -> Optional[np.ndarray]:
        """Nearest collision-free fixed-base IK solution of a target pose (inertial frame), or None.

        At reset the bus frame is the inertial frame, so the arm base frame is the inertial
        frame shifted by the mount offset.
        """
        sols = inverse_kinematics(pos - self.origin, rot, self.np_random, seeds=q0[None])
        cands = [c for s in sols for c in equivalent_configurations(s)]
        # Nearest by the largest joint displacement (which sets the reach time at 2 rad/s).
        for c in sorted(cands, key=lambda c: np.abs(c - q0).max()):
            if not self.sim.in_collision_at(c):
                return c
        return None

    # =========================================================================================
    # step
    # =========================================================================================
    def step(self, action: Mapping[str, np.ndarray]):
        if self._ep is None:
            raise RuntimeError("call reset() before step()")
        if self._t >= self.episode_steps:
            raise RuntimeError("the episode is over (truncated); call reset()")
        action = self._check_action(action)
        ep, t = self._ep, self._t
        if ep.repeat_action(t):
            action = self._action
        self._action = action

        # Physical scaling (section 3.2.2), faults, joint stops.
        qdot = ep.joint_velocities(model.JOINT_VELOCITY_LIMIT * action["manipulator"])
        q, _ = self.sim.joint_state()
        lo = (-model.JOINT_LIMITS - q) / CONTROL_DT
        hi = (model.JOINT_LIMITS - q) / CONTROL_DT
        limited = (qdot < lo) | (qdot > hi)
        qdot = np.clip(qdot, lo, hi)
        bus_rot = quat_to_matrix(self._prev["bus_quat"])
        omega_body = bus_rot.T @ self._prev["bus_ang_vel"]
        torques, delivered = ep.bus_torques(t, model.BUS_TORQUE_LIMIT * action["base"], omega_body)
        joint_torques = self.sim.step(qdot, torques)

        self._t += 1
        prev_qdot_cmd, self._qdot_cmd = self._qdot_cmd, qdot
        self._bus_torque = delivered
        state = self._read_state()
        collision = self.sim.contacts()

        cfg = self.reward_config
        terms_m = task.manipulator_reward_terms(
            state["e_pos"], state["e_ori"], self._prev["e_ori"], qdot, prev_qdot_cmd, cfg
        )
        terms_b = task.base_reward_terms(state["e_att"], self._prev["e_att"], state["euler"], self._prev["euler"], cfg)
        r_m, r_b = float(sum(terms_m.values())), float(sum(terms_b.values()))
        ok = bool(task.within_thresholds(state["e_pos"], state["e_ori"], state["e_att"], cfg))
        self._success_run = self._success_run + 1 if ok else 0
        for k in ("e_pos", "e_ori", "e_att"):
            self._history[k].append(float(state[k]))
        self._history["collision"].append(bool(collision))
        self._prev = state

        if not ep.repeat_observation(t):
            self._obs = self._observe(state)
        truncated = self._t >= self.episode_steps
        info = self._info(state, collision=collision, joint_limited=limited, joint_torques=joint_torques)
        info["rewards"] = {"manipulator": r_m, "base": r_b}
        info["reward_terms"] = {
            "manipulator": {k: float(v) for k, v in terms_m.items()},
            "base": {k: float(v) for k, v in terms_b.items()},
        }
        if truncated:
            h = self._history
            info["episode_metrics"] = task.episode_metrics(h["e_pos"], h["e_ori"], h["e_att"], h["collision"], cfg)
        return self._copy_obs(self._obs), r_m + r_b, False, truncated, info

    # =========================================================================================
    # state, observation, info
    # =========================================================================================
    def _read_state(self) -> Dict[str, Any]:
        q, qdot = self.sim.joint_state()
        bus_pos, bus_quat, _, bus_ang_vel = self.sim.bus_state()
        ee_pos, ee_rot = self.sim.flange_pose()
        target_rot = self._ep.target_rotation(self._t, self._target_rot0)
        e_pos, e_ori = task.pose_errors(ee_pos, ee_rot, self._target_pos0, target_rot)
        bus_rot = quat_to_matrix(bus_quat)
        e_att, euler = task.attitude_error(bus_rot)
        return {
            "q": q,
            "qdot": qdot,
            "bus_pos": bus_pos,
            "bus_quat": bus_quat,
            "bus_rot": bus_rot,
            "bus_ang_vel": bus_ang_vel,
            "ee_pos": ee_pos,
            "ee_rot": ee_rot,
            "target_pos": self._target_pos0,
            "target_rot": target_rot,
            "e_pos": float(e_pos),
            "e_ori": float(e_ori),
            "e_att": float(e_att),
            "euler": euler,
        }

    def _observe(self, s: Dict[str, Any]) -> Dict[str, np.ndarray]:
        tpos, trot = self._ep.perceived_target(self._t, s["target_pos"], s["target_rot"])
        e_pos, e_ori = task.pose_errors(s["ee_pos"], s["ee_rot"], tpos, trot)
        manip = np.concatenate(
            [
                s["ee_pos"] - self.origin,
                rot6(s["ee_rot"]),
                tpos - self.origin,
                rot6(trot),
                tpos - s["ee_pos"],
                rot6(s["ee_rot"].T @ trot),
                [e_pos, e_ori],
                s["q"],
                s["qdot"],
            ]
        )
        base = np.concatenate([rot6(s["bus_rot"]), s["q"][:3], s["qdot"][:3], self._bus_torque])
        return {"manipulator": manip.astype(np.float32), "base": base.astype(np.float32)}

    def _info(self, s, collision, joint_limited, joint_torques) -> Dict[str, Any]:
        bus_rot = s["bus_rot"]
        rel = bus_rot.T @ (s["target_pos"] - s["bus_pos"])
        return {
            "step": self._t,
            "e_pos": s["e_pos"],
            "e_ori": s["e_ori"],
            "e_att": s["e_att"],
            "is_success": self._success_run >= task.SUCCESS_HOLD_STEPS,
            "collision": bool(collision),
            "collision_pairs": list(collision),
            "joint_angles": s["q"].copy(),
            "joint_velocities": s["qdot"].copy(),
            "joint_velocity_command": self._qdot_cmd.copy(),
            "joint_limited": np.asarray(joint_limited, bool),
            "joint_torques": np.asarray(joint_torques, float),
            "bus_torque": self._bus_torque.copy(),
            "base_pos": s["bus_pos"].copy(),
            "base_quat": s["bus_quat"].copy(),
            "base_euler": s["euler"].copy(),
            "base_ang_vel": s["bus_ang_vel"].copy(),
            "ee_pos": s["ee_pos"].copy(),
            "ee_quat": matrix_to_quat(s["ee_rot"]),
            "target_pos": s["target_pos"].copy(),
            "target_quat": matrix_to_quat(s["target_rot"]),
            "target_pos_base": rel,
            "target_quat_base": matrix_to_quat(bus_rot.T @ s["target_rot"]),
            "goal_joint_angles": None if self._goal_joint_angles is None else self._goal_joint_angles.copy(),
            "wheel_momentum": self._ep.wheel_momentum.copy(),
        }

    # =========================================================================================
    # rendering and helpers
    # =========================================================================================
    def render(self) -> Optional[np.ndarray]:
        if self.render_mode != "rgb_array":
            return None
        return self.sim.render(*self.render_size)

    def close(self) -> None:
        self.sim.close()

    @staticmethod
    def compute_manipulator_reward(*args, **kwargs):
        """See :func:`envs.space_manipulator.task.compute_manipulator_reward` (for relabelling)."""
        return task.compute_manipulator_reward(*args, **kwargs)

    @staticmethod
    def _copy_obs(obs: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        return {k: v.copy() for k, v in obs.items()}

    @staticmethod
    def _check_vector(value, n: int, name: str) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name} must be an array of {n} finite numbers, got {value!r}") from None
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} must be an array of {n} finite numbers, got {value!r}")
        return arr

    def _check_joint_angles(self, value, name: str) -> np.ndarray:
        q = self._check_vector(value, 6, name)
        if np.any(np.abs(q) > model.JOINT_LIMITS):
            raise ValueError(f"{name} must lie within the joint ranges +-{np.round(model.JOINT_LIMITS, 4).tolist()} rad, got {q.tolist()}")
        return q

    def _check_action(self, action) -> Dict[str, np.ndarray]:
        if not isinstance(action, Mapping) or set(action) != set(AGENTS):
            got = sorted(action) if isinstance(action, Mapping) else type(action).__name__
            raise ValueError(f"action must be a dict with keys {list(AGENTS)} (one entry per agent), got {got}")
        out = {}
        for k in AGENTS:
            try:
                a = np.asarray(action[k], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"action['{k}'] must be an array of {ACTION_DIMS[k]} numbers in [-1, 1]") from None
            if a.shape != (ACTION_DIMS[k],):
                raise ValueError(f"action['{k}'] must have shape ({ACTION_DIMS[k]},), got {a.shape}")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"action['{k}'] must be finite, got {a.tolist()}")
            if np.any(np.abs(a) > 1.0 + 1e-6):
                raise ValueError(f"action['{k}'] must lie in [-1, 1] (normalised units), got {a.tolist()}")
            out[k] = np.clip(a, -1.0, 1.0)  # only float round-off beyond +-1 reaches here
        return out
