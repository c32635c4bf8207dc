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
  R_ee^T R_target), e_pos, e_ori, q (6), q_dot (6); with ``goal_joint_obs=True`` (beyond the
  paper) 47: then q_goal - q (6), q_goal the target's IK solution the env picked at reset (under
  a spinning target or target observation errors: re-solved each step for the perceived target).
* ``base`` (15): CRR_bus (6), q_1:3, q_dot_1:3, bus torque delivered in the previous step (N m).

Action ``Dict`` in [-1, 1]: ``manipulator`` (6) scaled to +-2 rad/s joint velocities, ``base``
(3) scaled to +-0.1 N m bus torques in the bus frame. Values outside [-1, 1] are rejected, not
clipped. A joint at its stop cannot be driven further: the command is limited so that the joint
ends the step at its limit (reported in ``info["joint_limited"]``).

The scalar reward is r_m + r_b; ``info["rewards"]`` holds both and ``info["reward_terms"]`` their
terms. Episodes are truncated after ``episode_steps`` (default 50) and never terminate early.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Tuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import task
from .core import ACTION_DIMS, AGENTS, OBS_DIMS, RESET_OPTIONS, SpaceManipulatorCore, check_action, obs_dims
from .layout import resolve_observation
from .robot import DEFAULT_PHYSICS_DT
from .scenario import Scenario

CONTROL_DT = 0.1  # s (paper, section 4.1)
BACKENDS = ("pybullet", "momentum")

__all__ = ["SpaceManipulatorEnv", "AGENTS", "ACTION_DIMS", "OBS_DIMS", "RESET_OPTIONS", "BACKENDS", "make_backend"]


def make_backend(backend: str, num_envs: int, physics_dt: float, actuation: str):
    """The physics backend by name (``"pybullet"``: reference; ``"momentum"``: batched, fast)."""
    if backend == "pybullet":
        from .robot import PyBulletBackend

        return PyBulletBackend(num_envs, physics_dt=physics_dt, control_dt=CONTROL_DT, actuation=actuation)
    if backend == "momentum":
        from .momentum import MomentumBackend
        from .robot import ACTUATIONS

        if actuation not in ACTUATIONS:
            raise ValueError(f"actuation must be one of {ACTUATIONS}, got {actuation!r}")
        if actuation != "kinematic":
            raise ValueError("the momentum backend models kinematic actuation only; use backend='pybullet' for actuation='ur5'")
        return MomentumBackend(num_envs, control_dt=CONTROL_DT)
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


#: What DualPPO uses for this env where its caller gives nothing (read through the envs'
#: ``metadata["sb3_dacmp"]``, ``sb3_dacmp.dual_ppo.env_interface.env_defaults``): the paper's prior
#: (section 3.3: RRT* in joint space for the arm, the attitude PID for the bus) for TESG, the
#: clearance shield as the filter ``shield=True`` builds (beyond the paper), and the paper's networks
#: (section 4.1: manipulator (256, 256, 128), base (32, 128, 32)). Data only — class paths as
#: strings: nothing of ``sb3_dacmp`` is imported here.
ALGORITHM_DEFAULTS = {
    "expert": {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {}},
    "action_filter": {"class": "sb3_dacmp.shield.ClearanceShield", "kwargs": {}},
    "net_arch": {"manipulator": [256, 256, 128], "base": [32, 128, 32]},
}


def make_spaces(goal_joint_obs: bool = False, bus_obs: bool = False, coupling_obs: bool = False,
                forecast_obs: bool = False, base_forecast_obs: bool = False,
                forecast_grad_obs: bool = False) -> Tuple[spaces.Dict, spaces.Dict]:
    dims = obs_dims(goal_joint_obs, bus_obs, coupling_obs, forecast_obs, base_forecast_obs, forecast_grad_obs)
    obs = spaces.Dict({k: spaces.Box(-np.inf, np.inf, (dims[k],), np.float32) for k in AGENTS})
    act = spaces.Dict({k: spaces.Box(-1.0, 1.0, (ACTION_DIMS[k],), np.float32) for k in AGENTS})
    return obs, act


def check_scenario_kwargs(scenario_kwargs: Dict[str, Any], owner: str) -> Scenario:
    unknown = sorted(set(scenario_kwargs) - set(Scenario.keywords()))
    if unknown:
        raise ValueError(f"unknown keyword(s) {unknown} for {owner}; scenario keywords are {list(Scenario.keywords())}")
    return Scenario(**scenario_kwargs)


class SpaceManipulatorEnv(gym.Env):
    """Coordinated manipulation planning of a spacecraft–manipulator system.

    :param render_mode: ``None`` or ``"rgb_array"`` (PyBullet's software renderer, headless)
    :param episode_steps: steps per episode (50 for training, the paper shows 100 for evaluation)
    :param backend: ``"pybullet"`` (reference: rigid-body dynamics with contacts) or
        ``"momentum"`` (the batched momentum model, kinematic actuation only, no contact forces)
    :param physics_dt: PyBullet physics substep in seconds (default 1 ms; ``robot.DEFAULT_PHYSICS_DT``)
    :param actuation: ``"kinematic"`` (commanded joint velocities are realised) or ``"ur5"``
        (velocity motors limited to the UR5's joint torques; PyBullet only)
    :param workspace: (inner, outer) radius in metres of the hollow upper hemisphere of targets
        around the arm mount
    :param initial_joint_angles: arm configuration at reset (default ``model.HOME_JOINT_ANGLES``)
    :param reward_config: reward coefficients (default: the paper's Appendix C)
    :param max_target_tries: targets drawn per reset before giving up on a reachable one
    :param render_size: (width, height) of rendered frames
    :param observation: what the agents observe beyond the paper's states: None (the paper's 41-D
        and 15-D states), or the names of ``layout.OBSERVATION_GROUPS`` to append, a list or a
        comma-separated string — ``goal_joints``, ``bus``, ``coupling``, ``forecast``,
        ``forecast_gradient`` (the manipulator's) and ``base_forecast`` (the base's); the one
        observation option (``layout.ObservationConfig``), recorded in ``model_options``. The six
        boolean keywords below are its legacy form (each the group named there), still accepted;
        given with ``observation`` they must describe the same observation
    :param goal_joint_obs: beyond the paper, off by default: append q_goal − q (6) to the
        manipulator observation (47 entries), q_goal the target's nearest collision-free
        fixed-base IK solution solved at reset (``info["goal_joint_angles"]``, the prior's goal);
        where the perceived target moves (``target_spin``, target observation errors) it is
        re-solved each step for the perceived target on the nearest solution branch
    :param bus_obs: beyond the paper, off by default: append the bus state (attitude error as
        Z-Y-X Euler angles, bus angular velocity in the bus frame, e_att; 7 entries,
        ``layout.BUS_STATE``) to the manipulator observation, so the arm sees what its path does
        to the bus
    :param goal_choice: beyond the paper: how the goal configuration (``info["goal_joint_angles"]``,
        the ``goal_joint_obs`` offset) is picked among the target's collision-free IK solutions:
        ``"nearest"`` (default: the smallest largest-joint displacement from the start) or
        ``"attitude"`` (the one whose straight joint-space path from the start turns the bus
        least with zero momentum and no torque, ``momentum.straight_path_attitude``, nominal mass)
        or ``"attitude:T"`` (the nearest unless its straight path turns the bus by T rad or more,
        then the least-turning; ``momentum.goal_rule``) or ``"attitude:T:R"`` (the same among the
        solutions no joint of which is farther than R rad from the start, where any is: a far
        least-turning solution is one the arm cannot walk to in time)
    :param target_pool: beyond the paper, off by default: draw each episode's target uniformly from
        a fixed set instead of the workspace — a path to an ``.npz`` file (a plan pool of
        :mod:`sb3_dacmp.experts.plan_pool`, or any file with arrays ``target_pos`` (P, 3) and
        ``target_quat`` (P, 4), x-y-z-w) or a mapping of those arrays; every target is checked
        against the workspace. One draw from the episode's generator picks it, so a seed gives the
        same targets. Used to guide training with a teacher whose plans are computed once per
        pool target (``TrajOptExpert(plan_pool=...)``)
    :param target_pool_episodes: with a pool, only each env's first this many episodes draw from
        it (None: all); later ones sample the workspace as usual. Reset options
        ``target_pos``/``target_quat`` take precedence over the pool
    :param coupling_obs: beyond the paper, off by default: append what each joint's motion does to
        the bus at the present configuration, the coupling term -I⁻¹H of the momentum model (3×6,
        row-major, 18 entries, ``layout.COUPLING``; nominal bus mass): with zero momentum the bus
        angular velocity is this matrix times q̇, so the arm sees which of its motions turn it
    :param forecast_obs: beyond the paper, off by default: append the attitude forecast
        (``layout.FORECAST``, 3 entries), the rotation vector of the bus attitude error a straight
        joint path from the present configuration to the goal configuration would leave with no
        bus torque (``task.attitude_forecast_rotation``) — what the arm's path still has to take back
    :param base_forecast_obs: beyond the paper, off by default: append the same forecast to the
        base agent's observation (3 entries after the paper's 15), so the bus torque can work
        against the attitude error the arm's motion is about to make rather than the one it made
    :param forecast_grad_obs: beyond the paper, off by default (needs ``goal_joint_obs`` and
        ``forecast_obs``): append the forecast's slope along each joint (``layout.FORECAST_GRADIENT``,
        6 entries, ``task.attitude_forecast_gradient``), the direction in which a bend of the path
        lowers the attitude error the bus will be left with
    :param scenario_kwargs: robustness scenarios, see :class:`~envs.space_manipulator.scenario.Scenario`
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10, "sb3_dacmp": ALGORITHM_DEFAULTS}

    def __init__(
        self,
        render_mode: Optional[str] = None,
        episode_steps: int = 50,
        backend: str = "pybullet",
        physics_dt: float = DEFAULT_PHYSICS_DT,
        actuation: str = "kinematic",
        workspace: Tuple[float, float] = (0.25, 0.65),
        initial_joint_angles: Optional[np.ndarray] = None,
        reward_config: Optional[task.RewardConfig] = None,
        max_target_tries: int = 200,
        render_size: Tuple[int, int] = (320, 240),
        goal_joint_obs: bool = False,
        bus_obs: bool = False,
        goal_choice: str = "nearest",
        target_pool=None,
        target_pool_episodes: Optional[int] = None,
        coupling_obs: bool = False,
        forecast_obs: bool = False,
        base_forecast_obs: bool = False,
        forecast_grad_obs: bool = False,
        observation=None,
        **scenario_kwargs: Any,
    ):
        scenario = check_scenario_kwargs(scenario_kwargs, "SpaceManipulatorEnv")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.render_size = tuple(render_size)
        self.backend_name = backend
        self._backend = make_backend(backend, 1, physics_dt, actuation)
        obs = resolve_observation(observation, goal_joint_obs=goal_joint_obs, bus_obs=bus_obs, coupling_obs=coupling_obs,
                                  forecast_obs=forecast_obs, base_forecast_obs=base_forecast_obs,
                                  forecast_grad_obs=forecast_grad_obs).flags()
        goal_joint_obs, bus_obs, coupling_obs = obs["goal_joint_obs"], obs["bus_obs"], obs["coupling_obs"]
        forecast_obs, base_forecast_obs, forecast_grad_obs = obs["forecast_obs"], obs["base_forecast_obs"], obs["forecast_grad_obs"]
        self.core = SpaceManipulatorCore(
            self._backend, episode_steps, workspace, initial_joint_angles, reward_config, max_target_tries, scenario,
            goal_joint_obs, bus_obs, goal_choice, target_pool, target_pool_episodes, coupling_obs, forecast_obs,
            base_forecast_obs, forecast_grad_obs,
        )
        self.observation_space, self.action_space = make_spaces(goal_joint_obs, bus_obs, coupling_obs, forecast_obs, base_forecast_obs,
                                                                forecast_grad_obs)
        self._marker = None
        self._render_sim = None  # the PyBullet sim that draws the state (its own one for other backends)

    @property
    def model_options(self) -> dict:
        """What a model trained here depends on beyond its spaces (``SpaceManipulatorCore.model_options``)."""
        return self.core.model_options()

    # Convenient views of the core.
    @property
    def sim(self):
        """The PyBullet simulation (``backend="pybullet"`` only)."""
        return self._backend.sims[0]

    @property
    def origin(self) -> np.ndarray:
        return self.core.origin

    @property
    def scenario(self) -> Scenario:
        return self.core.scenario

    @property
    def episode_steps(self) -> int:
        return self.core.episode_steps

    @staticmethod
    def aggregate_metrics(episodes):
        """The paper's metrics over episodes' ``info["episode_metrics"]`` records
        (``task.aggregate_metrics``): what DualPPO reports as its rollouts' ``rollout/<metric>``."""
        return task.aggregate_metrics(episodes)

    @property
    def relabeller(self):
        """Hindsight relabeller for this env's manipulator episodes (``relabel.HindsightRelabeller``)."""
        return self.core.make_relabeller()

    def set_episode_seeds(self, seed: Optional[int], first: int = 0, stride: int = 1) -> None:
        """Seed the episodes one by one from now on: the next reset starts episode ``first`` of
        ``seed``, the one after episode ``first + stride``, ...; episode k's target and draws depend
        only on ``(seed, k)``, so any split of episodes over envs runs the same episodes
        (``sb3_dacmp.evaluate --episode-scheme index``). ``seed=None``: back to Gymnasium's scheme
        (one generator for all the env's episodes, set by ``reset(seed=...)``)."""
        self.core.set_episode_seeds(0, seed, first, stride)

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None):
        super().reset(seed=seed)
        self.core.reset_env(0, self.np_random, options)
        self.core.refresh(np.array([0]))
        if self.render_mode == "rgb_array":
            sim = self._renderer()
            pos = self.core.target_pos0[0]
            if self._marker is None:
                self._marker = sim.add_marker(pos, self.core.target_rot0[0])
            sim.move_marker(self._marker, pos)
        return self.core.observation(0), self.core.infos()[0].copy()  # a plain dict, as Gymnasium asks

    def _renderer(self):
        if self._render_sim is None:
            if self.backend_name == "pybullet":
                self._render_sim = self.sim
            else:  # another backend: a PyBullet client used only to draw its state
                from .robot import SpaceRobotSim

                self._render_sim = SpaceRobotSim()
        return self._render_sim

    def step(self, action: Mapping[str, np.ndarray]):
        if not self.core.started[0]:
            raise RuntimeError("call reset() before step()")
        a = check_action(action)
        rewards, truncated, infos = self.core.step({k: v[None] for k, v in a.items()})
        return self.core.observation(0), float(rewards[0]), False, bool(truncated[0]), infos[0].copy()

    def render(self) -> Optional[np.ndarray]:
        if self.render_mode != "rgb_array":
            return None
        sim = self._renderer()
        if self.backend_name != "pybullet":
            s = self.core.state
            sim.set_pose(s["bus_pos"][0], s["bus_quat"][0], s["q"][0])
        return sim.render(*self.render_size)

    def close(self) -> None:
        self._backend.close()
        if self._render_sim is not None and self.backend_name != "pybullet":
            self._render_sim.close()

    @staticmethod
    def compute_manipulator_reward(*args, **kwargs):
        """See :func:`envs.space_manipulator.task.compute_manipulator_reward` (for relabelling)."""
        return task.compute_manipulator_reward(*args, **kwargs)
