"""Hindsight relabelling of manipulator episodes (paper, Appendix A: "HER epochs").

An episode whose final end-effector pose lies in the target-sampling workspace is replayed
with that pose as its goal: every manipulator observation is rebuilt for the new target and
every manipulator reward recomputed with the task's own reward function
(:func:`task.manipulator_reward_terms`). The dynamics do not depend on the target, so the
replayed episode is exactly the one the env would have produced had it drawn that target
(``tests/test_relabel.py`` checks this against the env itself).

The relabeller works on what a learner records anyway: the agent's raw observations
``o_0 .. o_T`` (``o_T`` the terminal observation) and, per step, the executed joint-velocity
command ``info["joint_velocity_command"]`` (the smoothness term needs the command, which the
measured joint velocities in the observation match only up to the joint stops).

Manipulator observation layout (41 values, ``layout.MANIPULATOR``), positions
relative to the arm mount at reset, rotations in the continuous 6-D form (first two columns):
``[0:3]`` flange position, ``[3:9]`` flange rotation, ``[9:12]`` target position, ``[12:18]``
target rotation, ``[18:21]`` target − flange, ``[21:27]`` R_ee^T R_target, ``[27]`` e_pos,
``[28]`` e_ori, ``[29:35]`` q, ``[35:41]`` q̇; with ``goal_joint_obs=True`` (beyond the paper)
``[41:47]`` q_goal − q, q_goal the target's nearest collision-free fixed-base IK solution at reset
(nearest to the initial joint angles by the largest joint displacement, the env's own rule),
solved here for the new goal with the collision geometry of the momentum backend (the training
physics; the PyBullet env checks candidates with PyBullet, which can differ at the boundary). A
new goal without a collision-free solution is not replayed: the env would never have drawn it.
Scenario effects on the *observation* (perception noise, delays) are not replayed: relabelling
assumes the default scenario, as in training.
"""

from __future__ import annotations

from typing import Mapping, Optional, Tuple

import numpy as np

from . import collision, task
from .kinematics import analytic_ik, euler_zyx_matrix, ik_candidates, rot6, rotation_angle, rotation_log
from .layout import MANIPULATOR, manipulator_layout
from .momentum import check_goal_choice, pick_goal

# positions in the manipulator's observation, from its one layout (``layout.MANIPULATOR``)
SLICES = {k: MANIPULATOR.slices[k] for k in ("ee_pos", "ee_rot6", "target_pos", "target_rot6", "delta_pos", "delta_rot6",
                                            "e_pos", "e_ori")}
OBS_DIM = MANIPULATOR.dim
GOAL_JOINTS = manipulator_layout(goal_joint_obs=True).slices["goal_joints"]  # q_goal - q, with goal_joint_obs=True
Q = MANIPULATOR.slices["q"]


def rotation_from_rot6(x: np.ndarray) -> np.ndarray:
    """Rotation matrices from the 6-D form (Gram–Schmidt on the two columns, third by cross product)."""
    x = np.asarray(x, dtype=float)
    a, b = x[..., 0:3], x[..., 3:6]
    c1 = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(c1 * b, axis=-1, keepdims=True) * c1
    c2 = b / np.linalg.norm(b, axis=-1, keepdims=True)
    c3 = np.cross(c1, c2)
    return np.stack([c1, c2, c3], axis=-1)


class HindsightRelabeller:
    """Relabels manipulator episodes with their achieved final pose (see module docstring).

    :param reward_config: the env's reward coefficients
    :param workspace: (inner, outer) radius of the target hemisphere shell around the arm mount
    :param goal_joint_obs: the observations hold the goal configuration's offset (47 entries, see
        the module docstring), rebuilt for the new goal
    :param bus_obs: the observations hold the bus state (``layout.BUS_STATE``), which does not
        depend on the goal and is kept as recorded
    :param coupling_obs: the observations end with the coupling term (``layout.COUPLING``), which
        does not depend on the goal either: kept as recorded

    With ``reward_config.k_forecast`` or ``forecast_obs`` (the observations end with the
    attitude forecast, ``layout.FORECAST``) the attitude forecast is rebuilt for the new goal's
    configuration from the recorded joint angles and bus attitude (its Z-Y-X Euler angles in the
    observation, so ``bus_obs`` must be on); a goal without a collision-free solution forecasts
    the present attitude error, as in the env. With ``forecast_grad_obs`` its slope along each
    joint (``layout.FORECAST_GRADIENT``) is rebuilt from the same, 0 where the goal has none.
    """

    agent = "manipulator"

    def __init__(self, reward_config: task.RewardConfig = task.DEFAULT_REWARD, workspace: Tuple[float, float] = (0.25, 0.65),
                 goal_joint_obs: bool = False, bus_obs: bool = False, goal_choice: str = "nearest", coupling_obs: bool = False,
                 forecast_obs: bool = False, forecast_grad_obs: bool = False):
        if not isinstance(goal_joint_obs, bool):
            raise ValueError(f"goal_joint_obs must be True or False, got {goal_joint_obs!r}")
        self.reward_config = reward_config
        self.workspace = (float(workspace[0]), float(workspace[1]))
        self.goal_joint_obs = goal_joint_obs
        if not isinstance(bus_obs, bool):
            raise ValueError(f"bus_obs must be True or False, got {bus_obs!r}")
        self.bus_obs = bus_obs  # the bus state does not depend on the goal: kept as recorded
        if not isinstance(coupling_obs, bool):
            raise ValueError(f"coupling_obs must be True or False, got {coupling_obs!r}")
        self.coupling_obs = coupling_obs  # a function of q only: kept as recorded
        self.goal_choice = check_goal_choice(goal_choice)  # the env's rule for the goal configuration
        if not isinstance(forecast_obs, bool):
            raise ValueError(f"forecast_obs must be True or False, got {forecast_obs!r}")
        self.forecast_obs = forecast_obs
        if not isinstance(forecast_grad_obs, bool):
            raise ValueError(f"forecast_grad_obs must be True or False, got {forecast_grad_obs!r}")
        self.forecast_grad_obs = forecast_grad_obs
        layout = manipulator_layout(goal_joint_obs, bus_obs, coupling_obs, forecast_obs, forecast_grad_obs)
        self.obs_dim = layout.dim
        for what, on in (("reward_config.k_forecast shapes the arm's reward with", reward_config.k_forecast),
                         ("forecast_obs observes", forecast_obs)):
            if on and not bus_obs:
                raise ValueError(f"{what} the attitude forecast, which the relabeller rebuilds from the bus attitude in the "
                                 "observation: relabelling it needs bus_obs=True")
        self.bus_euler = layout.slices["bus_euler"] if bus_obs else None
        self.forecast_slice = layout.slices["attitude_forecast"] if forecast_obs else None
        self.gradient_slice = layout.slices["forecast_gradient"] if forecast_grad_obs else None
        self.forecast = bool(reward_config.k_forecast) or forecast_obs
        # the collision flags and the stops' cuts too when the reward has those terms (they do not
        # depend on the goal)
        self.info_keys = (("joint_velocity_command",) + (("collision",) if reward_config.k_collision else ())
                          + (("joint_stop_cut",) if reward_config.k_joint_stop else ())
                          + (("e_att",) if reward_config.k_arm_attitude or reward_config.k_team else ()))

    def in_workspace(self, pos_rel: np.ndarray) -> bool:
        """Whether a position relative to the mount lies in the upper hemisphere shell targets are drawn from."""
        r = float(np.linalg.norm(pos_rel))
        return self.workspace[0] <= r <= self.workspace[1] and float(pos_rel[2]) >= 0.0

    def goal_configuration(self, pos_rel: np.ndarray, rot: np.ndarray, q0: np.ndarray) -> Optional[np.ndarray]:
        """The goal configuration of a flange pose relative to the mount by the env's rule at
        reset (``goal_choice``: the nearest collision-free fixed-base IK solution, or the one
        whose straight path from ``q0`` turns the bus least), or None."""
        q, ok = analytic_ik(np.asarray(pos_rel, float)[None], np.asarray(rot, float)[None])
        cands = ik_candidates(q[0], ok[0], q0)
        if not cands:
            return None
        free = ~collision.in_collision(np.stack(cands))
        return pick_goal(q0, [c for c, f in zip(cands, free) if f], self.goal_choice)

    def relabel(self, obs: np.ndarray, infos: Mapping[str, np.ndarray]) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """Replay one episode with its final flange pose as the goal.

        :param obs: raw manipulator observations ``(T + 1, 41)`` (47 with ``goal_joint_obs``), the last one terminal
        :param infos: ``{"joint_velocity_command": (T, 6)}``, the executed commands per step (and
            ``"collision": (T,)`` when the reward penalises collisions, ``"joint_stop_cut": (T,)``
            when it penalises pushing the joint stops, ``"e_att": (T,)`` when it shares the bus
            attitude error)
        :return: relabelled observations and rewards ``(T,)``, or None when the final pose lies
            outside the workspace or (with ``goal_joint_obs``) has no collision-free IK solution
            (the episode is not replayed)
        """
        obs = np.asarray(obs, dtype=np.float64)
        if obs.ndim != 2 or obs.shape[1] != self.obs_dim or len(obs) < 2:
            raise ValueError(f"obs must have shape (T + 1, {self.obs_dim}) with T >= 1, got {obs.shape}")
        cmd = np.asarray(infos["joint_velocity_command"], dtype=np.float64)
        if cmd.shape != (len(obs) - 1, 6):
            raise ValueError(f"infos['joint_velocity_command'] must have shape ({len(obs) - 1}, 6), got {cmd.shape}")
        goal_pos = obs[-1, SLICES["ee_pos"]]
        if not self.in_workspace(goal_pos):
            return None
        goal_rot = rotation_from_rot6(obs[-1, SLICES["ee_rot6"]])
        if self.goal_joint_obs or self.forecast:
            q_goal = self.goal_configuration(goal_pos, goal_rot, obs[0, Q])
            if q_goal is None and self.goal_joint_obs:
                return None
        ee_pos = obs[:, SLICES["ee_pos"]]
        ee_rot = rotation_from_rot6(obs[:, SLICES["ee_rot6"]])
        e_pos, e_ori = task.pose_errors(ee_pos, ee_rot, goal_pos, goal_rot)
        new = obs.copy()
        new[:, SLICES["target_pos"]] = goal_pos
        new[:, SLICES["target_rot6"]] = rot6(goal_rot)
        new[:, SLICES["delta_pos"]] = goal_pos - ee_pos
        new[:, SLICES["delta_rot6"]] = rot6(np.swapaxes(ee_rot, -1, -2) @ goal_rot)
        new[:, SLICES["e_pos"]] = e_pos[:, None]
        new[:, SLICES["e_ori"]] = e_ori[:, None]
        if self.goal_joint_obs:
            new[:, GOAL_JOINTS] = q_goal - obs[:, Q]
        prev_cmd = np.vstack([np.zeros((1, 6)), cmd[:-1]])  # the command is zero at reset
        collision, cut, e_att = infos.get("collision"), infos.get("joint_stop_cut"), infos.get("e_att")
        e_fc = None
        if self.forecast:  # the forecast for the new goal, from the recorded bus attitude and joints
            goal = np.full((len(obs), 6), np.nan) if q_goal is None else np.tile(q_goal, (len(obs), 1))
            bus_rot = euler_zyx_matrix(obs[:, self.bus_euler])
            rot = task.attitude_forecast_rotation(bus_rot, obs[:, Q], goal)
            e_fc = rotation_angle(rot)
            if self.forecast_obs:
                new[:, self.forecast_slice] = rotation_log(rot)
            if self.forecast_grad_obs:
                new[:, self.gradient_slice] = task.attitude_forecast_gradient(bus_rot, obs[:, Q], goal,
                                                                             segments=task.FORECAST_GRADIENT_SEGMENTS)
        terms = task.manipulator_reward_terms(e_pos[1:], e_ori[1:], e_ori[:-1], cmd, prev_cmd, self.reward_config, collision, cut,
                                              e_att, *((None, None) if not self.reward_config.k_forecast else (e_fc[1:], e_fc[:-1])))
        rewards = sum(terms.values())
        return new.astype(np.float32), np.asarray(rewards, dtype=np.float32)
