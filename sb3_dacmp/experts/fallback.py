"""The trajectory optimiser as a fallback for the episodes the rule itself flags as hard.

The shipped reference's nominal failures sit, most of them, on goals whose straight joint path
would leave the bus turned: at reset the rule's own forecast (``momentum.straight_path_attitude``
of the goal configuration the env chose, nominal mass) already says which. On 300 PyBullet
episodes of development seed 1 (``benchmarks/results/hybrid/``), the 23 episodes (7.7 %) whose
forecast is 0.07 rad or more held 11 of the reference's 16 failures; the optimiser
(:mod:`sb3_dacmp.experts.trajopt`) solves such targets, at seconds per episode. So a deployment
can hand only those episodes to it and keep the learned system's per-step cost on the others.

:class:`OptimiserFallback` does the selection and the planning; the evaluation's model actor
(``sb3_dacmp.evaluation.ModelActor(fallback=...)``) asks it at every reset and lets it replace
both agents' actions of a handed-over episode. It is a deployment option, not part of a learned
model: nothing here trains.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np

from ..checks import check_int


MOTION_ACTIONS = ("hand_back", "replan", "replan_turn")  # what follows a handed-over episode's target moving (OptimiserFallback)
# watch_step: a bus-mass estimate whose fit leaves more than this share of the arm's momentum unexplained (a torque that
# nothing measured acted, e.g. a disturbance impulse) is not acted on; measured misfits: < 0.01 where the bus mass
# alone is off (PyBullet, -50 % to +30 %), 0.1-0.6 under the 10 N m pulse (tests/test_bus_mass.py)
MASS_MISFIT_LIMIT = 0.05
MASS_STEP = 0.125  # the optimiser plans for the estimate rounded to this (one solver build per scale and horizon)


class OptimiserFallback:
    """Per env: at each reset, whether the episode goes to the trajectory optimiser, and then its actions.

    :param n_envs: envs it serves
    :param gate: an episode whose goal configuration's straight joint path from the start would turn
        the bus by ``gate`` rad or more (``momentum.straight_path_attitude``, nominal mass, the goal
        the agents see: ``info["observed_goal_joint_angles"]`` where published) is handed over; an
        episode with no goal configuration (no collision-free IK solution) is handed over too
    :param replan_every: the optimiser's receding horizon (``TrajOptExpert(replan_every=...)``; 0:
        the reset's plan open loop)
    :param target_tolerance: None (default): a handed-over episode's plan aims at the target as
        observed at reset, to its end; a tolerance (m for the position, rad for the orientation): once
        the target the agents observe has left the one the plan aims at by more than that (a spinning
        target, a fading observation error), ``on_target_motion`` says what follows. A target that
        stays put never triggers it, so the nominal world's episodes are those of ``None``
    :param on_target_motion: ``"hand_back"`` (default): the episode goes back to the model, closed
        loop, for its remaining steps; ``"replan"``: the optimiser re-solves from the measured state
        to the target as observed now, taking it to keep turning at the rate the observations since
        reset show (over up to the last 5 steps), and the plan then aims at that course (checked
        against it from then on); ``"replan_turn"``: a target that turned is re-solved so, one whose
        position moved goes back to the model (the re-solve has a model of a target's turn, none of
        a drift: a target seen off by an error that fades, one that translates)
    :param check_replans: with a re-solving ``on_target_motion`` or ``watch_step``: each re-solved plan is first run on
        the momentum model with contacts (``trajopt.check_plan``), and one that touches the bus, a
        panel or the arm itself goes back to the model instead (default True)
    :param watch_step: 0 (default): off; K >= 1: at step K of every episode the world the optimiser
        plans for is checked against what the steps so far show: the bus mass
        (:class:`sb3_dacmp.experts.bus_mass.BusMassEstimator`: the angular momentum the measured
        rates imply against the one the delivered torques left; used where its fit holds, misfit <=
        ``MASS_MISFIT_LIMIT``) and the arm's speed (the measured joint rates against the ones sent, a
        least-squares ratio, :func:`arm_speed_of`). Where either is off nominal by more than
        ``watch_tolerance``, the episode is re-judged for that world (the mass rounded to
        ``MASS_STEP``): one handed over at reset is re-solved from the measured state for it (its
        reset plan was made for the nominal one); one kept is handed over late, planned from step K
        for it, where the gate's forecast taken with that bus (the straight path from the reset
        configuration to the goal) reaches ``late_gate``. A world within tolerance is untouched
    :param watch_tolerance: the factor by which an estimate must be off nominal, as a fraction
        (default 0.25: below 1 / 1.25 or above 1.25); only with ``watch_step``
    :param late_gate: the late hand-over's gate (rad; None: ``gate``; 0: every kept episode of an
        off-nominal world is handed over); only with ``watch_step``
    :param trajopt_kwargs: the rest of :class:`sb3_dacmp.experts.trajopt.TrajOptExpert`'s keywords
    """

    def __init__(self, n_envs: int = 1, gate: float = 0.07, replan_every: int = 0, target_tolerance: Optional[float] = None,
                 on_target_motion: str = "hand_back", check_replans: bool = True, watch_step: int = 0,
                 watch_tolerance: Optional[float] = None, late_gate: Optional[float] = None, **trajopt_kwargs: Any):
        self.n_envs = check_int("n_envs", n_envs, minimum=1)
        if isinstance(gate, bool) or not isinstance(gate, (int, float)) or not np.isfinite(gate) or gate < 0:
            raise ValueError(f"gate must be a bus rotation in rad, >= 0 (0 hands every episode over), got {gate!r}")
        self.gate = float(gate)
        self.replan_every = check_int("replan_every", replan_every, minimum=0)
        if target_tolerance is not None and (isinstance(target_tolerance, bool) or not isinstance(target_tolerance, (int, float))
                                             or not np.isfinite(target_tolerance) or target_tolerance <= 0):
            raise ValueError(f"target_tolerance must be None or a tolerance > 0 (m / rad), got {target_tolerance!r}")
        self.target_tolerance = None if target_tolerance is None else float(target_tolerance)
        if on_target_motion not in MOTION_ACTIONS:
            raise ValueError(f"on_target_motion must be one of {MOTION_ACTIONS}, got {on_target_motion!r}")
        if on_target_motion != "hand_back" and target_tolerance is None:
            raise ValueError("on_target_motion needs target_tolerance (the motion that triggers it)")
        if on_target_motion != "hand_back" and self.replan_every:
            raise ValueError(f"on_target_motion={on_target_motion!r} re-solves on the target's course; with replan_every the periodic "
                             "re-solves would aim at a still target: use one or the other")
        self.on_target_motion = on_target_motion
        if not isinstance(check_replans, (bool, np.bool_)):
            raise ValueError(f"check_replans must be True or False, got {check_replans!r}")
        from .trajopt import EPISODE_STEPS

        steps = trajopt_kwargs.get("episode_steps", EPISODE_STEPS)
        self.watch_step = check_int("watch_step", watch_step, minimum=0, maximum=max(int(steps) - 1, 0),
                                    note="the step at which the bus mass and the arm's speed are estimated, 0: off")
        if not self.watch_step and (watch_tolerance is not None or late_gate is not None):
            raise ValueError("watch_tolerance and late_gate have no effect without watch_step")
        if self.watch_step and self.replan_every:
            raise ValueError("watch_step re-solves for the estimated world; with replan_every the periodic re-solves would plan "
                             "for the nominal one: use one or the other")
        tol = 0.25 if watch_tolerance is None else watch_tolerance
        if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not np.isfinite(tol) or tol <= 0:
            raise ValueError(f"watch_tolerance must be a fraction > 0 (how far off nominal an estimate must be), got {watch_tolerance!r}")
        self.watch_tolerance = float(tol)
        if late_gate is not None and (isinstance(late_gate, bool) or not isinstance(late_gate, (int, float))
                                      or not np.isfinite(late_gate) or late_gate < 0):
            raise ValueError(f"late_gate must be None (the gate) or a bus rotation in rad, >= 0, got {late_gate!r}")
        self.late_gate = None if late_gate is None else float(late_gate)
        if not check_replans and on_target_motion == "hand_back" and not self.watch_step:
            raise ValueError("check_replans=False has no effect without a re-solving on_target_motion or watch_step")
        self.check_replans = bool(check_replans)
        import inspect

        from .trajopt import TrajOptExpert  # CasADi itself is imported only when the expert is built

        accepted = set(inspect.signature(TrajOptExpert.__init__).parameters) - {"self", "n_envs", "replan_every"}
        unknown = sorted(set(trajopt_kwargs) - accepted)
        if unknown:
            raise ValueError(f"OptimiserFallback got unknown keyword(s) {unknown}; it takes gate, replan_every, "
                             f"target_tolerance, on_target_motion and TrajOptExpert's {sorted(accepted)}")
        self.trajopt_kwargs = dict(trajopt_kwargs)
        self.handed = np.zeros(self.n_envs, bool)  # handed over at reset
        self.active = np.zeros(self.n_envs, bool)  # the optimiser acts now (handed over, not handed back)
        self.forecast = np.full(self.n_envs, np.nan)
        self.back_step = np.full(self.n_envs, -1)  # the step at which the episode went back to the model
        self.motion_replans = np.zeros(self.n_envs, int)
        # watch_step: the estimates (nan before step K), the mass fit's misfit, the step of a late
        # hand-over (-1: none), whether a reset plan was re-solved for the estimated world, the reset
        # info the late gate forecasts from, and the speed fit's sums (measured . sent, sent . sent)
        self.mass_estimate = np.full(self.n_envs, np.nan)
        self.mass_misfit = np.full(self.n_envs, np.nan)
        self.speed_estimate = np.full(self.n_envs, np.nan)
        self.late_step = np.full(self.n_envs, -1)
        self.watch_replanned = np.zeros(self.n_envs, bool)
        self._start: list = [None] * self.n_envs
        self._speed_sums = np.zeros((self.n_envs, 2))
        self._estimator = None
        if self.watch_step:
            from .bus_mass import BusMassEstimator

            self._estimator = BusMassEstimator(self.n_envs)
        # the target the plan aims at: (position, rotation, the step it was seen, its rate of turn (3,) rad/s)
        self._planned_for: list = [None] * self.n_envs
        # observed target rotations of a watched episode, one per step while the optimiser acts (so its
        # length is the step)
        self._seen: list = [[] for _ in range(self.n_envs)]
        self._expert = None

    @property
    def expert(self):
        """The trajectory-optimisation expert, built on first use (CasADi builds its solver then)."""
        if self._expert is None:
            from .trajopt import TrajOptExpert

            self._expert = TrajOptExpert(self.n_envs, replan_every=self.replan_every, **self.trajopt_kwargs)
        return self._expert

    def config(self) -> Dict[str, Any]:
        motion = {} if self.target_tolerance is None else {"target_tolerance": self.target_tolerance,
                                                            "on_target_motion": self.on_target_motion}
        if not self.check_replans:
            motion["check_replans"] = False
        if self.watch_step:
            motion.update(watch_step=self.watch_step, watch_tolerance=self.watch_tolerance, late_gate=self.late_gate)
        return {"gate": self.gate, "replan_every": self.replan_every, **motion, **self.trajopt_kwargs}

    @staticmethod
    def forecast_of(info: Mapping[str, Any], mass_scale: float = 1.0) -> float:
        """The straight-path bus rotation (rad) of the episode's goal as the agents see it (a bus of
        ``mass_scale`` times nominal); inf without a goal."""
        from envs.space_manipulator import momentum

        goal = info.get("observed_goal_joint_angles")
        if goal is None:
            goal = info.get("goal_joint_angles")
        if goal is None:
            return float("inf")
        return float(momentum.attitude_costs(np.asarray(info["joint_angles"], float), np.asarray(goal, float)[None], mass_scale)[0])

    def reset(self, env_index: int, info: Mapping[str, Any]) -> bool:
        """Decide env ``env_index``'s new episode; plan it if it is handed over. Returns whether it is."""
        if not 0 <= env_index < self.n_envs:
            raise ValueError(f"env_index must be in [0, {self.n_envs}), got {env_index}")
        self.forecast[env_index] = self.forecast_of(info)
        self.active[env_index] = self.handed[env_index] = self.forecast[env_index] >= self.gate
        self.back_step[env_index], self.motion_replans[env_index] = -1, 0
        self._seen[env_index] = []
        self.mass_estimate[env_index] = self.mass_misfit[env_index] = self.speed_estimate[env_index] = np.nan
        self.late_step[env_index], self.watch_replanned[env_index] = -1, False
        if self._estimator is not None:
            self._estimator.reset(env_index, info)
            self._start[env_index] = info
            self._speed_sums[env_index] = 0.0
        if self.active[env_index]:
            self.expert.reset(env_index, info)
            self._planned_for[env_index] = (*_observed_target(info), 0, np.zeros(3))
        elif self._expert is not None:
            self._expert.plans[env_index] = None  # its previous episode's plan must not act again
        return bool(self.active[env_index])

    def status(self, env_index: int) -> Dict[str, Any]:
        """What the episode's record keeps: handed over or not, the forecast, the optimiser's planning time."""
        out: Dict[str, Any] = {"fallback": bool(self.handed[env_index]), "fallback_forecast": float(self.forecast[env_index])}
        if self.watch_step:
            est, speed = self.mass_estimate[env_index], self.speed_estimate[env_index]
            out.update(fallback_mass_estimate=None if np.isnan(est) else float(est),
                       fallback_mass_misfit=None if np.isnan(est) else float(self.mass_misfit[env_index]),
                       fallback_speed_estimate=None if np.isnan(speed) else float(speed),
                       fallback_late=None if self.late_step[env_index] < 0 else int(self.late_step[env_index]),
                       fallback_watch_replan=bool(self.watch_replanned[env_index]))
        if self.handed[env_index] or self.late_step[env_index] >= 0:
            st = self.expert.status[env_index]
            out.update(fallback_planning_time=float(st.get("planning_time", 0.0)), fallback_plan=st.get("status"))
            if self.target_tolerance is not None:
                out["fallback_handed_back"] = None if self.back_step[env_index] < 0 else int(self.back_step[env_index])
            if self.target_tolerance is not None and self.on_target_motion != "hand_back":
                out["fallback_motion_replans"] = int(self.motion_replans[env_index])
        return out

    def _give_back(self, i: int, k: int) -> None:
        """Env ``i``'s episode goes back to the model at step ``k``; the optimiser no longer acts in it."""
        self.active[i] = False
        self.back_step[i] = k
        self.expert.plans[i] = None

    def _watch_target(self, infos: Sequence[Mapping[str, Any]]) -> None:
        """The active episodes whose observed target left the course the plan aims at: handed back or re-planned."""
        from envs.space_manipulator.kinematics import rotation_angle, rotation_log

        from .trajopt import CONTROL_DT, turned_course

        for i in np.flatnonzero(self.active):
            pos, rot = _observed_target(infos[i])
            k = int(infos[i]["step"])
            self._seen[i].append(rot)
            pos0, rot0, k0, spin0 = self._planned_for[i]
            expected = turned_course(rot0, spin0, k - k0, 1)[0]
            shifted = np.linalg.norm(pos - pos0) > self.target_tolerance
            if not shifted and rotation_angle(expected.T @ rot) <= self.target_tolerance:
                continue
            if self.on_target_motion == "hand_back" or (shifted and self.on_target_motion == "replan_turn"):
                self._give_back(i, k)
                continue
            plan = self.expert.plans[i]
            if plan is None or k >= len(plan):
                continue  # the plan has run out: nothing left to re-solve
            m = min(len(self._seen[i]) - 1, 5)  # the rotations seen while the optimiser acted, this step's last
            spin = rotation_log(rot @ self._seen[i][-1 - m].T) / (m * CONTROL_DT) if m else np.zeros(3)
            self.expert._replan(i, infos[i], k, spin=spin)  # for the bus and arm its plan was made for
            self.motion_replans[i] += 1
            self._planned_for[i] = (pos, rot, k, spin)
            self._check_replan(i, infos[i], k, pos, rot, self.expert.status[i].get("mass_scale", 1.0))

    def _check_replan(self, i: int, info: Mapping[str, Any], k: int, pos: np.ndarray, rot: np.ndarray, mass: float) -> None:
        """With ``check_replans``: env ``i``'s re-solved plan run from step ``k`` on the momentum model
        with contacts (a bus of ``mass``); one that touches is not executed, the episode goes back to the model."""
        from .trajopt import check_plan, state_from_info

        if self.check_replans and self.expert.plans[i] is not None:
            x0, com0 = state_from_info(info, mass)
            if check_plan(x0, com0, self.expert.plans[i][k:], pos, rot, mass_scale=mass)["collision"]:
                self._give_back(i, k)

    def _watch_world(self, infos: Sequence[Mapping[str, Any]]) -> None:
        """Record each episode's steps up to ``watch_step``; at that step, estimate its bus mass and arm
        speed and act on them."""
        for i, info in enumerate(infos):
            k = int(info["step"])
            if not 1 <= k <= self.watch_step:
                continue
            self._estimator.observe(i, info)
            sent, measured = np.asarray(info["joint_velocity_sent"], float), np.asarray(info["joint_velocities"], float)
            self._speed_sums[i] += (measured @ sent, sent @ sent)
            if k < self.watch_step:
                continue
            est, misfit = self._estimator.estimate(i)
            self.mass_estimate[i], self.mass_misfit[i] = est, misfit
            self.speed_estimate[i] = speed = arm_speed_of(self._speed_sums[i])
            band = np.log1p(self.watch_tolerance)
            mass = max(MASS_STEP, round(est / MASS_STEP) * MASS_STEP) if misfit <= MASS_MISFIT_LIMIT and abs(np.log(est)) > band else 1.0
            speed = speed if np.isfinite(speed) and speed > 0 and abs(np.log(speed)) > band else 1.0
            if (mass, speed) == (1.0, 1.0):
                continue  # near enough nominal (or a mass fit that does not hold)
            if self.active[i]:  # handed over at reset, planned for the nominal world: re-solved for this one
                spin = self._planned_for[i][3]
                self.expert._replan(i, info, k, spin=spin if np.any(spin) else None, mass_scale=mass, arm_speed=speed)
                self.watch_replanned[i] = True
                pos, rot = _observed_target(info)
                self._planned_for[i] = (pos, rot, k, spin)
                self._check_replan(i, info, k, pos, rot, mass)
            elif self.back_step[i] < 0:
                gate = self.gate if self.late_gate is None else self.late_gate
                if self.forecast_of(self._start[i], mass) >= gate:
                    self.expert.plan_from(i, info, k, mass, speed)
                    self.active[i] = True
                    self.late_step[i] = k
                    self._planned_for[i] = (*_observed_target(info), k, np.zeros(3))
                    self._seen[i] = []

    def override(self, actions: Dict[str, np.ndarray], infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        """``actions`` ({agent: (n_envs, dim)}) with the handed-over envs' rows the optimiser's."""
        if self.watch_step:
            self._watch_world(infos)
        if self.target_tolerance is not None and self.active.any():
            self._watch_target(infos)
        if not self.active.any():
            return actions
        planned = self.expert.act(infos)
        # float64 like the optimiser's own (a float32 policy's array would round its plan)
        out = {a: np.array(v, dtype=np.result_type(v, np.float64)) for a, v in actions.items()}
        for agent, rows in planned.items():
            if agent not in out:
                raise ValueError(f"the optimiser plans for {agent!r}; the model's actions have {sorted(out)}")
            out[agent][self.active] = rows[self.active]
        return out

    def close(self) -> None:
        if self._expert is not None:
            self._expert.close()


def arm_speed_of(sums: np.ndarray) -> float:
    """The arm's speed, the share of the commanded joint rates it realises, from the sums
    (measured . sent, sent . sent) over the steps watched (a least-squares ratio); nan where
    nothing was sent."""
    return float(sums[0] / sums[1]) if sums[1] > 0 else float("nan")


def _observed_target(info: Mapping[str, Any]):
    from envs.space_manipulator.kinematics import quat_to_matrix

    return np.asarray(info["observed_target_pos"], float), quat_to_matrix(np.asarray(info["observed_target_quat"], float))


def add_fallback_flags(parser, gate_help: str) -> None:
    """The commands' fallback flags (``--fallback-gate`` with ``gate_help``, the rest shared); read them back with
    :func:`fallback_from_flags`."""
    parser.add_argument("--fallback-gate", type=float, default=None, metavar="RAD", help=gate_help)
    parser.add_argument("--fallback-replan-every", type=int, default=0, metavar="K",
                        help="with --fallback-gate: the optimiser re-solves from the measured state every K steps (0: open loop)")
    parser.add_argument("--fallback-target-tolerance", type=float, default=None, metavar="TOL",
                        help="with --fallback-gate: once a handed-over episode's observed target leaves the one its plan "
                             "aims at by more than TOL (m / rad), --fallback-on-target-motion follows")
    parser.add_argument("--fallback-on-target-motion", choices=MOTION_ACTIONS, default=None,
                        help="with --fallback-target-tolerance: the episode goes back to the model (hand_back, default) or "
                             "the optimiser re-solves to the target's observed course (replan; replan_turn: only where it turned, "
                             "handed back where its position moved)")
    parser.add_argument("--fallback-watch-step", type=int, default=0, metavar="K",
                        help="with --fallback-gate: at step K of every episode, estimate the bus mass and the arm's speed; where "
                             "either is off nominal, re-solve a handed episode for that world and hand a kept one over late where "
                             "the gate's forecast for that bus reaches --fallback-late-gate (0: off)")
    parser.add_argument("--fallback-watch-tolerance", type=float, default=None, metavar="F",
                        help="with --fallback-watch-step: how far off nominal an estimate must be, a fraction (default 0.25)")
    parser.add_argument("--fallback-late-gate", type=float, default=None, metavar="RAD",
                        help="with --fallback-watch-step: the late hand-over's gate (default: --fallback-gate; 0: every kept episode)")


def fallback_from_args(args) -> Optional[Dict[str, Any]]:
    """:func:`fallback_from_flags` of a namespace parsed with :func:`add_fallback_flags`."""
    return fallback_from_flags(args.fallback_gate, args.fallback_replan_every, args.fallback_target_tolerance,
                               args.fallback_on_target_motion, args.fallback_watch_step, args.fallback_watch_tolerance,
                               args.fallback_late_gate)


def fallback_from_flags(gate: Optional[float], replan_every: int = 0, target_tolerance: Optional[float] = None,
                        on_target_motion: Optional[str] = None, watch_step: int = 0, watch_tolerance: Optional[float] = None,
                        late_gate: Optional[float] = None) -> Optional[Dict[str, Any]]:
    """The commands' ``--fallback-gate`` / ``--fallback-replan-every`` / ``--fallback-target-tolerance`` /
    ``--fallback-on-target-motion`` / ``--fallback-watch-step`` / ``--fallback-watch-tolerance`` /
    ``--fallback-late-gate`` as checked keywords (None: no fallback)."""
    if gate is None:
        for flag, value, unset in (("--fallback-replan-every", replan_every, 0), ("--fallback-target-tolerance", target_tolerance, None),
                                   ("--fallback-on-target-motion", on_target_motion, None), ("--fallback-watch-step", watch_step, 0),
                                   ("--fallback-watch-tolerance", watch_tolerance, None), ("--fallback-late-gate", late_gate, None)):
            if value != unset:
                raise ValueError(f"{flag} needs --fallback-gate")
        return None
    if not watch_step:
        for flag, value in (("--fallback-watch-tolerance", watch_tolerance), ("--fallback-late-gate", late_gate)):
            if value is not None:
                raise ValueError(f"{flag} needs --fallback-watch-step")
    motion = {} if on_target_motion is None else {"on_target_motion": on_target_motion}
    watch = {} if not watch_step else {"watch_step": watch_step, "watch_tolerance": watch_tolerance, "late_gate": late_gate}
    return OptimiserFallback(1, gate=gate, replan_every=replan_every, target_tolerance=target_tolerance, **motion, **watch).config()


def make_fallback(spec: Optional[Mapping[str, Any]], n_envs: int) -> Optional[OptimiserFallback]:
    """An :class:`OptimiserFallback` from its ``config()`` (None: none)."""
    if spec is None:
        return None
    if not isinstance(spec, Mapping):
        raise ValueError(f"fallback must be None or a mapping of OptimiserFallback's keywords, got {spec!r}")
    return OptimiserFallback(n_envs, **dict(spec))
