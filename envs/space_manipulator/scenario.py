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
* ``randomize`` (domain randomisation, for training under the perturbations): a mapping of
  scenario keywords of :data:`RANDOMIZABLE` to ``[low, high]`` ranges, and optionally
  ``"nominal"``, the probability that an episode is nominal. At each reset an env's episode is
  nominal with that probability; otherwise *one* of the named keywords, chosen uniformly, gets a
  value drawn uniformly from its range (the paper evaluates its perturbations one at a time) and
  the others stay 0. The draws come from a side stream of the episode's generator (seeded, never
  touching the main stream), so the episode's target and the scenario's random directions are
  those of the nominal env of the same seed, and an episode that drew value v of keyword k is
  the episode the env with ``k=v`` fixed runs on that seed. A keyword cannot be both set and
  randomised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np

from .kinematics import axis_angle_to_matrix, random_unit_vector

#: the scenario keywords domain randomisation may draw (the paper's perturbations of one episode;
#: the wheels' capacity, saturation and model and the timing keywords stay fixed)
RANDOMIZABLE = ("target_spin", "disturbance_torque", "obs_delay", "action_delay", "arm_efficiency_loss",
                "base_efficiency_loss", "base_mass_variation", "target_pos_obs_error", "target_ori_obs_error")
#: keywords that make the perceived target move (its goal configuration is tracked step by step)
MOVING_TARGET = ("target_spin", "target_pos_obs_error", "target_ori_obs_error")


def check_randomize(spec: Any, base: Optional[Mapping[str, Any]] = None) -> Optional[Dict[str, Any]]:
    """``randomize`` checked and normalised: ``{"nominal": p, keyword: (low, high), ...}`` (see the
    module docstring), or None. ``base``: the fixed scenario's keywords, none of which may be both
    set (non-zero) and randomised."""
    if spec is None:
        return None
    if not isinstance(spec, Mapping):
        raise ValueError(f"randomize must be a mapping of scenario keywords to [low, high] ranges (and 'nominal'), got {spec!r}")
    out: Dict[str, Any] = {"nominal": 0.0}
    for key, value in spec.items():
        if key == "nominal":
            if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not 0 <= value < 1:
                raise ValueError(f"randomize['nominal'] must be a probability in [0, 1), got {value!r}")
            out["nominal"] = float(value)
            continue
        if key not in RANDOMIZABLE:
            raise ValueError(f"randomize names {key!r}; the keywords it may draw are {list(RANDOMIZABLE)} (and 'nominal')")
        try:
            lo, hi = (float(v) for v in value)
        except (TypeError, ValueError):
            raise ValueError(f"randomize[{key!r}] must be a [low, high] pair of numbers, got {value!r}") from None
        if not lo <= hi:
            raise ValueError(f"randomize[{key!r}] needs low <= high, got {value!r}")
        for v in (lo, hi):
            Scenario(**{key: v})  # each end a valid value of the keyword (its own error otherwise)
        if base is not None and base.get(key):
            raise ValueError(f"{key} is both set ({base[key]!r}) and randomised ({value!r}); give one")
        out[key] = (lo, hi)
    if len(out) == 1:
        raise ValueError(f"randomize names no keyword to draw; the keywords are {list(RANDOMIZABLE)}")
    return out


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
    randomize: Optional[Mapping[str, Any]] = None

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
        if self.randomize is not None:
            object.__setattr__(self, "randomize", check_randomize(self.randomize, {k: getattr(self, k) for k in RANDOMIZABLE}))

    def randomizes(self, *keywords: str) -> bool:
        """Whether domain randomisation draws any of ``keywords``."""
        return self.randomize is not None and any(k in self.randomize for k in keywords)

    def may_use(self, *keywords: str) -> bool:
        """Whether any of ``keywords`` is set or randomised (can be non-zero in some episode)."""
        return any(getattr(self, k) for k in keywords) or self.randomizes(*keywords)

    @classmethod
    def keywords(cls) -> Tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


def _range(lo, hi, lo_open, hi_open) -> str:
    return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


class ScenarioState:
    """Per-episode state of a :class:`Scenario` for a batch of ``num_envs`` environments.

    Random parts are drawn per env at its reset (``draw``), in a fixed order from that env's
    generator, so an episode depends only on its env's seed, never on the batch size. The
    randomisable keywords' values are per env (``values``: keyword -> (num_envs,)): the fixed
    scenario's, or this episode's draw under ``randomize``.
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
        self.values = self._fixed_values()

    def _fixed_values(self) -> Dict[str, np.ndarray]:
        return {k: np.full(self.num_envs, float(getattr(self.cfg, k))) for k in RANDOMIZABLE}

    def __setstate__(self, state: Dict[str, Any]) -> None:
        # A state pickled in a checkpoint before per-env values existed (2026-12-24) had only the
        # fixed scenario: its values are the scenario's, as they were then.
        self.__dict__.update(state)
        if "values" not in state:
            self.values = self._fixed_values()

    def draw(self, i: int, rng: np.random.Generator, side: Optional[np.random.Generator] = None) -> None:
        """Env ``i``'s random parts for a new episode from its generator ``rng``; under
        ``randomize`` the episode's perturbation first, from ``side`` (a side stream of ``rng``)."""
        s = self.cfg
        if s.randomize is not None:
            if side is None:
                raise ValueError("a randomised scenario draws its perturbation from a side stream: pass side")
            names = [k for k in s.randomize if k != "nominal"]
            for k in names:
                self.values[k][i] = 0.0
            if side.uniform() >= s.randomize["nominal"]:
                k = names[int(side.integers(len(names)))]
                lo, hi = s.randomize[k]
                self.values[k][i] = side.uniform(lo, hi)
        self.spin_axis[i] = random_unit_vector(rng)
        self.disturbance_dir[i] = random_unit_vector(rng)
        signs = rng.choice([-1.0, 1.0], size=3)
        self.pos_error[i] = random_unit_vector(rng) * self.values["target_pos_obs_error"][i]
        self.ori_error[i] = random_unit_vector(rng) * self.values["target_ori_obs_error"][i]
        self.wheel_momentum[i] = signs * s.wheel_saturation * (s.wheel_capacity or 0.0)
        self.wheel_exchanged[i] = 0.0

    # --- target --------------------------------------------------------------------------
    def episode_scenario(self, i: int) -> Dict[str, float]:
        """The randomisable keywords' values of env ``i``'s episode (what a fixed scenario would set)."""
        return {k: float(v[i]) for k, v in self.values.items()}

    def moving(self) -> np.ndarray:
        """(B,) whether each env's perceived target moves (spin or a fading observation error)."""
        return np.any([self.values[k] != 0 for k in MOVING_TARGET], axis=0)

    def target_rotation(self, step: np.ndarray, rot0: np.ndarray) -> np.ndarray:
        """True target rotations (B, 3, 3) at env steps ``step`` (B,)."""
        spin = self.values["target_spin"]
        if not spin.any():
            return rot0
        angle = spin * np.asarray(step, float) * self.control_dt
        return axis_angle_to_matrix(self.spin_axis * angle[:, None]) @ rot0

    def perceived_target(self, step: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """The target the agents observe: offset by the decaying observation error."""
        if not (self.values["target_pos_obs_error"].any() or self.values["target_ori_obs_error"].any()):
            return pos, rot
        fade = np.maximum(0.0, 1.0 - np.asarray(step, float) / self.cfg.obs_error_steps)[:, None]
        return pos + fade * self.pos_error, axis_angle_to_matrix(fade * self.ori_error) @ rot

    # --- delays ----------------------------------------------------------------------------
    @staticmethod
    def _repeat(prob: np.ndarray, step: np.ndarray, rngs) -> np.ndarray:
        """Per env, with probability ``prob`` (B,) from step 1 on: a draw of the env's own stream,
        made only where its probability is > 0 (an env's stream does not depend on the others')."""
        if not (prob > 0).any():
            return np.zeros(len(step), bool)
        draws = np.array([rng.uniform() if p > 0 else 1.0 for p, rng in zip(prob, rngs)])
        return (np.asarray(step) >= 1) & (draws < prob)

    def repeat_action(self, step: np.ndarray, rngs) -> np.ndarray:
        return self._repeat(self.values["action_delay"], step, rngs)

    def repeat_observation(self, step: np.ndarray, rngs) -> np.ndarray:
        return self._repeat(self.values["obs_delay"], step, rngs)

    # --- actuation -------------------------------------------------------------------------
    def joint_velocities(self, commanded: np.ndarray) -> np.ndarray:
        return (1.0 - self.values["arm_efficiency_loss"])[:, None] * commanded

    def bus_torques(self, step: np.ndarray, commanded: np.ndarray, bus_ang_vel_body: np.ndarray):
        """Bus-frame torques for control steps ``step`` (B,) (0-based).

        :return: torques on the bus, (B, 3) held for the step or (B, n_substeps, 3) per substep
            while a disturbance impulse is active, and the control torque actually delivered by
            the actuators (B, 3) (after efficiency loss and wheel saturation)
        """
        tau = (1.0 - self.values["base_efficiency_loss"])[:, None] * np.asarray(commanded, dtype=float)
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
        magnitude = self.values["disturbance_torque"]
        if magnitude.any():
            dt = self.control_dt / self.n_substeps
            t0 = np.asarray(step, float)[:, None] * self.control_dt + dt * np.arange(self.n_substeps)
            start = self.cfg.disturbance_step * self.control_dt
            overlap = np.clip(np.minimum(t0 + dt, start + self.cfg.disturbance_duration) - np.maximum(t0, start), 0.0, dt)
            if overlap.any():
                impulse = (overlap / dt)[:, :, None] * (magnitude[:, None] * self.disturbance_dir)[:, None, :]
                return total[:, None, :] + impulse, tau
        return total, tau
