"""DualPPO with any number of agents, on an env that is not the spacecraft: three pendulums, each
its own agent, each paid its own reward (``info["rewards"]``)."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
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


def _hidden(model, agent):
    return [m.out_features for m in model.policy.policies[agent].mlp_extractor.policy_net if isinstance(m, th.nn.Linear)]


def test_sizes_come_from_the_env_ids_registry_and_are_saved_with_the_model(tmp_path, monkeypatch):
    from sb3_dacmp.experts import registry

    monkeypatch.setattr(registry, "_NET_ARCH", dict(registry._NET_ARCH))
    unregistered = make(policy_kwargs={})  # no id: SB3's default for every agent
    assert [_hidden(unregistered, a) for a in AGENTS] == [[64, 64]] * 3
    registry.register_default_net_arch("ThreePendulums-v0", {"left": [12], "right": [5, 7]})
    class Registered(ThreePendulums):
        env_id = "ThreePendulums-v0"  # env_id_of reads the envs' spec id, or this attribute

    venv = DummyVecEnv([Registered for _ in range(2)])
    model = DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=10, guidance="none", seed=0,
                    policy_kwargs={"agent_kwargs": {"right": {"net_arch": [9]}}})
    assert [_hidden(model, a) for a in AGENTS] == [[12], [64, 64], [9]]  # the user's own size wins
    model.save(tmp_path / "m.zip")
    registry.register_default_net_arch("ThreePendulums-v0", {"left": [3]})  # a later registry change ...
    loaded = DualPPO.load(tmp_path / "m.zip", env=venv)
    assert [_hidden(loaded, a) for a in AGENTS] == [[12], [64, 64], [9]]  # ... does not change a saved model
    assert loaded.policy_kwargs["agent_kwargs"]["left"]["net_arch"] == [12]
    with pytest.raises(ValueError, match="net_arch must map agent names"):
        registry.register_default_net_arch("ThreePendulums-v0", {"left": [0]})


def test_a_model_saved_without_sizes_loads_with_the_sizes_its_parameters_have(tmp_path):
    """Models saved before DualPPO wrote the sizes into policy_kwargs (the shipped reference, the
    committed checkpoints) hold them only in their parameters."""
    from sb3_dacmp.reference import reference_model_path

    model = DualPPO.load(reference_model_path())
    assert _hidden(model, "manipulator") == [256, 256, 128] and _hidden(model, "base") == [32, 128, 32]
    assert model.policy_kwargs["agent_kwargs"]["manipulator"]["net_arch"] == [256, 256, 128]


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


class ConstantFilter:
    """An action filter for the pendulums' middle agent: replaces its action by a constant."""

    agent, state_key = "middle", "tick"

    def __init__(self, value: float = 0.25):
        self.value = value

    def __call__(self, state, actions):
        assert state.shape == (len(actions), 1)  # the info entry it named, one row per env
        return np.full_like(actions, self.value), np.ones(len(actions), dtype=bool)


def test_the_env_ids_action_filter_filters_its_agent_and_is_saved(tmp_path, monkeypatch):
    """shield=True builds the filter registered for the env's id; the algorithm reads its agent and
    its info entry from the filter, never a name of its own."""
    from sb3_dacmp.experts import registry

    monkeypatch.setattr(registry, "_ACTION_FILTERS", dict(registry._ACTION_FILTERS))

    class Ticking(ThreePendulums):
        env_id = "TickingPendulums-v0"

        def reset(self, seed=None, options=None):
            obs, _ = super().reset(seed, options)
            return obs, {"tick": [0.0]}

        def step(self, action):
            obs, r, term, trunc, info = super().step(action)
            return obs, r, term, trunc, {**info, "tick": [1.0]}

    venv = DummyVecEnv([Ticking for _ in range(2)])
    with pytest.raises(ValueError, match="none is registered for 'TickingPendulums-v0'"):
        DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=10, guidance="none", shield=True)
    registry.register_default_action_filter("TickingPendulums-v0", {"class": "tests.test_multi_agent.ConstantFilter",
                                                                    "kwargs": {"value": 0.5}})
    model = DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=10, n_epochs=1, guidance="none", seed=0, shield={"value": 0.75},
                    policy_kwargs={"net_arch": [8]})
    assert isinstance(model.shield, ConstantFilter) and model.shield.value == 0.75  # the registered class, these keywords
    model.learn(40)
    assert model.rollout_stats["shield_fraction"] == 1.0
    np.testing.assert_array_equal(model.rollout_buffer["middle"].actions, 0.75)  # the filtered action is stored
    assert not np.all(model.rollout_buffer["left"].actions == 0.75)  # the other agents are not filtered
    model.save(tmp_path / "f.zip")
    assert DualPPO.load(tmp_path / "f.zip").shield.value == 0.75
    with pytest.raises(ValueError, match="shield must be None, True"):
        DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=10, guidance="none", shield=3)


def test_the_algorithm_imports_no_environment():
    """DualPPO, its policies, buffers, guidance and callbacks import nothing from ``envs``: a run on
    a non-spacecraft env leaves ``envs`` unimported."""
    import subprocess
    import sys

    code = ("import sys\n"
            "from sb3_dacmp import DualPPO\n"
            "import sb3_dacmp.dual_ppo.callbacks, sb3_dacmp.dual_ppo.buffers, sb3_dacmp.dual_ppo.guidance\n"
            "from stable_baselines3.common.vec_env import DummyVecEnv\n"
            "from tests.test_multi_agent import ThreePendulums\n"
            "m = DualPPO('DualAgentPolicy', DummyVecEnv([ThreePendulums]), n_steps=20, batch_size=10, n_epochs=1, guidance='none',"
            " policy_kwargs={'net_arch': [8]}).learn(40)\n"
            "print(sorted(n for n in sys.modules if n == 'envs' or n.startswith('envs.')))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout + out.stderr


def test_rollout_statistics_are_the_envs_episode_metrics():
    """An env that reports ``info["episode_metrics"]`` at an episode's end gets their means as
    ``rollout_stats`` (no aggregate of its own), named by the env, not by the algorithm."""

    class Scored(ThreePendulums):
        def reset(self, seed=None, options=None):
            self.t = 0
            return super().reset(seed, options)

        def step(self, action):
            obs, r, term, trunc, info = super().step(action)
            self.t += 1
            trunc = self.t == 10
            if trunc:
                info["episode_metrics"] = {"upright": float(self.pendulums["left"].unwrapped.state[0] ** 2), "steps": 10.0}
            return obs, r, term, trunc, info

    venv = DummyVecEnv([Scored for _ in range(2)])
    model = DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=10, n_epochs=1, guidance="none", seed=0,
                    policy_kwargs={"net_arch": [8]})
    seen = []

    class Record(BaseCallback):
        def _on_step(self):
            seen.extend(i["episode_metrics"]["upright"] for i in self.locals["infos"] if "episode_metrics" in i)
            return True

    model.learn(20, callback=Record())
    assert model.rollout_stats["episodes"] == 4 and len(seen) == 4
    assert model.rollout_stats["steps"] == 10.0
    assert model.rollout_stats["upright"] == pytest.approx(np.mean(seen))
    assert "ASR" not in model.rollout_stats


def test_a_central_critic_sees_every_agents_observation_and_its_actor_only_its_own(tmp_path):
    model = make(policy_kwargs={"net_arch": [16, 16], "central_critic": ["middle"]})
    policy = model.policy
    assert policy.input_space("middle").shape == (9,) and policy.input_space("left").shape == (3,)
    rng = np.random.default_rng(0)
    obs = {a: rng.normal(size=(5, 3)).astype(np.float32) for a in AGENTS}
    moved = {**obs, "left": obs["left"] + 1.0}  # another agent's observation changes ...
    with th.no_grad():
        x, y = policy.agent_obs(obs), policy.agent_obs(moved)
        assert x["middle"].shape == (5, 9)
        v_x, v_y = policy.predict_values("middle", x["middle"]), policy.predict_values("middle", y["middle"])
        assert not th.allclose(v_x, v_y)  # ... the central critic's value moves with it
        th.testing.assert_close(policy.predict_values("right", x["right"]), policy.predict_values("right", y["right"]))
    a_x, _ = model.predict(obs, deterministic=True)
    a_y, _ = model.predict(moved, deterministic=True)
    for i in range(5):  # the central agent's action is its own observation's alone
        np.testing.assert_array_equal(a_x[i]["middle"], a_y[i]["middle"])
    model.learn(400)
    assert model.rollout_buffer["middle"].observations.shape[-1] == 9  # the joint observation is what it trains on
    model.save(tmp_path / "c.zip")
    loaded = DualPPO.load(tmp_path / "c.zip")
    assert loaded.policy.central_agents == ("middle",)
    for p, q in zip(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0]):
        for a in AGENTS:
            np.testing.assert_array_equal(p[a], q[a])
    with th.no_grad():
        th.testing.assert_close(policy.predict_values("middle", policy.agent_obs(obs)["middle"]),
                                loaded.policy.predict_values("middle", loaded.policy.agent_obs(obs)["middle"]))
    with pytest.raises(ValueError, match="give the observations of every agent"):
        policy.agent_obs({"middle": obs["middle"]})
    with pytest.raises(ValueError, match="central_critic names unknown agents"):
        make(policy_kwargs={"central_critic": ["top"]})


def test_relabelled_episodes_carry_the_other_agents_observations_as_recorded():
    from sb3_dacmp.dual_ppo.buffers import HindsightRecorder

    class Keep:  # a relabeller that changes nothing: the replay is the episode
        agent, info_keys = "arm", ()

        def relabel(self, obs, infos):
            return obs, np.zeros(len(obs) - 1)

    rec = HindsightRecorder(Keep(), n_steps=4, n_envs=1, obs_dim=2, others={"bus": 3})
    arm = [np.full((1, 2), t, np.float32) for t in range(5)]
    bus = [np.full((1, 3), 10 + t, np.float32) for t in range(5)]
    for t in range(4):
        done = np.array([t == 3])
        infos = [{"terminal_observation": {"arm": arm[4][0], "bus": bus[4][0]}, "TimeLimit.truncated": True} if t == 3 else {}]
        rec.record(t, {"arm": arm[t], "bus": bus[t]}, np.array([t == 0]), infos, done)
    (obs, rewards, actions, truncated, others), = rec.relabelled_episodes(np.zeros((4, 1, 1)))
    np.testing.assert_array_equal(others["bus"], np.concatenate(bus)[:, :])  # the 4 steps and the terminal observation
    np.testing.assert_array_equal(obs, np.concatenate(arm))
    assert truncated


def test_central_critics_train_on_the_spacecraft_with_relabelling():
    """Both agents' critics on the joint observation, hindsight relabelling on: the relabelled arm
    samples carry the bus observation recorded beside them."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=50, batch_size=50, n_epochs=1, guidance="none",
                    her_updates=2, seed=0, policy_kwargs={"net_arch": [8], "central_critic": True})
    model.learn(100)
    joint = model.observation_space["manipulator"].shape[0] + model.observation_space["base"].shape[0]
    episodes = model.rollout_stats["her_episodes"]
    assert episodes >= 1 and model._her_data["observations"].shape == (50 * episodes, joint)
    assert model.rollout_buffer["base"].observations.shape[-1] == joint
