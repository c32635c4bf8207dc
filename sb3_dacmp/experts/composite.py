"""One expert per agent, combined; any part can be off (the paper's "w/o RRT*", "w/o PID")."""

from __future__ import annotations

from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np

from .base import ExpertPolicy, ExpertSpec, make_expert


class CompositeExpert(ExpertPolicy):
    """Combine experts keyed by agent name; ``None`` switches that agent's expert off.

    :param experts: ``{agent: ExpertPolicy | config dict | class path | None}``
    """

    def __init__(self, n_envs: int = 1, experts: Optional[Mapping[str, ExpertSpec]] = None):
        experts = dict(experts or {})
        parts = {a: make_expert(spec, n_envs) for a, spec in experts.items()}
        super().__init__(n_envs, experts={a: (p.to_config() if p is not None else None) for a, p in parts.items()})
        for agent, part in parts.items():
            if part is not None and agent not in part.agents:
                raise ValueError(f"expert for {agent!r} is a {type(part).__name__}, which acts for {part.agents}")
        self.parts = parts
        self.agents = tuple(a for a, p in parts.items() if p is not None)

    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        for part in self.parts.values():
            if part is not None:
                part.reset(env_index, info)
        self.status[env_index] = {a: dict(p.status[env_index]) for a, p in self.parts.items() if p is not None}

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        out: Dict[str, np.ndarray] = {}
        for agent, part in self.parts.items():
            if part is not None:
                out[agent] = part.act(infos)[agent]
        return out

    def get_state(self) -> Dict[str, Any]:
        return {"status": [dict(x) for x in self.status],
                "parts": {a: p.get_state() for a, p in self.parts.items() if p is not None}}

    def set_state(self, state) -> None:
        parts = {a for a, p in self.parts.items() if p is not None}
        if set(state) != {"status", "parts"} or set(state["parts"]) != parts:
            raise ValueError(f"expert state must hold 'status' and the parts {sorted(parts)}, got {sorted(state)}")
        for a in parts:
            self.parts[a].set_state(state["parts"][a])
        self.status = [dict(x) for x in state["status"]]

    def close(self) -> None:
        for part in self.parts.values():
            if part is not None:
                part.close()


def paper_prior(n_envs: int = 1, arm: bool = True, base: bool = True, **rrt_kwargs) -> CompositeExpert:
    """The paper's prior: RRT* for the manipulator and the attitude PID for the base."""
    from .pid import PIDExpert
    from .rrt import RRTStarArmExpert

    return CompositeExpert(
        n_envs,
        experts={
            "manipulator": RRTStarArmExpert(n_envs, **rrt_kwargs) if arm else None,
            "base": PIDExpert(n_envs) if base else None,
        },
    )


class JointExpert(ExpertPolicy):
    """A two-agent expert seen by the one ``joint`` agent of ``envs.wrappers.AgentView(layout="joint")``:
    its proposal is the manipulator's 6 joint velocities followed by the base's 3 torques (the
    "w/o dual-agent" ablation keeps the paper's guidance this way).

    :param expert: the two-agent expert (spec as for ``make_expert``; default the paper's prior)
    """

    agents = ("joint",)

    def __init__(self, n_envs: int = 1, expert: ExpertSpec = None):
        spec = expert if expert is not None else {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}}
        super().__init__(n_envs, expert=spec if not isinstance(spec, ExpertPolicy) else spec.to_config())
        self.inner = make_expert(spec, n_envs)
        if set(self.inner.agents) != {"manipulator", "base"}:
            raise ValueError(f"expert must act for both 'manipulator' and 'base', got {self.inner.agents}")

    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        self.inner.reset(env_index, info)
        self.status[env_index] = dict(self.inner.status[env_index])

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        p = self.inner.act(infos)
        return {"joint": np.concatenate([p["manipulator"], p["base"]], axis=1)}

    def get_state(self) -> Dict[str, Any]:
        return {"status": [dict(x) for x in self.status], "inner": self.inner.get_state()}

    def set_state(self, state) -> None:
        if set(state) != {"status", "inner"}:
            raise ValueError(f"expert state must hold 'status' and 'inner', got {sorted(state)}")
        self.inner.set_state(state["inner"])
        self.status = [dict(x) for x in state["status"]]

    def close(self) -> None:
        self.inner.close()
