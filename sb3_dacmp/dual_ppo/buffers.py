"""Hindsight relabelling on the algorithm side: record a rollout's raw episodes, replay them
through the env's relabeller, and turn the replays into PPO training samples.

The env owns what a goal *means* (observation layout, reward function: see
``envs.space_manipulator.relabel.HindsightRelabeller``); this module only needs its interface:
``agent`` (whose data is relabelled), ``info_keys`` (per-step info entries it needs) and
``relabel(obs (T + 1, D), {key: (T, ...)}) -> (obs' (T + 1, D), rewards' (T,)) | None``.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch as th


class HindsightRecorder:
    """The raw observations and info entries of one rollout, for one agent.

    :param relabeller: the env's relabeller
    :param n_steps: rollout length per env; :param n_envs: number of envs; :param obs_dim: the
        agent's observation size
    :param others: ``{agent: observation size}`` of other agents whose observations are recorded
        beside (a central critic of the relabelled agent reads them; they are not relabelled)
    """

    def __init__(self, relabeller, n_steps: int, n_envs: int, obs_dim: int, others: Optional[Dict[str, int]] = None):
        self.relabeller = relabeller
        self.agent = relabeller.agent
        self.obs = np.zeros((n_steps, n_envs, obs_dim), np.float32)
        self.others = {a: np.zeros((n_steps, n_envs, d), np.float32) for a, d in (others or {}).items()}
        self.starts = np.zeros((n_steps, n_envs), bool)
        self.infos: Dict[str, list] = {key: [] for key in relabeller.info_keys}
        self.ends: Dict[Tuple[int, int], Tuple[np.ndarray, bool]] = {}  # (step, env) -> (terminal obs, truncated)

    def record(self, t: int, raw_obs: Dict[str, np.ndarray], episode_starts: np.ndarray, infos, dones) -> None:
        """Step ``t``: the observation acted on, whether it began an episode, the step's infos."""
        self.obs[t] = raw_obs[self.agent]
        for a, rows in self.others.items():
            rows[t] = raw_obs[a]
        self.starts[t] = episode_starts
        for key, rows in self.infos.items():
            rows.append(np.stack([np.asarray(info[key]) for info in infos]))
        for i in np.flatnonzero(dones):
            term = infos[i].get("terminal_observation")
            if term is not None:
                self.ends[(t, int(i))] = (np.asarray(term[self.agent], np.float32), bool(infos[i].get("TimeLimit.truncated", False)),
                                          {a: np.asarray(term[a], np.float32) for a in self.others})

    def relabelled_episodes(self, actions: np.ndarray, reward_offset: Optional[np.ndarray] = None,
                            ) -> List[Tuple[np.ndarray, np.ndarray, np.ndarray, bool, Dict[str, np.ndarray]]]:
        """Replays of every episode that began and ended inside the rollout and that the
        relabeller accepts: ``(obs' (L + 1, D), rewards' (L,), actions (L, A), truncated, others)``,
        ``others`` the other recorded agents' observations ``{agent: (L + 1, D_a)}`` as they were.

        :param actions: the executed actions as stored, ``(n_steps, n_envs, A)``
        :param reward_offset: ``(n_steps, n_envs)`` added to the relabelled rewards (a goal-independent
            term the algorithm adds to the env's rewards, e.g. the Lagrangian cost penalty), or None
        """
        infos = {key: np.stack(rows) for key, rows in self.infos.items()}
        out = []
        n_steps, n_envs = self.starts.shape
        for i in range(n_envs):
            start = None
            for t in range(n_steps):
                if self.starts[t, i]:
                    start = t
                end = self.ends.get((t, i))
                if end is None:
                    continue
                if start is not None:
                    obs = np.concatenate([self.obs[start : t + 1, i], end[0][None]])
                    replay = self.relabeller.relabel(obs, {key: v[start : t + 1, i] for key, v in infos.items()})
                    if replay is not None:
                        others = {a: np.concatenate([rows[start : t + 1, i], end[2][a][None]]) for a, rows in self.others.items()}
                        rew = replay[1] if reward_offset is None else replay[1] + reward_offset[start : t + 1, i]
                        out.append((replay[0], rew, actions[start : t + 1, i], end[1], others))
                start = None
        return out


def hindsight_samples(episodes, policy, agent: str, gamma: float, gae_lambda: float, device,
                      reward_scale: float = 1.0) -> Optional[Dict[str, Any]]:
    """PPO samples of relabelled episodes: normalised observations, actions, values and
    log-probabilities under the current policy, GAE advantages and returns (a timeout
    bootstraps from the agent's critic), with the keys of SB3's ``RolloutBufferSamples``.
    Rewards are divided by ``reward_scale`` (DualPPO's ``reward_scaling``: the real rollout's)."""
    if not episodes:
        return None
    lengths = [len(e[1]) for e in episodes]
    keep = th.as_tensor(np.concatenate([np.r_[np.ones(n, bool), False] for n in lengths]))  # drop terminal obs
    with th.no_grad():
        others = {a: np.concatenate([e[4][a] for e in episodes]) for a in (episodes[0][4] if len(episodes[0]) > 4 else {})}
        obs_all = policy.agent_obs({agent: np.concatenate([e[0] for e in episodes]), **others})[agent]
        values_all = policy.predict_values(agent, obs_all).flatten().cpu().numpy()
        actions = th.as_tensor(np.concatenate([e[2] for e in episodes]), device=device).float()
        _, log_prob, _ = policy.evaluate_actions(agent, obs_all[keep], actions)
    advantages, offset = [], 0
    for (_, rewards, _, truncated, *_), n in zip(episodes, lengths):
        v = values_all[offset : offset + n + 1]
        offset += n + 1
        next_v = np.r_[v[1:n], v[n] if truncated else 0.0]
        delta = rewards.astype(np.float64) / reward_scale + gamma * next_v - v[:n]
        adv, acc = np.zeros(n), 0.0
        for t in range(n - 1, -1, -1):
            acc = delta[t] + gamma * gae_lambda * acc
            adv[t] = acc
        advantages.append(adv)
    adv = np.concatenate(advantages)
    values = values_all[keep.numpy()]
    as_t = lambda x: th.as_tensor(np.asarray(x, np.float32), device=device)  # noqa: E731
    return {
        "observations": obs_all[keep],
        "actions": actions,
        "old_values": as_t(values),
        "old_log_prob": log_prob.flatten(),
        "advantages": as_t(adv),
        "returns": as_t(adv + values),
        "episodes": len(episodes),
    }
