"""Cost constraints in the PPO-Lagrangian form (``DualPPO(cost_constraints=...)``), beyond the paper.

``{cost: {"limit": d, "agents": "all" | [agents], "lr": 0.05, "init": 0.0}}`` (Ray, Achiam & Amodei
2019, *Benchmarking Safe Exploration in Deep RL*). The env publishes per-step costs in
``info[cost_info_key][cost]``; each named agent trains on ``r - λ_c c`` (its relabelled episodes
too), and after each rollout ``λ_c ← max(0, λ_c + lr (J_c - d))``, J_c the rollout's mean cost per
step: the price of a cost rises while ``J_c <= d`` is violated and falls back to 0 once it holds.
``model.lagrange_multipliers`` holds the λ (saved and resumed with the model); logged as
``constraints/<cost>_cost`` and ``constraints/<cost>_lambda``.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np

from .plugins import Plugin


COST_CONSTRAINT_KEYS = ("agents", "limit", "lr", "init")


def check_cost_constraints(constraints, agents: Sequence[str]) -> Optional[Dict[str, Dict[str, Any]]]:
    """``cost_constraints`` checked and completed: ``{cost: {"agents": [...], "limit", "lr", "init"}}``."""
    if constraints is None:
        return None
    if not isinstance(constraints, Mapping) or not constraints:
        raise ValueError(f"cost_constraints must be None or a non-empty dict {{cost name: {{agents, limit, lr, init}}}}, got {constraints!r}")
    out = {}
    for name, spec in constraints.items():
        where = f"cost_constraints[{name!r}]"
        if not isinstance(name, str) or not isinstance(spec, Mapping):
            raise ValueError(f"{where} must map a cost name to a dict with keys {list(COST_CONSTRAINT_KEYS)}, got {spec!r}")
        unknown = sorted(set(spec) - set(COST_CONSTRAINT_KEYS))
        if unknown or "limit" not in spec:
            raise ValueError(f"{where} takes the keys {list(COST_CONSTRAINT_KEYS)} ('limit' required), got {sorted(spec)}")
        who = spec.get("agents", "all")
        who = list(agents) if who == "all" else ([who] if isinstance(who, str) else list(who))
        bad = [a for a in who if a not in agents]
        if bad or not who:
            raise ValueError(f"{where}['agents'] must be 'all' or agents of this env {list(agents)}, got {spec.get('agents')!r}")
        vals = {}
        for key, default, lo in (("limit", None, 0.0), ("lr", 0.05, None), ("init", 0.0, 0.0)):
            v = spec.get(key, default)
            ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and np.isfinite(v)
            if not ok or (lo is not None and v < lo) or (key == "lr" and v <= 0):
                rule = "> 0" if key == "lr" else ">= 0"
                raise ValueError(f"{where}[{key!r}] must be a finite number {rule}, got {v!r}")
            vals[key] = float(v)
        out[name] = {"agents": who, **vals}
    return out


def setup_multipliers(model) -> None:
    """Check ``model.cost_constraints`` against its agents and give each cost its λ (a loaded
    model keeps its saved ones)."""
    model.cost_constraints = check_cost_constraints(model.cost_constraints, model.agents)
    if model.cost_constraints is None:
        model.lagrange_multipliers = None
    elif getattr(model, "lagrange_multipliers", None) is None:
        model.lagrange_multipliers = {c: spec["init"] for c, spec in model.cost_constraints.items()}
    elif set(model.lagrange_multipliers) != set(model.cost_constraints):
        raise ValueError(f"lagrange_multipliers {sorted(model.lagrange_multipliers)} do not match cost_constraints "
                         f"{sorted(model.cost_constraints)}")


class CostConstraints(Plugin):
    """Prices each step's costs into the named agents' rewards; one dual step per rollout."""

    @classmethod
    def build(cls, model) -> Optional["CostConstraints"]:
        return None if model.cost_constraints is None else cls()

    def rollout_start(self, model, ro) -> None:
        self.sums = {c: 0.0 for c in model.cost_constraints}
        ro.penalties = {a: np.zeros((ro.n_steps, ro.n_envs), np.float32) for a in model.agents}

    def rewards(self, model, ro) -> None:
        """Read each constrained cost from the step's infos, subtract λ c from the named agents'
        rewards (in place), keep the penalty (for relabelled episodes) and the cost sum."""
        key = model.cost_info_key
        for c, spec in model.cost_constraints.items():
            try:
                cost = np.array([float(info[key][c]) for info in ro.infos], dtype=np.float32)
            except (KeyError, TypeError):
                raise ValueError(f"cost_constraints names the cost {c!r}, but the env's infos have no info[{key!r}][{c!r}] "
                                 f"(a dict of per-step costs); set cost_info_key to the entry that holds them") from None
            self.sums[c] += float(cost.sum())
            lam = np.float32(model.lagrange_multipliers[c])
            for a in spec["agents"]:
                ro.rewards[a] -= lam * cost
                ro.penalties[a][ro.t] += lam * cost

    def rollout_end(self, model, ro) -> None:
        """The dual step: λ_c ← max(0, λ_c + lr (J_c − limit))."""
        ro.stats["lambdas"] = dict(model.lagrange_multipliers)  # the prices this rollout paid
        mean_costs = {c: v / (ro.n_steps * ro.n_envs) for c, v in self.sums.items()}
        for c, j in mean_costs.items():
            spec = model.cost_constraints[c]
            model.logger.record(f"constraints/{c}_cost", j)
            model.logger.record(f"constraints/{c}_lambda", model.lagrange_multipliers[c])
            model.lagrange_multipliers[c] = max(0.0, model.lagrange_multipliers[c] + spec["lr"] * (j - spec["limit"]))
        ro.stats["costs"] = dict(mean_costs)


def store_costs(model, constraints, cost_info_key) -> None:
    if not isinstance(cost_info_key, str) or not cost_info_key:
        raise ValueError(f"cost_info_key must be a non-empty string (an info entry), got {cost_info_key!r}")
    model.cost_info_key = cost_info_key
    model.cost_constraints = constraints  # checked against the env's agents in setup_multipliers
    model.lagrange_multipliers = None  # set in setup_multipliers; load() brings the saved ones
