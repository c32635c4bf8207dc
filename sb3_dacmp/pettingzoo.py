"""A PettingZoo ``ParallelEnv`` as the Gymnasium env DualPPO trains: one Dict entry per agent.

DualPPO reads its agents from a Dict action space and each agent's reward from
``info["rewards"]`` (a mapping agent -> reward). :class:`ParallelEnvAdapter` gives a PettingZoo
parallel env (https://pettingzoo.farama.org/api/parallel/) that form, so the same algorithm trains
any number of agents on any such env::

    from stable_baselines3.common.vec_env import DummyVecEnv
    from sb3_dacmp import DualPPO
    from sb3_dacmp.pettingzoo import ParallelEnvAdapter

    venv = DummyVecEnv([lambda: ParallelEnvAdapter(make_my_parallel_env())])
    DualPPO("DualAgentPolicy", venv, guidance="none").learn(100_000)

The agent set is fixed: every agent of ``possible_agents`` acts on every step of an episode, and an
episode ends when all of them are terminated or truncated on the same step (a step on which only
some are is refused with an error that names them: DualPPO keeps one buffer row per agent per
step and has nothing to store for an agent that left). Duck-typed: pettingzoo itself is not imported.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Tuple

import gymnasium as gym
from gymnasium import spaces


class ParallelEnvAdapter(gym.Env):
    """The Dict-space Gymnasium view of a PettingZoo ``ParallelEnv``.

    :param parallel_env: the env (``possible_agents``, ``observation_space(agent)``,
        ``action_space(agent)``, ``reset(seed, options) -> (obs, infos)``, ``step(actions) ->
        (obs, rewards, terminations, truncations, infos)``)
    """

    def __init__(self, parallel_env: Any):
        for name in ("possible_agents", "observation_space", "action_space", "reset", "step"):
            if not hasattr(parallel_env, name):
                raise ValueError(f"parallel_env must be a PettingZoo ParallelEnv (it has no {name!r}), got {type(parallel_env).__name__}")
        agents = tuple(parallel_env.possible_agents)
        if not agents:
            raise ValueError("parallel_env has no possible_agents")
        bad = [a for a in agents if not isinstance(a, str)]
        if bad:
            raise ValueError(f"agent names must be strings (they key the Dict spaces), got {bad!r}")
        self.env = parallel_env
        self.agents = agents
        self.observation_space = spaces.Dict({a: parallel_env.observation_space(a) for a in agents})
        self.action_space = spaces.Dict({a: parallel_env.action_space(a) for a in agents})
        self.metadata = dict(getattr(parallel_env, "metadata", {}) or {})
        self.render_mode = getattr(parallel_env, "render_mode", None)

    def reset(self, *, seed: Optional[int] = None, options: Optional[Dict[str, Any]] = None) -> Tuple[Dict, Dict]:
        super().reset(seed=seed)
        obs, infos = self.env.reset(seed=seed, options=options)
        self._check_agents(obs, "reset")
        return dict(obs), {"agent_infos": dict(infos)}

    def step(self, action: Dict[str, Any]):
        if set(action) != set(self.agents):
            raise ValueError(f"action must hold one entry per agent {list(self.agents)}, got {sorted(action)}")
        obs, rewards, terms, truncs, infos = self.env.step(dict(action))
        done = {a: bool(terms.get(a, False) or truncs.get(a, False)) for a in self.agents}
        if any(done.values()) and not all(done.values()):
            raise ValueError(f"agents {[a for a, d in done.items() if d]} left the episode before "
                             f"{[a for a, d in done.items() if not d]}: the adapter needs a fixed agent set for the whole episode")
        self._check_agents(obs, "step")
        terminated = all(bool(terms.get(a, False)) for a in self.agents)
        truncated = not terminated and all(done.values())
        rewards = {a: float(rewards[a]) for a in self.agents}
        return dict(obs), float(sum(rewards.values())), terminated, truncated, {"rewards": rewards, "agent_infos": dict(infos)}

    def _check_agents(self, obs, where: str) -> None:
        if set(obs) != set(self.agents):
            raise ValueError(f"{where} returned observations for {sorted(obs)}, expected every agent {list(self.agents)}")

    def render(self):
        return self.env.render()

    def close(self) -> None:
        self.env.close()
