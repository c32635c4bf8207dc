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


class OptimiserFallback:
    """Per env: at each reset, whether the episode goes to the trajectory optimiser, and then its actions.

    :param n_envs: envs it serves
    :param gate: an episode whose goal configuration's straight joint path from the start would turn
        the bus by ``gate`` rad or more (``momentum.straight_path_attitude``, nominal mass, the goal
        the agents see: ``info["observed_goal_joint_angles"]`` where published) is handed over; an
        episode with no goal configuration (no collision-free IK solution) is handed over too
    :param replan_every: the optimiser's receding horizon (``TrajOptExpert(replan_every=...)``; 0:
        the reset's plan open loop)
    :param hand_back_target: None (default): a handed-over episode stays the optimiser's to its end; a
        tolerance (m for the position, rad for the orientation): once the target the agents observe
        has moved from the one the plan was made for by more than that (a spinning target, a fading
        observation error), the episode goes back to the model, closed loop, for its remaining
        steps — the plan aims at a target that is no longer where it was. A target that stays put
        never hands back, so the nominal world's episodes are those of ``hand_back_target=None``
    :param trajopt_kwargs: the rest of :class:`sb3_dacmp.experts.trajopt.TrajOptExpert`'s keywords
    """

    def __init__(self, n_envs: int = 1, gate: float = 0.07, replan_every: int = 0, hand_back_target: Optional[float] = None,
                 **trajopt_kwargs: Any):
        self.n_envs = check_int("n_envs", n_envs, minimum=1)
        if isinstance(gate, bool) or not isinstance(gate, (int, float)) or not np.isfinite(gate) or gate < 0:
            raise ValueError(f"gate must be a bus rotation in rad, >= 0 (0 hands every episode over), got {gate!r}")
        self.gate = float(gate)
        self.replan_every = check_int("replan_every", replan_every, minimum=0)
        if hand_back_target is not None and (isinstance(hand_back_target, bool) or not isinstance(hand_back_target, (int, float))
                                             or not np.isfinite(hand_back_target) or hand_back_target <= 0):
            raise ValueError(f"hand_back_target must be None or a tolerance > 0 (m / rad), got {hand_back_target!r}")
        self.hand_back_target = None if hand_back_target is None else float(hand_back_target)
        import inspect

        from .trajopt import TrajOptExpert  # CasADi itself is imported only when the expert is built

        accepted = set(inspect.signature(TrajOptExpert.__init__).parameters) - {"self", "n_envs", "replan_every"}
        unknown = sorted(set(trajopt_kwargs) - accepted)
        if unknown:
            raise ValueError(f"OptimiserFallback got unknown keyword(s) {unknown}; it takes gate, replan_every, "
                             f"hand_back_target and TrajOptExpert's {sorted(accepted)}")
        self.trajopt_kwargs = dict(trajopt_kwargs)
        self.handed = np.zeros(self.n_envs, bool)  # handed over at reset
        self.active = np.zeros(self.n_envs, bool)  # the optimiser acts now (handed over, not handed back)
        self.forecast = np.full(self.n_envs, np.nan)
        self.back_step = np.full(self.n_envs, -1)  # the step at which the episode went back to the model
        self.steps = np.zeros(self.n_envs, int)
        self._planned_for: list = [None] * self.n_envs  # (position, rotation) of the target the plan aims at
        self._expert = None

    @property
    def expert(self):
        """The trajectory-optimisation expert, built on first use (CasADi builds its solver then)."""
        if self._expert is None:
            from .trajopt import TrajOptExpert

            self._expert = TrajOptExpert(self.n_envs, replan_every=self.replan_every, **self.trajopt_kwargs)
        return self._expert

    def config(self) -> Dict[str, Any]:
        back = {} if self.hand_back_target is None else {"hand_back_target": self.hand_back_target}
        return {"gate": self.gate, "replan_every": self.replan_every, **back, **self.trajopt_kwargs}

    @staticmethod
    def forecast_of(info: Mapping[str, Any]) -> float:
        """The straight-path bus rotation (rad) of the episode's goal as the agents see it; inf without a goal."""
        from envs.space_manipulator import momentum

        goal = info.get("observed_goal_joint_angles")
        if goal is None:
            goal = info.get("goal_joint_angles")
        if goal is None:
            return float("inf")
        return float(momentum.attitude_costs(np.asarray(info["joint_angles"], float), np.asarray(goal, float)[None])[0])

    def reset(self, env_index: int, info: Mapping[str, Any]) -> bool:
        """Decide env ``env_index``'s new episode; plan it if it is handed over. Returns whether it is."""
        if not 0 <= env_index < self.n_envs:
            raise ValueError(f"env_index must be in [0, {self.n_envs}), got {env_index}")
        self.forecast[env_index] = self.forecast_of(info)
        self.active[env_index] = self.handed[env_index] = self.forecast[env_index] >= self.gate
        self.back_step[env_index], self.steps[env_index] = -1, 0
        if self.active[env_index]:
            self.expert.reset(env_index, info)
            self._planned_for[env_index] = _observed_target(info)
        elif self._expert is not None:
            self._expert.plans[env_index] = None  # its previous episode's plan must not act again
        return bool(self.active[env_index])

    def status(self, env_index: int) -> Dict[str, Any]:
        """What the episode's record keeps: handed over or not, the forecast, the optimiser's planning time."""
        out: Dict[str, Any] = {"fallback": bool(self.handed[env_index]), "fallback_forecast": float(self.forecast[env_index])}
        if self.handed[env_index]:
            st = self.expert.status[env_index]
            out.update(fallback_planning_time=float(st.get("planning_time", 0.0)), fallback_plan=st.get("status"))
            if self.hand_back_target is not None:
                out["fallback_handed_back"] = None if self.back_step[env_index] < 0 else int(self.back_step[env_index])
        return out

    def _hand_back(self, infos: Sequence[Mapping[str, Any]]) -> None:
        """Return to the model the active episodes whose observed target left the plan's."""
        for i in np.flatnonzero(self.active):
            pos, rot = _observed_target(infos[i])
            pos0, rot0 = self._planned_for[i]
            turned = np.arccos(np.clip((np.trace(rot0.T @ rot) - 1.0) / 2.0, -1.0, 1.0))
            if np.linalg.norm(pos - pos0) > self.hand_back_target or turned > self.hand_back_target:
                self.active[i] = False
                self.back_step[i] = self.steps[i]
                self.expert.plans[i] = None  # the optimiser no longer acts in this episode

    def override(self, actions: Dict[str, np.ndarray], infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        """``actions`` ({agent: (n_envs, dim)}) with the handed-over envs' rows the optimiser's."""
        if self.hand_back_target is not None and self.active.any():
            self._hand_back(infos)
        self.steps += 1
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


def _observed_target(info: Mapping[str, Any]):
    from envs.space_manipulator.kinematics import quat_to_matrix

    return np.asarray(info["observed_target_pos"], float), quat_to_matrix(np.asarray(info["observed_target_quat"], float))


def fallback_from_flags(gate: Optional[float], replan_every: int = 0, hand_back_target: Optional[float] = None) -> Optional[Dict[str, Any]]:
    """The commands' ``--fallback-gate`` / ``--fallback-replan-every`` / ``--fallback-hand-back`` as checked
    keywords (None: no fallback)."""
    if gate is None:
        if replan_every != 0:
            raise ValueError("--fallback-replan-every needs --fallback-gate")
        if hand_back_target is not None:
            raise ValueError("--fallback-hand-back needs --fallback-gate")
        return None
    return OptimiserFallback(1, gate=gate, replan_every=replan_every, hand_back_target=hand_back_target).config()


def make_fallback(spec: Optional[Mapping[str, Any]], n_envs: int) -> Optional[OptimiserFallback]:
    """An :class:`OptimiserFallback` from its ``config()`` (None: none)."""
    if spec is None:
        return None
    if not isinstance(spec, Mapping):
        raise ValueError(f"fallback must be None or a mapping of OptimiserFallback's keywords, got {spec!r}")
    return OptimiserFallback(n_envs, **dict(spec))
