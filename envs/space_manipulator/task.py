"""The reaching-and-holding task: targets, errors, rewards (paper, section 3.2.3), success and
episode metrics (section 4.1).

Everything here is a pure function of arrays (leading batch dimensions allowed), so the same
code serves the PyBullet environment, a batched backend and hindsight relabelling.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from .kinematics import axis_angle_to_matrix, euler_zyx, quat_to_matrix, random_rotation, rotation_angle


# --------------------------------------------------------------------------------------------
# Coefficients (paper, Appendix C, Table C.1)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RewardConfig:
    k_pos: float = 0.5  # position error weight
    k_ori: float = 0.125  # orientation error weight
    k_smth: float = 0.1  # smoothness penalty coefficient
    delta_qdot: float = 2.0  # joint-velocity change tolerance, rad/s
    k_aln: float = 0.15  # orientation alignment reward coefficient
    k_done_m: float = 0.1  # manipulator completion reward coefficient
    eps_pos: float = 0.05  # m
    eps_ori: float = 0.1  # rad
    k_att: float = 2.5  # base attitude penalty coefficient
    k_var: float = 2.5  # base attitude variation reward coefficient
    k_done_b: float = 0.2  # base completion reward coefficient
    eps_att: float = 0.05  # rad
    # Not in the paper (its reward ignores contacts): a penalty per step in which the arm touches
    # itself, the bus or a panel. The momentum backend has no contact forces, so without it a
    # policy trained there may learn to pass through the bus; 0 keeps the paper's reward.
    k_collision: float = 0.0
    # Not in the paper: a penalty per step on the commanded joint speed a joint stop cuts off
    # (summed over the joints, in units of the 2 rad/s limit: 1 = one joint pushing its stop at
    # full speed). The previous shipped reference ends a fifth of its episodes pushing a wrist into its
    # +-pi stop (README, "Why the previous reference's episodes fail"); robot-learning rewards commonly
    # penalise joint-limit violations (e.g. legged_gym's dof_pos_limits term). 0 keeps the paper's reward.
    k_joint_stop: float = 0.0
    # Not in the paper (whose arm reward ignores the bus): a penalty -k e_att on the arm's reward,
    # the base's Eq. (17) attitude term shared with the arm. The bus torque can turn the bus by only
    # about tau T^2 / (2 I) ~ 0.03 rad per axis in an episode, so the attitude at the end is set
    # mostly by the arm's path, which the paper's arm reward does not see. 0 keeps the paper's reward.
    k_arm_attitude: float = 0.0
    # Not in the paper (each agent is rewarded for its own threshold only): a team reward +k_team
    # to *both* agents on every step that meets the success condition (all three thresholds), so
    # the arm is paid for what the episode is judged on. 0 keeps the paper's reward.
    k_team: float = 0.0
    # Not in the paper: potential-based shaping of the arm's reward (Ng, Harada & Russell 1999,
    # undiscounted form) on the attitude forecast e_fc, the bus attitude error the arm would leave
    # were it to move straight in joint space from its present configuration to its goal
    # configuration with no bus torque (``attitude_forecast``): +k_forecast (e_fc[t-1] - e_fc[t]).
    # A straight path keeps the forecast about where it is and earns nothing; a step that bends the
    # path so that the rest of it turns the bus back earns at that step, where the per-step
    # attitude penalty pays only as the error shows. Over an episode it sums to
    # k_forecast (e_fc[0] - e_fc[T]). 0 keeps the paper's reward.
    k_forecast: float = 0.0
    # The predecessor's (RTPC's) alignment term is the *signed* decrease k_aln * (e[t-1] - e[t]),
    # which also penalises a growing error (RTPC's public code, Hu et al. 2025); False: the paper's
    # Eq. (14) as implemented here, the decrease only.
    align_signed: bool = False

    def as_dict(self) -> Dict[str, float]:
        return asdict(self)


DEFAULT_REWARD = RewardConfig()
# The predecessor's reward (RTPC's public code, Hu et al. 2025): -0.5 e_pos - 0.125 e_ori, a signed
# 0.1 alignment term, the smoothness penalty and the 0.1 completion bonus. Its smoothness dead band
# and coefficient are not in the note: DACMP's (0.1, 2 rad/s) are kept. Its bus terms are unused
# (the PID holds the bus under RTPC) and stay DACMP's.
RTPC_REWARD = RewardConfig(k_aln=0.1, align_signed=True)
REWARD_PRESETS = {"paper": DEFAULT_REWARD, "rtpc": RTPC_REWARD}  # reward_config="rtpc" in env kwargs
SUCCESS_HOLD_STEPS = 10  # thresholds held for 10 consecutive steps (section 4.1)
METRIC_WINDOW = 10  # metrics average the final 10 steps (section 4.1)


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------
def pose_errors(achieved_pos, achieved_rot, target_pos, target_rot) -> Tuple[np.ndarray, np.ndarray]:
    """Position error (m) and orientation error (rad, angle of R_ee^T R_target in [0, pi])."""
    e_pos = np.linalg.norm(np.asarray(target_pos) - np.asarray(achieved_pos), axis=-1)
    e_ori = rotation_angle(np.swapaxes(np.asarray(achieved_rot), -1, -2) @ np.asarray(target_rot))
    return e_pos, e_ori


def attitude_error(bus_rot) -> Tuple[np.ndarray, np.ndarray]:
    """Attitude error angle (rad) of the bus w.r.t. its initial attitude, and its Z-Y-X Euler angles.

    The inertial frame is the bus frame at reset, so the bus rotation matrix *is* the rotation
    from the initial attitude. Euler angles are (roll, pitch, yaw), each in (-pi, pi].
    """
    bus_rot = np.asarray(bus_rot)
    return rotation_angle(bus_rot), euler_zyx(bus_rot)


def attitude_forecast_rotation(bus_rot, q, q_goal) -> np.ndarray:
    """The rotation (B, 3, 3) from the initial bus attitude to the attitude a straight joint-space
    path from ``q`` to ``q_goal`` (both (B, 6)) would leave with zero momentum, no bus torque and
    the nominal mass, starting from the bus rotation ``bus_rot`` (B, 3, 3): bus_rot R(path),
    R(path) from ``kernels.straight_path_rotations`` (10 segments). Rows whose goal configuration
    is unknown (NaN) keep the present rotation."""
    from . import kernels

    bus_rot = np.asarray(bus_rot, dtype=float)
    q = np.ascontiguousarray(q, dtype=np.float64)
    q_goal = np.asarray(q_goal, dtype=np.float64)
    known = ~np.isnan(q_goal).any(-1)
    quat = np.zeros((len(q), 4))
    quat[:, 3] = 1.0
    kernels.straight_path_rotations(q, np.ascontiguousarray(np.where(known[:, None], q_goal, q)), 10, quat)
    return bus_rot @ quat_to_matrix(quat)


#: Segments of the straight paths behind the observed forecast slope (``forecast_grad_obs``): with 5
#: its direction is within cos 0.9998 (median; 0.993 at the 5th percentile) of the one with 40
#: (300 random configurations, goals and bus attitudes), at half the cost of 10.
FORECAST_GRADIENT_SEGMENTS = 5


def attitude_forecast_gradient(bus_rot, q, q_goal, step: float = 1e-3, segments: int = 10) -> np.ndarray:
    """The slope (B, 6), rad per rad, of the attitude forecast e_fc (:func:`attitude_forecast`)
    along each joint: entry j is (e_fc after joint j moves by ``step`` - e_fc now) / ``step``,
    where the move turns the bus by ``step`` times column j of the coupling term -I^-1 H at ``q``
    (zero momentum, nominal mass, ``momentum.bus_coupling``) and the forecast is then taken from
    the moved configuration. -slope is the joint direction that lowers the forecast fastest, the
    step the arm's forecast shaping (``RewardConfig.k_forecast``) pays for, to first order. Rows
    whose goal configuration is unknown (NaN) get 0. ``segments``: of each straight path, as for
    the forecast."""
    from . import kernels

    bus_rot = np.asarray(bus_rot, dtype=float)
    q = np.ascontiguousarray(q, dtype=np.float64)
    q_goal = np.asarray(q_goal, dtype=np.float64)
    if not step > 0:
        raise ValueError(f"step must be > 0 rad, got {step!r}")
    if isinstance(segments, bool) or not isinstance(segments, (int, np.integer)) or segments < 1:
        raise ValueError(f"segments must be an integer >= 1, got {segments!r}")
    n = len(q)
    known = ~np.isnan(q_goal).any(-1)
    goal = np.where(known[:, None], q_goal, q)
    coupling = np.empty((n, 3, 6))
    kernels.bus_coupling(q, coupling)
    moved = q[:, None, :] + step * np.eye(6)[None]  # (n, 6 joints, 6)
    starts = np.concatenate([q[:, None, :], moved], 1).reshape(-1, 6)  # now, then each joint moved
    quat = np.zeros((len(starts), 4))
    quat[:, 3] = 1.0
    kernels.straight_path_rotations(starts, np.ascontiguousarray(np.repeat(goal, 7, axis=0)), segments, quat)
    rest = quat_to_matrix(quat).reshape(n, 7, 3, 3)
    turn = axis_angle_to_matrix(step * np.swapaxes(coupling, 1, 2).reshape(-1, 3)).reshape(n, 6, 3, 3)
    now = rotation_angle(bus_rot @ rest[:, 0])
    after = rotation_angle(bus_rot[:, None] @ turn @ rest[:, 1:])
    return np.where(known[:, None], (after - now[:, None]) / step, 0.0)


def attitude_forecast(bus_rot, q, q_goal) -> np.ndarray:
    """The attitude forecast e_fc (rad): the angle of :func:`attitude_forecast_rotation`, the bus
    attitude error a straight joint path from ``q`` to ``q_goal`` would leave (the present error
    where the goal configuration is unknown)."""
    return rotation_angle(attitude_forecast_rotation(bus_rot, q, q_goal))


# --------------------------------------------------------------------------------------------
# Rewards (section 3.2.3; Eqs. 11-15 for the manipulator, 16-20 for the base)
# --------------------------------------------------------------------------------------------
def manipulator_reward_terms(
    e_pos, e_ori, prev_e_ori, joint_velocities, prev_joint_velocities, cfg: RewardConfig = DEFAULT_REWARD,
    collision=None, joint_stop_cut=None, e_att=None, e_fc=None, prev_e_fc=None,
) -> Dict[str, np.ndarray]:
    """The four terms of r^m from errors and the executed joint velocities (rad/s), plus a
    ``collision`` term ``-k_collision * collision`` when ``cfg.k_collision`` is not 0, a
    ``joint_stop`` term ``-k_joint_stop * joint_stop_cut`` when ``cfg.k_joint_stop`` is not 0
    (``joint_stop_cut``: the commanded speed the stops cut off, summed over joints, in units of
    the joint velocity limit) and a ``bus_attitude`` term ``-k_arm_attitude * e_att`` when
    ``cfg.k_arm_attitude`` is not 0 (``e_att``: the bus attitude error after the step, rad),
    and a ``forecast`` term ``k_forecast * (prev_e_fc - e_fc)`` when ``cfg.k_forecast`` is not 0
    (the attitude forecast before and after the step, :func:`attitude_forecast`).

    The orientation-alignment term rewards the *decrease* of the orientation error,
    ``k_aln * max(e_ori[t-1] - e_ori[t], 0)``. The paper prints ``max(|e[t-1] - e[t]|, 0)``,
    which would reward a growing error just as much; we implement the evident intent.
    """
    dq = np.abs(np.asarray(joint_velocities) - np.asarray(prev_joint_velocities))
    terms = {
        "pose": -(cfg.k_pos * e_pos + cfg.k_ori * e_ori),  # Eq. (12)
        "smooth": -cfg.k_smth * np.maximum(dq - cfg.delta_qdot, 0.0).sum(-1),  # Eq. (13)
        "align": cfg.k_aln * (np.asarray(prev_e_ori) - e_ori if cfg.align_signed  # RTPC: signed
                              else np.maximum(np.asarray(prev_e_ori) - e_ori, 0.0)),  # Eq. (14), decrease
        "done": cfg.k_done_m  # Eq. (15)
        * (np.maximum((cfg.eps_pos - e_pos) / cfg.eps_pos, 0.0) + np.maximum((cfg.eps_ori - e_ori) / cfg.eps_ori, 0.0)),
    }
    if cfg.k_collision:
        if collision is None:
            raise ValueError("reward_config.k_collision is set: pass the per-step collision flags")
        terms["collision"] = -cfg.k_collision * np.asarray(collision, dtype=float)
    if cfg.k_joint_stop:
        if joint_stop_cut is None:
            raise ValueError("reward_config.k_joint_stop is set: pass the per-step joint_stop_cut")
        terms["joint_stop"] = -cfg.k_joint_stop * np.asarray(joint_stop_cut, dtype=float)
    if cfg.k_arm_attitude or cfg.k_team:
        if e_att is None:
            which = "k_arm_attitude" if cfg.k_arm_attitude else "k_team"
            raise ValueError(f"reward_config.{which} is set: pass the per-step bus attitude error e_att")
    if cfg.k_arm_attitude:
        terms["bus_attitude"] = -cfg.k_arm_attitude * np.asarray(e_att, dtype=float)
    if cfg.k_team:
        terms["team"] = cfg.k_team * within_thresholds(e_pos, e_ori, e_att, cfg).astype(float)
    if cfg.k_forecast:
        if e_fc is None or prev_e_fc is None:
            raise ValueError("reward_config.k_forecast is set: pass the attitude forecast after and before each step, e_fc and prev_e_fc")
        terms["forecast"] = cfg.k_forecast * (np.asarray(prev_e_fc, dtype=float) - np.asarray(e_fc, dtype=float))
    return terms


def compute_manipulator_reward(
    achieved_pos,
    achieved_rot,
    target_pos,
    target_rot,
    prev_e_ori,
    joint_velocities,
    prev_joint_velocities,
    cfg: RewardConfig = DEFAULT_REWARD,
) -> Tuple[np.ndarray, Dict[str, np.ndarray]]:
    """Manipulator reward r^m as a pure function of (achieved pose, target pose, history).

    For hindsight relabelling: replace the target by an achieved pose and call this again with
    the episode's recorded flange poses and joint velocities. ``prev_e_ori`` is the orientation
    error of the previous step *with respect to the same target* (at t = 0, the error at reset).

    :return: the reward and its terms (``pose``, ``smooth``, ``align``, ``done``), signed so that
        the reward is their sum
    """
    e_pos, e_ori = pose_errors(achieved_pos, achieved_rot, target_pos, target_rot)
    terms = manipulator_reward_terms(e_pos, e_ori, prev_e_ori, joint_velocities, prev_joint_velocities, cfg)
    return sum(terms.values()), terms


def base_reward_terms(e_att, prev_e_att, euler, prev_euler, cfg: RewardConfig = DEFAULT_REWARD, e_pos=None,
                      e_ori=None) -> Dict[str, np.ndarray]:
    """The three terms of r^b: attitude penalty (Eq. 17), variation (Eqs. 18-19), completion
    (Eq. 20); and the ``team`` term when ``cfg.k_team`` is not 0 (needs the flange errors)."""
    l1_decrease = np.abs(np.asarray(prev_euler)).sum(-1) - np.abs(np.asarray(euler)).sum(-1)
    terms = {
        "attitude": -cfg.k_att * np.asarray(e_att),
        "variation": cfg.k_var * ((np.asarray(prev_e_att) - e_att) + l1_decrease),
        "done": cfg.k_done_b * np.maximum((cfg.eps_att - np.asarray(e_att)) / cfg.eps_att, 0.0),
    }
    if cfg.k_team:
        if e_pos is None or e_ori is None:
            raise ValueError("reward_config.k_team is set: pass the per-step flange errors e_pos and e_ori")
        terms["team"] = cfg.k_team * within_thresholds(e_pos, e_ori, e_att, cfg).astype(float)
    return terms


# --------------------------------------------------------------------------------------------
# Success and episode metrics (section 4.1)
# --------------------------------------------------------------------------------------------
def within_thresholds(e_pos, e_ori, e_att, cfg: RewardConfig = DEFAULT_REWARD) -> np.ndarray:
    return (np.asarray(e_pos) <= cfg.eps_pos) & (np.asarray(e_ori) <= cfg.eps_ori) & (np.asarray(e_att) <= cfg.eps_att)


def attitude_recovery_margin(steps_left, control_dt: float, torque_limit: float, inertia: Sequence[float]) -> np.ndarray:
    """How much attitude error the bus torque could still take back before the episode ends, at
    most: ``0.5 * (torque_limit / min(inertia)) * (steps_left * control_dt) ** 2`` rad — the angle
    a constant torque at the limit turns the bus from rest about its lightest principal axis in the
    time left. Generous for a bus at rest (the arm adds inertia, and a bus that must also come to
    rest turns less), so an error above ``eps_att`` plus this margin is one the bus torque alone
    could not take back from rest in time; only the arm's own motion (or a bus already turning
    back) could. The ``attitude_unrecoverable`` cost of the env's ``info["costs"]``."""
    alpha = float(torque_limit) / float(np.min(inertia))
    t = np.maximum(np.asarray(steps_left, dtype=float), 0.0) * float(control_dt)
    return 0.5 * alpha * t * t


def episode_metrics(
    e_pos: Sequence[float],
    e_ori: Sequence[float],
    e_att: Sequence[float],
    collisions: Optional[Sequence[bool]] = None,
    cfg: RewardConfig = DEFAULT_REWARD,
    window: int = METRIC_WINDOW,
    hold: int = SUCCESS_HOLD_STEPS,
    joint_stop: Optional[Sequence[bool]] = None,
) -> Dict[str, float]:
    """Metrics of one episode from its per-step errors (one entry per env step).

    * ``success``: all three thresholds held on each of the final ``hold`` steps (the episode
      ends in the success state, i.e. ``info["is_success"]`` of the last step).
    * ``ape``/``aoe``/``abae``: mean position/orientation/attitude error over the final
      ``window`` steps; averaged over episodes they are the paper's APE, AOE, ABAE.
    * ``first_success_step``: 1-based step at which the thresholds had first been held for
      ``hold`` consecutive steps (NaN if never).
    * ``collision``: whether any step reported a collision (a contact anywhere inside a step).
    * ``safe_success``: success in an episode with no contact at all.
    * with ``joint_stop`` (per step: a joint stop cut some joint's commanded velocity, i.e. the
      arm pushed into a stop): ``joint_stop_steps``, how many steps did, and
      ``joint_stop_at_end``, whether the last one did (beyond the paper: a diagnostic).
    """
    e_pos, e_ori, e_att = (np.asarray(x, dtype=float) for x in (e_pos, e_ori, e_att))
    n = len(e_pos)
    if not (len(e_ori) == len(e_att) == n) or n < 1:
        raise ValueError(f"e_pos, e_ori, e_att must be non-empty and of equal length, got {len(e_pos)}, {len(e_ori)}, {len(e_att)}")
    ok = within_thresholds(e_pos, e_ori, e_att, cfg)
    run = 0
    first = float("nan")
    for t, flag in enumerate(ok):
        run = run + 1 if flag else 0
        if run >= hold and np.isnan(first):
            first = float(t + 1)
    w = slice(max(0, n - window), n)
    collided = bool(np.any(collisions)) if collisions is not None else False
    extra = {}
    if joint_stop is not None:
        stop = np.asarray(joint_stop, dtype=bool)
        if stop.shape != (n,):
            raise ValueError(f"joint_stop must hold one flag per step ({n}), got shape {stop.shape}")
        extra = {"joint_stop_steps": float(stop.sum()), "joint_stop_at_end": float(stop[-1])}
    return {
        "success": float(run >= hold),
        "ape": float(e_pos[w].mean()),
        "aoe": float(e_ori[w].mean()),
        "abae": float(e_att[w].mean()),
        "first_success_step": first,
        "collision": float(collided),
        "safe_success": float(run >= hold and not collided),
        "length": float(n),
        **extra,
    }


#: The aggregate metrics every results table, curve and log reports (keys of ``aggregate_metrics``),
#: in the paper's table order after the two success rates, with their units: the one place they are
#: spelled out.
METRICS: Dict[str, str] = {"ASR": "", "SSR": "", "ABAE": "rad", "APE": "m", "AOE": "rad", "collision_rate": ""}


def aggregate_metrics(episodes: Sequence[Dict[str, float]]) -> Dict[str, float]:
    """Paper metrics over episodes (ASR, APE, AOE, ABAE) and the two a space engineer reads
    first: the safe success rate SSR (success without any contact with the spacecraft or the
    arm itself) and the collision rate; also the mean time to first success."""
    if not episodes:
        raise ValueError("aggregate_metrics needs at least one episode")
    get = lambda k: np.array([e[k] for e in episodes], dtype=float)  # noqa: E731
    first = get("first_success_step")
    extra = {}
    if all("joint_stop_at_end" in e for e in episodes):  # episodes that end pushing a joint stop
        extra["joint_stop_end_rate"] = float(get("joint_stop_at_end").mean())
    return {
        "ASR": float(get("success").mean()),
        "SSR": float(np.mean([e.get("safe_success", e["success"] * (1.0 - e["collision"])) for e in episodes])),
        "APE": float(get("ape").mean()),
        "AOE": float(get("aoe").mean()),
        "ABAE": float(get("abae").mean()),
        "collision_rate": float(get("collision").mean()),
        "mean_first_success_step": float(np.nanmean(first)) if np.any(~np.isnan(first)) else float("nan"),
        "episodes": float(len(episodes)),
        **extra,
    }


# --------------------------------------------------------------------------------------------
# Target sampling (section 4.1)
# --------------------------------------------------------------------------------------------
def sample_target(rng: np.random.Generator, center, r_min: float = 0.25, r_max: float = 0.65):
    """A pose uniform in the hollow upper hemisphere (volume-uniform) with a uniform orientation.

    :param center: hemisphere centre (3,) in the inertial frame; "upper" is +z of that frame
    :return: position (3,) and rotation matrix (3, 3)
    """
    r = np.cbrt(rng.uniform(r_min**3, r_max**3))
    cos_polar = rng.uniform(0.0, 1.0)  # uniform direction on the upper half sphere
    azimuth = rng.uniform(0.0, 2 * np.pi)
    sin_polar = np.sqrt(1.0 - cos_polar**2)
    direction = np.array([sin_polar * np.cos(azimuth), sin_polar * np.sin(azimuth), cos_polar])
    return np.asarray(center, dtype=float) + r * direction, random_rotation(rng)
