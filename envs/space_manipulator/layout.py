"""The agents' observation layouts: one definition that the env, the relabeller and the docs read.

Each layout is an ordered list of named fields; positions (slices) and sizes follow from the
order, so no index or length is typed anywhere else. ``SpaceManipulatorCore._observe`` builds
the vectors in this order (``tests/test_env.py`` checks every field against the state it
comes from).

Positions are relative to the arm mount at reset (the bus frame at reset), rotations in the
continuous 6-D form (the first two columns of the rotation matrix, Zhou et al. 2019).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Dict, Iterator, Sequence, Tuple

import numpy as np


@dataclass(frozen=True)
class Field:
    """One named block of an observation vector."""

    name: str
    size: int
    unit: str
    description: str


class ObservationLayout:
    """An ordered set of :class:`Field`; ``slices[name]`` is each field's place in the vector.

    :param fields: the fields in the order the vector holds them
    """

    def __init__(self, fields: Sequence[Field]):
        names = [f.name for f in fields]
        if len(set(names)) != len(names):
            raise ValueError(f"field names must be unique, got {names}")
        self.fields: Tuple[Field, ...] = tuple(fields)
        self.slices: Dict[str, slice] = {}
        start = 0
        for f in self.fields:
            self.slices[f.name] = slice(start, start + f.size)
            start += f.size
        self.dim = start

    def __iter__(self) -> Iterator[Field]:
        return iter(self.fields)

    def __add__(self, other: "ObservationLayout") -> "ObservationLayout":
        return ObservationLayout(self.fields + other.fields)

    def markdown_table(self) -> str:
        """The layout as a Markdown table (index range, field, size, unit, meaning)."""
        rows = ["| index | field | size | unit | meaning |", "|---|---|---|---|---|"]
        for f in self.fields:
            s = self.slices[f.name]
            index = f"{s.start}" if f.size == 1 else f"{s.start}–{s.stop - 1}"
            rows.append(f"| {index} | `{f.name}` | {f.size} | {f.unit} | {f.description} |")
        return "\n".join(rows)


#: The manipulator agent's state, the paper's CPR_ee, CPR_target, CPR_err, errors, q and q̇ (its section 3.2.1).
MANIPULATOR = ObservationLayout([
    Field("ee_pos", 3, "m", "flange position"),
    Field("ee_rot6", 6, "–", "flange rotation R_ee (6-D form)"),
    Field("target_pos", 3, "m", "target position (as perceived)"),
    Field("target_rot6", 6, "–", "target rotation R_target (6-D form)"),
    Field("delta_pos", 3, "m", "target position − flange position"),
    Field("delta_rot6", 6, "–", "R_eeᵀ R_target (6-D form)"),
    Field("e_pos", 1, "m", "position error ‖p_target − p_ee‖"),
    Field("e_ori", 1, "rad", "orientation error (rotation angle of R_eeᵀ R_target)"),
    Field("q", 6, "rad", "joint angles"),
    Field("qdot", 6, "rad/s", "measured joint velocities"),
])

#: Appended to the manipulator's state with ``goal_joint_obs=True``, beyond the paper.
GOAL_JOINTS = ObservationLayout([
    Field("goal_joints", 6, "rad", "q_goal − q: offset to the target's collision-free IK solution picked at reset (0 where none)"),
])

#: Appended to the manipulator's state with ``bus_obs=True``, beyond the paper: what the arm's path
#: does to the bus, so the arm agent can see the attitude it is responsible for.
BUS_STATE = ObservationLayout([
    Field("bus_euler", 3, "rad", "bus attitude error, Z-Y-X Euler angles (the PID's and the base reward's error)"),
    Field("bus_ang_vel", 3, "rad/s", "bus angular velocity in the bus frame (what the arm's motion induces)"),
    Field("e_att", 1, "rad", "bus attitude error (rotation angle from the initial attitude)"),
])

#: Appended to the manipulator's state with ``coupling_obs=True``, beyond the paper: what each of
#: the arm's joints does to the bus at the present configuration — the coupling term of the
#: momentum model, -I^-1 H (``momentum.bus_coupling``), so the arm can see which motions turn it.
COUPLING = ObservationLayout([
    Field("bus_coupling", 18, "(rad/s)/(rad/s)",
          "-I⁻¹H, row-major 3×6: bus angular velocity (bus frame) per unit rate of each joint at zero momentum, nominal bus mass"),
])

#: Appended to the manipulator's state with ``forecast_obs=True`` (and to the base's with
#: ``base_forecast_obs=True``), beyond the paper: the attitude
#: forecast (``task.attitude_forecast``) as a rotation vector — the bus attitude error, w.r.t. the
#: initial attitude, that a straight joint path from the present configuration to the goal
#: configuration would leave with no bus torque (its norm is the forecast error e_fc).
FORECAST = ObservationLayout([
    Field("attitude_forecast", 3, "rad",
          "rotation vector of the bus attitude error a straight joint path to the goal configuration would leave (the present error where there is no goal)"),
])

#: Appended to the manipulator's state, after the forecast, with ``forecast_grad_obs=True``
#: (which needs ``goal_joint_obs`` and ``forecast_obs``), beyond the paper: the forecast's slope
#: along each joint (``task.attitude_forecast_gradient``) — which way to bend the path so that
#: the bus is left less turned.
FORECAST_GRADIENT = ObservationLayout([
    Field("forecast_gradient", 6, "rad/rad",
          "slope of the attitude forecast error along each joint (0 where there is no goal); its negative lowers the forecast fastest"),
])

#: The base agent's state, the paper's CRR_bus, q_1..3, q̇_1..3 and the previous torque (its section 3.2.2).
BASE = ObservationLayout([
    Field("bus_rot6", 6, "–", "bus attitude relative to its initial attitude (6-D form)"),
    Field("q_123", 3, "rad", "the first three joint angles"),
    Field("qdot_123", 3, "rad/s", "the first three joint velocities"),
    Field("torque_prev", 3, "N·m", "bus torque commanded in the previous step (bus frame)"),
])


def manipulator_layout(goal_joint_obs: bool = False, bus_obs: bool = False, coupling_obs: bool = False,
                       forecast_obs: bool = False, forecast_grad_obs: bool = False) -> ObservationLayout:
    """The manipulator's layout: the paper's, then the goal-configuration offset when
    ``goal_joint_obs``, the bus state when ``bus_obs``, the coupling term when ``coupling_obs``,
    the attitude forecast when ``forecast_obs`` and its slope when ``forecast_grad_obs`` (which
    is read beside the forecast and the goal offset, so it needs both: this also keeps every
    layout's length its own)."""
    if forecast_grad_obs and not (goal_joint_obs and forecast_obs):
        raise ValueError("forecast_grad_obs=True needs goal_joint_obs=True and forecast_obs=True (the slope is read "
                         f"beside the goal offset and the forecast), got goal_joint_obs={goal_joint_obs!r}, forecast_obs={forecast_obs!r}")
    layout = MANIPULATOR
    if goal_joint_obs:
        layout = layout + GOAL_JOINTS
    if bus_obs:
        layout = layout + BUS_STATE
    if coupling_obs:
        layout = layout + COUPLING
    if forecast_obs:
        layout = layout + FORECAST
    if forecast_grad_obs:
        layout = layout + FORECAST_GRADIENT
    return layout


def base_layout(base_forecast_obs: bool = False) -> ObservationLayout:
    """The base's layout: the paper's, then the attitude forecast when ``base_forecast_obs``."""
    return BASE + FORECAST if base_forecast_obs else BASE


def layouts(goal_joint_obs: bool = False, bus_obs: bool = False, coupling_obs: bool = False,
            forecast_obs: bool = False, base_forecast_obs: bool = False, forecast_grad_obs: bool = False) -> Dict[str, ObservationLayout]:
    """Every agent's layout, by agent name."""
    return {"manipulator": manipulator_layout(goal_joint_obs, bus_obs, coupling_obs, forecast_obs, forecast_grad_obs),
            "base": base_layout(base_forecast_obs)}


OBSERVATION_OPTIONS = ("goal_joint_obs", "bus_obs", "coupling_obs", "forecast_obs", "forecast_grad_obs")


def observation_options(manipulator_dim: int) -> Dict[str, bool]:
    """The observation options (``OBSERVATION_OPTIONS``) a manipulator observation of
    ``manipulator_dim`` entries was built with (each allowed combination has its own length)."""
    found = {}
    for flags in itertools.product((False, True), repeat=len(OBSERVATION_OPTIONS)):
        options = dict(zip(OBSERVATION_OPTIONS, flags))
        if options["forecast_grad_obs"] and not (options["goal_joint_obs"] and options["forecast_obs"]):
            continue  # not a layout (manipulator_layout refuses it)
        dim = manipulator_layout(*flags).dim
        if dim in found:  # the lengths must tell the options apart
            raise RuntimeError(f"two observation layouts have a {dim}-D manipulator state")
        found[dim] = options
    if manipulator_dim not in found:
        raise ValueError(f"no observation layout has a {manipulator_dim}-D manipulator state; lengths are {sorted(found)}")
    return found[manipulator_dim]


#: The observation's parts beyond the paper by name, in the order they are appended; for each the
#: agent whose state it extends, its layout, and the boolean keyword that turned it on before the
#: one ``observation`` config existed (still accepted by the envs, translated).
OBSERVATION_GROUPS: Dict[str, Tuple[str, ObservationLayout, str]] = {
    "goal_joints": ("manipulator", GOAL_JOINTS, "goal_joint_obs"),
    "bus": ("manipulator", BUS_STATE, "bus_obs"),
    "coupling": ("manipulator", COUPLING, "coupling_obs"),
    "forecast": ("manipulator", FORECAST, "forecast_obs"),
    "forecast_gradient": ("manipulator", FORECAST_GRADIENT, "forecast_grad_obs"),
    "base_forecast": ("base", FORECAST, "base_forecast_obs"),
}
LEGACY_OBSERVATION_KEYWORDS = tuple(flag for _, _, flag in OBSERVATION_GROUPS.values())


@dataclass(frozen=True)
class ObservationConfig:
    """What the agents observe: the paper's states plus the named groups of
    ``OBSERVATION_GROUPS`` (``()``: the paper's 41-D and 15-D states). The one observation option
    of the envs (``observation=["goal_joints", "bus", "forecast"]``, or ``"goal_joints,bus,forecast"``),
    recorded with a model (``model_options["observation"]``).

    :param groups: the groups' names (any order; kept in ``OBSERVATION_GROUPS``' order)
    """

    groups: Tuple[str, ...] = ()

    def __post_init__(self):
        unknown = [g for g in self.groups if g not in OBSERVATION_GROUPS]
        if unknown:
            raise ValueError(f"observation groups {unknown} are unknown; the groups are {list(OBSERVATION_GROUPS)} "
                             "(none: the paper's states)")
        object.__setattr__(self, "groups", tuple(g for g in OBSERVATION_GROUPS if g in self.groups))
        if "forecast_gradient" in self.groups and not {"goal_joints", "forecast"} <= set(self.groups):
            raise ValueError("the observation group 'forecast_gradient' needs 'goal_joints' and 'forecast' (the slope is read "
                             f"beside the goal offset and the forecast), got {list(self.groups)}")

    @classmethod
    def parse(cls, value, name: str = "observation") -> "ObservationConfig":
        """An ObservationConfig from one (returned as is), None or ``"paper"`` (the paper's states),
        a comma-separated string or a list of group names."""
        if isinstance(value, ObservationConfig):
            return value
        if value is None or value == "paper":
            return cls(())
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{name} must be None, 'paper', a comma-separated string or a list of the groups "
                             f"{list(OBSERVATION_GROUPS)}, got {value!r}")
        return cls(tuple(value))

    @classmethod
    def from_flags(cls, **flags: bool) -> "ObservationConfig":
        """The config the legacy boolean keywords (``goal_joint_obs=True``, ...) describe."""
        unknown = sorted(set(flags) - set(LEGACY_OBSERVATION_KEYWORDS))
        if unknown:
            raise ValueError(f"unknown observation keyword(s) {unknown}; they are {list(LEGACY_OBSERVATION_KEYWORDS)}")
        for k, v in flags.items():
            if not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"{k} must be True or False, got {v!r}")
        return cls(tuple(g for g, (_, _, flag) in OBSERVATION_GROUPS.items() if flags.get(flag)))

    def flags(self) -> Dict[str, bool]:
        """The legacy boolean keywords this config stands for."""
        return {flag: g in self.groups for g, (_, _, flag) in OBSERVATION_GROUPS.items()}

    def layouts(self) -> Dict[str, ObservationLayout]:
        """Every agent's layout, by agent name."""
        return layouts(**self.flags())

    def to_list(self) -> list:
        return list(self.groups)

    def __str__(self) -> str:
        return ",".join(self.groups) or "paper"


def resolve_observation(observation=None, **flags: bool) -> ObservationConfig:
    """The one config from the ``observation`` option and the legacy boolean keywords (only those
    set True count): either alone, or both where they describe the same observation."""
    given = {k: v for k, v in flags.items() if v is not False}
    legacy = ObservationConfig.from_flags(**given)
    if observation is None:
        return legacy
    config = ObservationConfig.parse(observation)
    if given and legacy != config:
        raise ValueError(f"observation={observation!r} and the legacy keyword(s) {sorted(given)} describe different "
                         "observations: give observation= alone")
    return config


def observation_of(manipulator_dim: int, base_dim: int) -> ObservationConfig:
    """The config whose layouts have these lengths (each allowed config has its own)."""
    flags = observation_options(manipulator_dim)
    found = {base_layout(f).dim: f for f in (False, True)}
    if base_dim not in found:
        raise ValueError(f"no observation layout has a {base_dim}-D base state; lengths are {sorted(found)}")
    return ObservationConfig.from_flags(**flags, base_forecast_obs=found[base_dim])
