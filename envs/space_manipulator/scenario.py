"""Robustness scenarios of the paper's section 4.4: disturbances, faults and uncertainties.

Every scenario is off by default and set by one keyword of the environment (the fields of
:class:`Scenario`). Random parts (spin axis, torque direction, initial wheel momentum signs,
observation-error directions) are drawn once per episode from the environment's generator.

Timing and modelling choices (the paper leaves them open):

* ``target_spin`` (rad/s): the target orientation rotates at this rate about a random axis
  through the target position, fixed in the inertial frame; the position stays.
* ``disturbance_torque`` (N m): an external torque of this magnitude in a random bus-frame
  direction, applied as a pulse from the start of control step ``disturbance_step`` for
  ``disturbance_duration`` seconds (default 0.1 s, one control step: an angular impulse of
  0.1 x magnitude N m s). Why one control step: the paper gives the disturbance as a torque, and
  its simulation applies inputs per control step; and its description ("the base struggles to
  counteract such high-magnitude impulses", decline above 3 N m, ASR about 0.66 at 10 N m) needs
  impulses comparable to the 0.5 N m s that the 0.1 N m bus torque can deliver in a 5 s episode:
  one step of 3 N m is 0.3 N m s, of 10 N m 1 N m s. A 0.01 s pulse (the earlier default) makes
  10 N m a 0.1 N m s impulse, which the bus torque absorbs in one second, so no magnitude in the
  paper's range could degrade anything. Partial substeps get a proportional torque so the impulse
  is exact.
* ``obs_delay`` / ``action_delay`` (probabilities): from the second step on, with this
  probability the agents receive the observation of the preceding step instead of the new one /
  the action the agents sent at the preceding step is executed instead of the new one (the
  paper: values "replaced by their values from the preceding step"). One step stale, never a
  chain: a delayed step gets the preceding step's own value, not a value that was itself
  delayed. The per-step delay draws come from a side stream of the episode's generator
  (``core._side_stream``), so an env with delays runs the same targets as the nominal env of
  the same seed, and a delay sweep compares its points on the same episodes. A delayed
  observation delays info's measurements with it (``core.MEASURED_KEYS``), which is what the
  priors and the other model-based controllers read: evaluated as baselines, they meet the
  same delay as the agents.
* ``arm_efficiency_loss`` / ``base_efficiency_loss`` (fractions): the realised joint velocities
  / bus torques are (1 - loss) times the commanded ones.
* ``wheel_capacity`` (N m s, paper: 3) and ``wheel_saturation`` (fraction): three reaction wheels
  along the bus axes store momentum h; a bus torque tau changes it by -tau dt. ``wheel_model``
  says how the capacity limits it:

  - ``"physical"`` (default): |h| <= capacity; each wheel starts at saturation x capacity with a
    random sign, so it can still take (1 + saturation) x capacity in the unloading direction and
    (1 - saturation) x capacity in the other; the wheels' gyroscopic torque -omega x h on the bus
    is included (physically right, not in the paper: 0.34 N m median at full saturation);
  - ``"budget"`` (the paper's reading, "the remaining momentum capacity of 0.45 N m s" at 85 %):
    each axis may exchange at most (1 - saturation) x capacity of momentum with the bus in total,
    in either direction, and there is no gyroscopic term. The robustness figures state which
    model they use.
* ``base_mass_variation`` (fraction, > -1): bus mass and inertia scaled by (1 + variation).
* ``target_pos_obs_error`` (m) / ``target_ori_obs_error`` (rad): the target the agents observe is
  offset by this much (random direction / random axis) at reset; the offset decays linearly to
  zero at step ``obs_error_steps`` (default 30). Rewards and metrics use the true target.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Optional, Tuple

import numpy as np

from .kinematics import axis_angle_to_matrix, random_unit_vector


@dataclass(frozen=True)
class Scenario:
    target_spin: float = 0.0
    disturbance_torque: float = 0.0
    disturbance_duration: float = 0.1
    disturbance_step: int = 0
    obs_delay: float = 0.0
    action_delay: float = 0.0
    arm_efficiency_loss: float = 0.0
    base_efficiency_loss: float = 0.0
    wheel_capacity: Optional[float] = None
    wheel_saturation: float = 0.0
    wheel_model: str = "physical"
    base_mass_variation: float = 0.0
    target_pos_obs_error: float = 0.0
    target_ori_obs_error: float = 0.0
    obs_error_steps: int = 30

    def __post_init__(self):
        def number(name, lo, hi, lo_open=False, hi_open=False, integer=False):
            v = getattr(self, name)
            ok_type = isinstance(v, (int, np.integer)) if integer else isinstance(v, (int, float, np.integer, np.floating))
            if isinstance(v, bool) or not ok_type or not math.isfinite(float(v)):
                kind = "an integer" if integer else "a finite number"
                raise ValueError(f"{name} must be {kind} in {_range(lo, hi, lo_open, hi_open)}, got {v!r}")
            if (v < lo or (lo_open and v == lo)) or (v > hi or (hi_open and v == hi)):
                raise ValueError(f"{name} must be in {_range(lo, hi, lo_open, hi_open)}, got {v!r}")

        number("target_spin", 0.0, math.inf, hi_open=True)
        number("disturbance_torque", 0.0, math.inf, hi_open=True)
        number("disturbance_duration", 0.0, math.inf, lo_open=True, hi_open=True)
        number("disturbance_step", 0, math.inf, integer=True, hi_open=True)
        for name in ("obs_delay", "action_delay", "arm_efficiency_loss", "base_efficiency_loss", "wheel_saturation"):
            number(name, 0.0, 1.0)
        if self.wheel_capacity is not None:
            number("wheel_capacity", 0.0, math.inf, lo_open=True, hi_open=True)
        elif self.wheel_saturation:
            raise ValueError("wheel_saturation needs wheel_capacity (N m s, > 0; the paper uses 3.0)")
        if self.wheel_model not in ("physical", "budget"):
            raise ValueError(f"wheel_model must be 'physical' or 'budget', got {self.wheel_model!r}")
        number("base_mass_variation", -1.0, math.inf, lo_open=True, hi_open=True)
        number("target_pos_obs_error", 0.0, math.inf, hi_open=True)
        number("target_ori_obs_error", 0.0, math.pi)
        number("obs_error_steps", 1, math.inf, integer=True, hi_open=True)

    @classmethod
    def keywords(cls) -> Tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def _range(lo, hi, lo_open, hi_open) -> str:
    return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


class ScenarioState:
    """Per-episode state of a :class:`Scenario` for a batch of ``num_envs`` environments.

    Random parts are drawn per env at its reset (``draw``), in a fixed order from that env's
    generator, so an episode depends only on its env's seed, never on the batch size.
    """

    def __init__(self, scenario: Scenario, num_envs: int, control_dt: float, n_substeps: int):
        self.cfg = scenario
        self.num_envs = num_envs
        self.control_dt = control_dt
        self.n_substeps = n_substeps
        zeros = lambda: np.zeros((num_envs, 3))  # noqa: E731
        self.spin_axis, self.disturbance_dir = zeros(), zeros()
        self.pos_error, self.ori_error, self.wheel_momentum = zeros(), zeros(), zeros()
        self.wheel_exchanged = zeros()  # "budget" wheels: momentum given to the bus so far

    def draw(self, i: int, rng: np.random.Generator) -> None:
        s = self.cfg
        self.spin_axis[i] = random_unit_vector(rng)
        self.disturbance_dir[i] = random_unit_vector(rng)
        signs = rng.choice([-1.0, 1.0], size=3)
        self.pos_error[i] = random_unit_vector(rng) * s.target_pos_obs_error
        self.ori_error[i] = random_unit_vector(rng) * s.target_ori_obs_error
        self.wheel_momentum[i] = signs * s.wheel_saturation * (s.wheel_capacity or 0.0)
        self.wheel_exchanged[i] = 0.0

    # --- target --------------------------------------------------------------------------
    def target_rotation(self, step: np.ndarray, rot0: np.ndarray) -> np.ndarray:
        """True target rotations (B, 3, 3) at env steps ``step`` (B,)."""
        if not self.cfg.target_spin:
            return rot0
        angle = self.cfg.target_spin * np.asarray(step, float) * self.control_dt
        return axis_angle_to_matrix(self.spin_axis * angle[:, None]) @ rot0

    def perceived_target(self, step: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """The target the agents observe: offset by the decaying observation error."""
        if not (self.cfg.target_pos_obs_error or self.cfg.target_ori_obs_error):
            return pos, rot
        fade = np.maximum(0.0, 1.0 - np.asarray(step, float) / self.cfg.obs_error_steps)[:, None]
        return pos + fade * self.pos_error, axis_angle_to_matrix(fade * self.ori_error) @ rot

    # --- delays ----------------------------------------------------------------------------
    @staticmethod
    def _repeat(prob: float, step: np.ndarray, rngs) -> np.ndarray:
        if prob <= 0:
            return np.zeros(len(step), bool)
        draws = np.array([rng.uniform() for rng in rngs])
        return (np.asarray(step) >= 1) & (draws < prob)

    def repeat_action(self, step: np.ndarray, rngs) -> np.ndarray:
        return self._repeat(self.cfg.action_delay, step, rngs)

    def repeat_observation(self, step: np.ndarray, rngs) -> np.ndarray:
        return self._repeat(self.cfg.obs_delay, step, rngs)

    # --- actuation -------------------------------------------------------------------------
    def joint_velocities(self, commanded: np.ndarray) -> np.ndarray:
        return (1.0 - self.cfg.arm_efficiency_loss) * commanded

    def bus_torques(self, step: np.ndarray, commanded: np.ndarray, bus_ang_vel_body: np.ndarray):
        """Bus-frame torques for control steps ``step`` (B,) (0-based).

        :return: torques on the bus, (B, 3) held for the step or (B, n_substeps, 3) per substep
            while a disturbance impulse is active, and the control torque actually delivered by
            the actuators (B, 3) (after efficiency loss and wheel saturation)
        """
        tau = (1.0 - self.cfg.base_efficiency_loss) * np.asarray(commanded, dtype=float)
        total = tau
        if self.cfg.wheel_capacity is not None and self.cfg.wheel_model == "physical":
            cap = self.cfg.wheel_capacity
            h = self.wheel_momentum
            h_new = np.clip(h - tau * self.control_dt, -cap, cap)
            tau = (h - h_new) / self.control_dt
            total = tau - np.cross(bus_ang_vel_body, h)  # gyroscopic torque of the wheels
            self.wheel_momentum = h_new
        elif self.cfg.wheel_capacity is not None:  # "budget": |total exchange| <= (1 - s) cap per axis
            room = (1.0 - self.cfg.wheel_saturation) * self.cfg.wheel_capacity
            used = self.wheel_exchanged
            new = np.clip(used + tau * self.control_dt, -room, room)
            tau = (new - used) / self.control_dt
            total = tau
            self.wheel_exchanged = new
            self.wheel_momentum = self.wheel_momentum - tau * self.control_dt
        if self.cfg.disturbance_torque:
            dt = self.control_dt / self.n_substeps
            t0 = np.asarray(step, float)[:, None] * self.control_dt + dt * np.arange(self.n_substeps)
            start = self.cfg.disturbance_step * self.control_dt
            overlap = np.clip(np.minimum(t0 + dt, start + self.cfg.disturbance_duration) - np.maximum(t0, start), 0.0, dt)
            if overlap.any():
                impulse = (overlap / dt)[:, :, None] * (self.cfg.disturbance_torque * self.disturbance_dir)[:, None, :]
                return total[:, None, :] + impulse, tau
        return total, tau
