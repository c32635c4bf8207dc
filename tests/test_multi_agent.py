"""DualPPO with any number of agents, on an env that is not the spacecraft: three pendulums, each
its own agent, each paid its own reward (``info["rewards"]``)."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_dacmp import DualPPO

AGENTS = ("left", "middle", "right")


class ThreePendulums(gym.Env):
    """Three independent Pendulum-v1 copies as one env with Dict spaces, one entry per agent."""

    def __init__(self):
        self.pendulums = {a: gym.make("Pendulum-v1") for a in AGENTS}
        self.observation_space = spaces.Dict({a: p.observation_space for a, p in self.pendulums.items()})
        self.action_space = spaces.Dict({a: p.action_space for a, p in self.pendulums.items()})

    def reset(self, seed=None, options=None):
        obs = {a: p.reset(seed=None if seed is None else seed + k)[0] for k, (a, p) in enumerate(self.pendulums.items())}
        return obs, {}

    def step(self, action):
        obs, rewards, truncated = {}, {}, False
        for a, p in self.pendulums.items():
            obs[a], rewards[a], _, trunc, _ = p.step(action[a])
            truncated = truncated or trunc
        return obs, float(sum(rewards.values())), False, truncated, {"rewards": rewards}


def make(**kw):
    venv = DummyVecEnv([ThreePendulums for _ in range(2)])
    args = dict(n_steps=100, batch_size=50, n_epochs=2, guidance="none", seed=0, policy_kwargs={"net_arch": [16, 16]})
    args.update(kw)
    return DualPPO("DualAgentPolicy", venv, **args)


def test_three_agents_each_with_its_own_networks_optimiser_normaliser_and_reward(tmp_path):
    model = make()
    assert model.agents == AGENTS
    before = {a: [p.detach().clone() for p in model.policy.policies[a].parameters()] for a in AGENTS}
    model.learn(400)
    optimisers = model.policy.optimizers()
    assert len({id(o) for o in optimisers.values()}) == 3
    for a in AGENTS:
        after = list(model.policy.policies[a].parameters())
        assert any(not th.equal(x, y) for x, y in zip(before[a], after)), a  # every agent trained
        assert float(model.policy.normalizers[a].count) > 400  # its own statistics
        # each agent's buffer holds its own reward: the pendulums differ, so do the rewards
    rewards = {a: model.rollout_buffer[a].rewards.copy() for a in AGENTS}
    assert not np.allclose(rewards["left"], rewards["middle"]) and not np.allclose(rewards["middle"], rewards["right"])
    actions, _ = model.predict(model.env.reset(), deterministic=True)
    assert set(actions[0]) == set(AGENTS)
    model.save(tmp_path / "three.zip")
    loaded = DualPPO.load(tmp_path / "three.zip")
    obs = model.env.reset()
    for x, y in zip(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]):
        for a in AGENTS:
            np.testing.assert_allclose(x[a], y[a], atol=1e-6)


def test_an_agent_without_a_chosen_network_gets_a_default_with_a_warning():
    with pytest.warns(UserWarning, match="gets hidden layers"):
        make(policy_kwargs={})


def test_the_env_must_pay_every_agent():
    class Unpaid(ThreePendulums):
        def step(self, action):
            obs, r, term, trunc, _ = super().step(action)
            return obs, r, term, trunc, {}

    model = DualPPO("DualAgentPolicy", DummyVecEnv([Unpaid]), n_steps=20, batch_size=10, guidance="none", seed=0,
                    policy_kwargs={"net_arch": [8]})
    with pytest.raises(ValueError, match=r"each agent's reward in info\['rewards'\]"):
        model.learn(20)
