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


def _parallel_pendulums(fail_agent=None):
    """The three pendulums as a PettingZoo ParallelEnv (pettingzoo: the test extra)."""
    from pettingzoo import ParallelEnv

    class Pendulums(ParallelEnv):
        metadata = {"name": "pendulums_v0"}

        def __init__(self):
            self.possible_agents = list(AGENTS)
            self.agents = list(AGENTS)
            self.pendulums = {a: gym.make("Pendulum-v1") for a in AGENTS}
            self.t = 0

        def observation_space(self, agent):
            return self.pendulums[agent].observation_space

        def action_space(self, agent):
            return self.pendulums[agent].action_space

        def reset(self, seed=None, options=None):
            self.agents, self.t = list(AGENTS), 0
            obs = {a: self.pendulums[a].reset(seed=None if seed is None else seed + k)[0] for k, a in enumerate(AGENTS)}
            return obs, {a: {} for a in AGENTS}

        def step(self, actions):
            self.t += 1
            obs, rew, term, trunc = {}, {}, {}, {}
            for a in self.agents:
                obs[a], rew[a], term[a], trunc[a], _ = self.pendulums[a].step(actions[a])
                term[a] = a == fail_agent and self.t == 3  # one agent leaves early: the adapter must refuse
            if any(trunc.values()):
                self.agents = []
            return obs, rew, term, trunc, {a: {} for a in obs}

    return Pendulums()


def test_a_pettingzoo_parallel_env_trains_through_the_adapter():
    from pettingzoo.test import parallel_api_test

    from sb3_dacmp.pettingzoo import ParallelEnvAdapter

    parallel_api_test(_parallel_pendulums(), num_cycles=20)  # PettingZoo's own check of the API
    venv = DummyVecEnv([lambda: ParallelEnvAdapter(_parallel_pendulums()) for _ in range(2)])
    model = DualPPO("DualAgentPolicy", venv, n_steps=100, batch_size=50, n_epochs=1, guidance="none", seed=0,
                    policy_kwargs={"net_arch": [16]})
    assert model.agents == AGENTS
    model.learn(200)
    rewards = {a: model.rollout_buffer[a].rewards for a in AGENTS}  # each agent paid its own pendulum's reward
    assert not np.allclose(rewards["left"], rewards["right"])
    obs, _ = ParallelEnvAdapter(_parallel_pendulums()).reset(seed=0)
    assert set(obs) == set(AGENTS)


def test_the_adapter_refuses_an_agent_leaving_early_and_a_partial_action():
    from sb3_dacmp.pettingzoo import ParallelEnvAdapter

    env = ParallelEnvAdapter(_parallel_pendulums(fail_agent="middle"))
    env.reset(seed=0)
    act = {a: env.action_space[a].sample() for a in AGENTS}
    env.step(act), env.step(act)
    with pytest.raises(ValueError, match=r"\['middle'\] left the episode"):
        env.step(act)
    with pytest.raises(ValueError, match="one entry per agent"):
        env.step({"left": act["left"]})
    with pytest.raises(ValueError, match="must be a PettingZoo ParallelEnv"):
        ParallelEnvAdapter(object())
