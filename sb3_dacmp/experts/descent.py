"""Forecast descent: a closed-loop arm expert that bends its joint path so that the bus is left
less turned (beyond the paper).

With zero angular momentum the attitude a free-floating arm leaves its bus in depends on the
joint-space path it takes, not on its speed. The attitude forecast (``task.attitude_forecast``)
is the bus attitude error a straight joint path from the present configuration to the goal
configuration would leave; its slope along each joint (``task.attitude_forecast_gradient``) says
which way a bend of the path lowers it. Each step this expert goes ``1/k`` of the way to the goal
configuration (``k`` steps left until ``arrive_steps``) and then sideways, down the slope taken at
that point, by the one of a few sizes (0 up to ``bend`` times three straight steps) that leaves
the lowest forecast — from the bus attitude measured now, so the bus torque's work is in it. After
``arrive_steps`` it servoes the flange to the target pose through the generalized Jacobian
(``GeneralizedJacobianArmExpert``): the goal configuration is the fixed-base solution for the
mount at reset, and the bus has moved and turned under the arm since. Its rates are held to the joint speed limit (the
direction kept), stopped at the joint ranges and projected away from contacts by the clearance
filter (``sb3_dacmp.shield.clearance_filter``), as the other experts do.

``benchmarks.forecast_descent`` runs the same rule kinematically, without bus torque, over an
evaluation's targets; ``descent_prior`` pairs it with the attitude PID on the bus, like the
paper's prior.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Sequence

import numpy as np

from envs.space_manipulator import collision, kernels, model, momentum, task
from envs.space_manipulator.kinematics import quat_to_matrix

from ..shield import clearance_filter
from .base import ExpertPolicy

CONTROL_DT = 0.1
VMAX = model.JOINT_VELOCITY_LIMIT
SIZES = (0.0, 0.125, 0.25, 0.5, 1.0)  # sideways steps tried, in units of ``bend`` x three straight steps
# estimate_speed: sums of older steps fade by this factor per step (about the last three count);
# below this speed the rule's rates are scaled up (above it, e.g. a joint briefly at its stop, not);
# the largest scale-up 1 / SPEED_FLOOR; steps commanding less joint motion than this (rad) are not fitted
SPEED_MEMORY, SPEED_DEADBAND, SPEED_FLOOR, SPEED_MIN_STEP = 0.7, 0.8, 0.25, 1e-3
# guard_steps: a repeated command is told from the last one where the two sent rates differ by more than
# this (rad/s) and the measured rate is nearer the older one than this fraction of its distance to the last
REPEAT_MIN_CHANGE, REPEAT_RATIO = 0.1, 0.25


def _sent(infos: Sequence[Mapping[str, Any]]) -> np.ndarray:
    """The rates the agents sent at the preceding step (n, 6), rad/s (``info["joint_velocity_sent"]``)."""
    return np.array([np.asarray(i["joint_velocity_sent"], float) for i in infos])


def segment_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The bus rotation (n, 3, 3) one straight joint segment a -> b leaves (zero momentum)."""
    return quat_to_matrix(momentum.straight_path_rotation(a, b, 2))


def descent_step(q: np.ndarray, goal: np.ndarray, bus_rot: np.ndarray, steps_left: np.ndarray, bend: float,
                 clearance: float = 0.0, engine: str = "numba", mass_scale: float = 1.0) -> np.ndarray:
    """The next joint configurations (n, 6) of the descent rule from ``q`` toward ``goal`` (both
    (n, 6)) with the bus at ``bus_rot`` (n, 3, 3) and ``steps_left`` (n,) >= 1 steps to arrive.
    ``clearance`` > 0 (m): a sideways candidate that brings a checked pair (link-link, link-bus)
    nearer than this, or nearer than it is now where it is nearer already (less 1 mm), is not
    taken (the straight step always may be). ``engine``: ``"numba"`` (the whole rule one compiled
    loop over the rows, ``sb3_dacmp.kernels.descent_step_batch``; the expert's) or ``"numpy"``
    (this function's NumPy body, the reference; the two agree to ~1e-9 rad, round-off amplified
    by the slope's finite difference). ``mass_scale``: the bus mass and inertia the forecast
    assumes, a multiple of nominal (compiled rule only)."""
    if engine not in ("numba", "numpy"):
        raise ValueError(f"engine must be 'numba' or 'numpy', got {engine!r}")
    if engine == "numpy" and mass_scale != 1.0:
        raise ValueError(f"the NumPy rule forecasts with the nominal bus; mass_scale={mass_scale!r} needs engine='numba'")
    if engine == "numba":
        from .. import kernels as compiled

        q = np.ascontiguousarray(q, dtype=np.float64)
        out = np.empty_like(q)
        compiled.descent_step_batch(q, np.ascontiguousarray(goal, dtype=np.float64), np.ascontiguousarray(bus_rot, dtype=np.float64),
                                    np.ascontiguousarray(steps_left, dtype=np.float64), float(bend), float(clearance), out,
                                    float(mass_scale))
        return out
    k = np.maximum(np.asarray(steps_left, float), 1.0)[:, None]
    base = q + (goal - q) / k
    out = base.copy()
    bending = k[:, 0] > 1
    if bend > 0 and bending.any():
        b, g, r, q0 = base[bending], goal[bending], bus_rot[bending], q[bending]
        slope = task.attitude_forecast_gradient(r @ segment_rotation(q0, b), b, g)
        unit = slope / np.maximum(np.linalg.norm(slope, axis=1, keepdims=True), 1e-12)
        size = np.linalg.norm(g - q0, axis=1, keepdims=True) / k[bending]
        best, pick = np.full(len(b), np.inf), b.copy()
        if clearance > 0:
            now = np.empty((len(b), collision.N_PAIRS))
            kernels.batch_clearances(np.ascontiguousarray(q0), now)
            floor = np.minimum(now, clearance) - 1e-3
        for s in SIZES:
            cand = b - (s * bend * 3.0) * size * unit
            fc = task.attitude_forecast(r @ segment_rotation(q0, cand), cand, g)
            better = fc < best - 1e-9
            if clearance > 0 and s > 0:
                near = np.empty((len(cand), collision.N_PAIRS))
                kernels.batch_clearances(np.ascontiguousarray(cand), near)
                better &= (near >= floor).all(1)
            best = np.where(better, fc, best)
            pick = np.where(better[:, None], cand, pick)
        out[bending] = pick
    return out


class ForecastDescentArmExpert(ExpertPolicy):
    """The forecast-descent arm (module docstring).

    :param arrive_steps: the step by which the path reaches the goal configuration (then a servo)
    :param bend: the largest sideways step, in units of three straight steps (0: the straight path)
    :param stop_distance: clearance (m) that no checked pair may close below within a step
    :param watch_distance: pairs closer than this (m) are checked each step
    :param clearance: a sideways step that brings a checked pair nearer than this (m), or nearer
        than it is where it is nearer already, is not taken (0: no such check; the clearance
        filter still acts on every rate)
    :param finish: after ``arrive_steps``: ``"servo"`` (the pose servo of the generalized-Jacobian
        expert, default) or ``"goal"`` (hold the goal configuration)
    :param track_goal: walk to the goal configuration of the target as the agents perceive it
        now (``info["observed_goal_joint_angles"]``: under a spinning target or a fading target
        observation error re-solved each step, where the env's observation carries the goal
        configuration) instead of the true target's reset solution (``info["goal_joint_angles"]``).
        On by default: the true target is what the agents cannot see under an observation error,
        and reading it was a leak. On 200 PyBullet episodes of development seed 1 (the shipped
        reference): spin 0.2 rad/s ASR 0.710 -> 0.740 (6 won, 0 lost, p = 0.03); position
        observation error 0.21 m 0.935 -> 0.825 (4 won, 26 lost): the prior no longer walks to a
        goal it could not know; nominal episodes unchanged (the observed goal is the goal there)
    :param mass_scale: the bus mass (and inertia) the rule's forecast assumes, as a multiple of
        the nominal 100 kg bus (default 1: the nominal bus)
    :param predict_stale: when the measured joint angles are a step old (an observation delay),
        act on the angles predicted from the preceding step's belief and the command executed
        since (``info["joint_velocity_command"]``, which the delay does not delay: the controller
        knows what it sent) instead of the stale ones, so that the rule, the clearance filter and
        the servo see where the arm is (``_predicted`` says how a stale step is told from a fresh
        one). On by default: on 200 PyBullet episodes of development evaluation seed 1 with every
        other observation stale (``obs_delay=0.5``) it took the shipped reference's contacts from
        0.475 to 0.005 of the episodes (SSR 0.515 -> 0.945), and its nominal episodes are the same
        to the bit (no fresh step is taken for a stale one); ``benchmarks/results/predict_stale/``.
    :param estimate_speed: estimate the arm's speed, the joint motion realised per commanded
        (``speed``: a least-squares ratio of the measured steps to ``info["joint_velocity_sent"]``
        x dt, over consecutive fresh measurements, old steps fading by ``SPEED_MEMORY`` per step),
        and where it is below ``SPEED_DEADBAND`` (an efficiency loss, not a joint at its stop) command
        the rule's rates divided by it (at most ``1 / SPEED_FLOOR`` times, within the speed limit),
        so that the arm arrives where and when the rule planned. On by default: on 200 PyBullet episodes
        of development seed 1 (the shipped reference) it took arm efficiency loss 50 % from ASR 0.50
        to 0.78 (56 won, 0 lost, no contact), left the nominal world the same to the episode and the
        paper's other seven points with the same ASR, SSR and contacts (the estimate stays inside
        the dead band there); held out (seed 2027) 0.47 -> 0.69;
        ``benchmarks/results/estimate_speed/``.
    :param guard_steps: once the episode has shown a command executed a step late (an action
        delay: the measured joint velocity much nearer the rate sent two steps ago than the last
        one; ``_repeats_seen``), the final rates keep the clearance for this many steps
        (``shield.clearance_filter``'s ``steps``) and also from where the preceding command,
        executed once more now, would leave the arm; 1: no guard. 2 by default: on 200 PyBullet
        episodes of development seed 1 (the shipped reference) with every second action the
        preceding one (``action_delay=0.5``) it took the episodes touching the spacecraft from 0.47
        to 0.165 (ASR 0.945 -> 0.955), and left the nominal and observation-delay worlds the same to
        the episode (it sees no repeat there); ``benchmarks/results/guard_steps/``.
    """

    agents = ("manipulator",)
    # where the arm was believed to be at the preceding step (predict_stale); the speed estimate's
    # sums (estimate_speed: realised . commanded, commanded . commanded) and its last fresh measurement
    # and the delay guard's count of repeated commands seen and the rate sent the step before
    state_attrs = ("last_q", "speed_fit", "fresh_q", "repeats", "sent_before")

    def __init__(self, n_envs: int = 1, arrive_steps: int = 30, bend: float = 0.4, stop_distance: float = 0.01,
                 watch_distance: float = 0.08, finish: str = "servo", clearance: float = 0.0, predict_stale: bool = True,
                 track_goal: bool = True, mass_scale: float = 1.0, estimate_speed: bool = True, guard_steps: int = 2):
        kwargs = dict(arrive_steps=arrive_steps, bend=bend, stop_distance=stop_distance, watch_distance=watch_distance,
                      finish=finish, clearance=clearance)
        super().__init__(n_envs, **kwargs, **({} if predict_stale is True else {"predict_stale": predict_stale}),
                         **({} if track_goal is True else {"track_goal": track_goal}),
                         **({} if mass_scale == 1.0 else {"mass_scale": mass_scale}),
                         **({} if estimate_speed is True else {"estimate_speed": estimate_speed}),
                         **({} if guard_steps == 2 else {"guard_steps": guard_steps}))
        if isinstance(guard_steps, bool) or not isinstance(guard_steps, (int, np.integer)) or guard_steps < 1:
            raise ValueError(f"guard_steps must be an integer >= 1, got {guard_steps!r}")
        self.guard_steps = int(guard_steps)
        if isinstance(mass_scale, bool) or not isinstance(mass_scale, (int, float)) or not (np.isfinite(mass_scale) and mass_scale > 0):
            raise ValueError(f"mass_scale must be a finite number > 0 (the bus mass as a multiple of nominal), got {mass_scale!r}")
        self.mass_scale = float(mass_scale)
        for name, v in (("predict_stale", predict_stale), ("track_goal", track_goal), ("estimate_speed", estimate_speed)):
            if not isinstance(v, bool):
                raise ValueError(f"{name} must be True or False, got {v!r}")
        self.track_goal = track_goal
        self.predict_stale = predict_stale
        self.estimate_speed = estimate_speed
        self.last_q = np.full((self.n_envs, 6), np.nan)
        self.speed_fit = np.zeros((self.n_envs, 2))
        self.fresh_q = np.full((self.n_envs, 6), np.nan)
        self.repeats = np.zeros(self.n_envs, int)
        self.sent_before = np.full((self.n_envs, 6), np.nan)
        self._stale = None  # this step's stale measurements (predict_stale), for the delay guard
        if not (np.isfinite(clearance) and clearance >= 0):
            raise ValueError(f"clearance must be a finite number >= 0 (m), got {clearance!r}")
        if finish not in ("servo", "goal"):
            raise ValueError(f"finish must be 'servo' or 'goal', got {finish!r}")
        if isinstance(arrive_steps, bool) or not isinstance(arrive_steps, (int, np.integer)) or arrive_steps < 1:
            raise ValueError(f"arrive_steps must be an integer >= 1, got {arrive_steps!r}")
        if not (np.isfinite(bend) and bend >= 0):
            raise ValueError(f"bend must be a finite number >= 0, got {bend!r}")
        if not (np.isfinite(stop_distance) and np.isfinite(watch_distance) and 0 < stop_distance < watch_distance):
            raise ValueError(f"need 0 < stop_distance < watch_distance (m), got {stop_distance!r}, {watch_distance!r}")
        self.arrive_steps, self.bend = int(arrive_steps), float(bend)
        self.stop_distance, self.watch_distance = float(stop_distance), float(watch_distance)
        self.finish, self.clearance = finish, float(clearance)
        from .gjm import GeneralizedJacobianArmExpert

        self.servo = GeneralizedJacobianArmExpert(n_envs, stop_distance=stop_distance, watch_distance=watch_distance)

    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        self.status[env_index] = {"status": "descent" if info.get("goal_joint_angles") is not None else "no_goal",
                                  "planning_time": 0.0}
        self.last_q[env_index] = np.nan
        self.speed_fit[env_index] = 0.0
        self.fresh_q[env_index] = np.nan
        self.repeats[env_index] = 0
        self.sent_before[env_index] = np.nan

    def set_state(self, state: Mapping[str, Any]) -> None:
        nothing = {"last_q": np.full((self.n_envs, 6), np.nan), "speed_fit": np.zeros((self.n_envs, 2)),
                   "fresh_q": np.full((self.n_envs, 6), np.nan), "repeats": np.zeros(self.n_envs, int),
                   "sent_before": np.full((self.n_envs, 6), np.nan)}
        # a checkpoint from before predict_stale or estimate_speed: nothing measured yet
        super().set_state({**{k: v for k, v in nothing.items() if k not in state}, **state})

    @property
    def speed(self) -> np.ndarray:
        """The estimated arm speed (n,): joint motion realised per commanded, 1 where nothing has
        been measured yet (``estimate_speed``)."""
        num, den = self.speed_fit[:, 0], self.speed_fit[:, 1]
        return np.where(den > 0, num / np.where(den > 0, den, 1.0), 1.0)

    def _speed_gain(self) -> np.ndarray:
        """What the rule's rates are multiplied by (n,): 1 / speed where it is below the dead band."""
        if not self.estimate_speed:
            return np.ones(self.n_envs)
        v = self.speed
        return np.where(v < SPEED_DEADBAND, 1.0 / np.maximum(v, SPEED_FLOOR), 1.0)

    def _fit_speed(self, q: np.ndarray, sent: np.ndarray, infos: Sequence[Mapping[str, Any]], fresh: np.ndarray) -> None:
        """Add this step to the speed estimate where it and the preceding one were measured fresh:
        the joint motion measured against the one sent (``info["joint_velocity_sent"]`` x dt, what
        the controller knows it commanded), joints stopped at their range left out."""
        free = ~np.array([np.asarray(i["joint_limited"], bool) for i in infos])
        step = np.where(free, sent * CONTROL_DT, 0.0)
        pair = fresh & ~np.isnan(self.fresh_q).any(1) & (np.linalg.norm(step, axis=1) > SPEED_MIN_STEP)
        moved = np.where(pair[:, None] & free, q - self.fresh_q, 0.0)
        new = np.stack([(moved * step).sum(1), np.where(pair, (step * step).sum(1), 0.0)], 1)
        self.speed_fit = np.where(pair[:, None], SPEED_MEMORY * self.speed_fit + new, self.speed_fit)
        self.fresh_q = np.where(fresh[:, None], q, np.nan)

    def _predicted(self, infos: Sequence[Mapping[str, Any]]) -> Sequence[Mapping[str, Any]]:
        """``infos`` with stale joint angles replaced by their prediction (``predict_stale``).

        ``last_q`` holds where the arm was believed to be at the preceding step; the command it
        executed since (``joint_velocity_command``) predicts where it is now. A measurement nearer
        to the preceding belief than to that prediction is the preceding step's (stale; under the
        env's delay model it is then exactly the preceding step's angles), and the prediction is
        used; else the measurement (fresh) is. This holds through runs of delayed steps, where a
        stale measurement is one step behind at each step."""
        q = np.array([np.asarray(i["joint_angles"], float) for i in infos])
        cmd = np.array([np.asarray(i["joint_velocity_command"], float) for i in infos])
        pred = self.last_q + cmd * CONTROL_DT
        known = ~np.isnan(self.last_q).any(1)
        stale = known & (np.linalg.norm(q - self.last_q, axis=1) < np.linalg.norm(q - pred, axis=1))
        self.last_q = np.where(stale[:, None], pred, q)
        self._stale = stale
        if not stale.any():
            return infos
        out = list(infos)
        for k in np.flatnonzero(stale):
            out[k] = {**infos[k], "joint_angles": pred[k]}
        return out

    def joint_rates_batch(self, infos: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """Joint velocities (n, 6), rad/s, for a batch of envs (0 where the target has no goal
        configuration)."""
        if self.predict_stale:
            infos = self._predicted(infos)
        q = np.array([np.asarray(i["joint_angles"], float) for i in infos])
        sent = _sent(infos) if self.estimate_speed or self.guard_steps > 1 else None
        if self.estimate_speed:  # on the fresh measurements (stale rows are left out, so their predictions do not count)
            self._fit_speed(q, sent, infos, ~self._stale if self.predict_stale else np.ones(len(q), bool))
        key = "observed_goal_joint_angles" if self.track_goal else "goal_joint_angles"
        known = np.array([i.get(key, i.get("goal_joint_angles")) is not None for i in infos])
        qdot = np.zeros_like(q)
        late = np.array([int(i["step"]) >= self.arrive_steps for i in infos])
        servo = late if self.finish == "servo" else np.zeros_like(late)
        known &= ~servo
        if known.any():
            goal = np.array([np.asarray(i.get(key, i.get("goal_joint_angles")), float) for i, k in zip(infos, known) if k])
            bus_rot = quat_to_matrix(np.array([np.asarray(i["base_quat"], float) for i, k in zip(infos, known) if k]))
            left = np.array([self.arrive_steps - int(i["step"]) for i, k in zip(infos, known) if k])
            nxt = descent_step(q[known], goal, bus_rot, left, self.bend, self.clearance, mass_scale=self.mass_scale)
            qdot[known] = (nxt - q[known]) / CONTROL_DT
        peak = np.abs(qdot).max(1)
        fast = peak > VMAX
        qdot[fast] *= (VMAX / peak[fast])[:, None]  # the same direction, at the speed limit
        q_next = q + qdot * CONTROL_DT
        over = np.abs(q_next) > model.JOINT_LIMITS
        qdot = np.where(over, (np.sign(q_next) * model.JOINT_LIMITS - q) / CONTROL_DT, qdot)
        qdot, _ = clearance_filter(q, qdot, self.stop_distance, self.watch_distance, respect_limits=True)
        if servo.any():  # the pose servo, with its own limits and clearance filter
            qdot[servo] = self.servo.joint_rates_batch([i for i, s in zip(infos, servo) if s])[0]
        gain = self._speed_gain()
        slow = gain != 1.0
        if slow.any():  # rates the slowed arm realises: the rule's divided by its speed, within the limit
            qdot[slow] *= gain[slow, None]
            peak = np.abs(qdot[slow]).max(1)
            qdot[slow] *= np.minimum(1.0, VMAX / np.maximum(peak, 1e-12))[:, None]
        if self.guard_steps > 1:
            guard = self._repeats_seen(sent, infos)
            if guard.any():  # safe for guard_steps steps, and from where the preceding command, executed once more now, leaves the arm
                sent, here, rates = sent[guard], q[guard], qdot[guard]
                for _ in range(2):
                    rates, _ = clearance_filter(here + sent * CONTROL_DT, rates, self.stop_distance, self.watch_distance, respect_limits=True)
                    rates, _ = clearance_filter(here, rates, self.stop_distance, self.watch_distance, respect_limits=True, steps=self.guard_steps)
                qdot[guard] = rates
        return qdot

    def _repeats_seen(self, sent: np.ndarray, infos: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """Envs (n,) whose episode has shown an executed command that was the preceding one (an
        action delay): a fresh measured joint velocity much nearer the rate sent two steps ago than
        the one sent last (both at the arm's estimated speed), where the two differ."""
        measured = np.array([np.asarray(i["joint_velocities"], float) for i in infos])
        fresh = ~self._stale if self._stale is not None else np.ones(len(infos), bool)
        before = self.sent_before
        known = fresh & ~np.isnan(before).any(1) & (np.linalg.norm(sent - before, axis=1) > REPEAT_MIN_CHANGE)
        speed = self.speed[:, None] if self.estimate_speed else 1.0
        to_old = np.linalg.norm(measured - speed * np.nan_to_num(before), axis=1)
        seen = known & (to_old < REPEAT_RATIO * np.linalg.norm(measured - speed * sent, axis=1))
        self.repeats = self.repeats + seen
        self.sent_before = sent
        return self.repeats > 0

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        return {"manipulator": self.joint_rates_batch(infos) / VMAX}


#: ``--expert descent-clear``: wider bends that keep 15 mm from contacts (chosen on 128 momentum
#: episodes of evaluation seed 0 among bends 0.4-1.2 and clearances 0.01-0.05; the research log)
CLEAR = {"bend": 1.0, "clearance": 0.015}


def descent_prior(n_envs: int = 1, **descent_kwargs: Any):
    """The forecast-descent arm with the attitude PID on the bus (``expert={"class":
    "sb3_dacmp.experts.descent_prior"}``, ``--expert descent``; with ``**CLEAR``, ``--expert
    descent-clear``)."""
    from .composite import CompositeExpert
    from .pid import PIDExpert

    return CompositeExpert(n_envs, experts={"manipulator": ForecastDescentArmExpert(n_envs, **descent_kwargs), "base": PIDExpert(n_envs)})
