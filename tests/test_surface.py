"""DualPPO refuses what it would otherwise silently ignore; linear blending in the paper's form."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecNormalize

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualAgentPolicy, DualPPO
from sb3_dacmp.experts import ExpertPolicy

SMALL = dict(n_steps=10, batch_size=20, n_epochs=1, policy_kwargs=dict(net_arch=[8]), seed=0)


def test_norm_reward_is_refused_at_init_and_set_env():
    with pytest.raises(ValueError, match="norm_reward=True"):
        DualPPO("DualAgentPolicy", VecNormalize(SpaceManipulatorVecEnv(2), norm_obs=False), guidance="none", **SMALL)
    m = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), guidance="none", **SMALL)
    with pytest.raises(ValueError, match="norm_reward=True"):
        m.set_env(VecNormalize(SpaceManipulatorVecEnv(2), norm_obs=False))


def test_norm_obs_with_relabelling_is_refused_unless_relabelling_is_off():
    venv = lambda: VecNormalize(SpaceManipulatorVecEnv(2), norm_obs=True, norm_reward=False)  # noqa: E731
    with pytest.raises(ValueError, match="relabeller=None or her_updates=0"):
        DualPPO("DualAgentPolicy", venv(), guidance="none", **SMALL)
    assert DualPPO("DualAgentPolicy", venv(), guidance="none", relabeller=None, **SMALL).relabeller is None
    assert DualPPO("DualAgentPolicy", venv(), guidance="none", her_updates=0, **SMALL).relabeller is not None


def test_the_policy_knows_no_agent_by_name_and_dualppo_gives_the_envs_sizes():
    """DualAgentPolicy alone gives every agent without a size SB3's (64, 64), the spacecraft's
    "manipulator" too; DualPPO on the spacecraft's env writes the sizes registered for its id."""
    obs = spaces.Dict({"manipulator": spaces.Box(-1, 1, (4,)), "base": spaces.Box(-1, 1, (3,))})
    act = spaces.Dict({"manipulator": spaces.Box(-1, 1, (2,)), "base": spaces.Box(-1, 1, (3,))})
    hidden = lambda pol, a: [m.out_features for m in pol.policies[a].mlp_extractor.policy_net if isinstance(m, th.nn.Linear)]  # noqa: E731
    policy = DualAgentPolicy(obs, act, lambda _: 1e-3, agent_kwargs={"base": {"net_arch": [8]}})
    assert hidden(policy, "manipulator") == [64, 64] and hidden(policy, "base") == [8]
    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=16, guidance="none")
    assert hidden(model.policy, "manipulator") == [256, 256, 128] and hidden(model.policy, "base") == [32, 128, 32]


class Plus(ExpertPolicy):
    agents = ("manipulator",)

    def _reset(self, i, info):
        pass

    def _act(self, infos):
        return {"manipulator": np.full((self.n_envs, 6), 0.5)}


class Capture(BaseCallback):
    def _on_rollout_start(self):
        self.own, self.executed = [], []

    def _on_step(self):
        self.own.append(np.array(self.locals["actions"]["manipulator"]))
        self.executed.append(np.array(self.locals["executed"]["manipulator"]))
        return True


def test_linear_blending_executes_the_blend_and_trains_on_the_agents_own_action():
    m = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), guidance="linear", expert=Plus(2), k_g=10, **SMALL)
    cb = Capture()
    m.learn(20, callback=cb)  # one rollout at k = 0: w = p(0) = 0.3
    own, executed = np.stack(cb.own), np.stack(cb.executed)
    np.testing.assert_allclose(executed, 0.3 * np.clip(own, -1, 1) + 0.7 * 0.5, rtol=0, atol=1e-6)
    # the buffer after train(): flattened env by env (SB3's swap_and_flatten)
    stored = m.rollout_buffer["manipulator"].actions
    flat = lambda x: x.transpose(1, 0, 2).reshape(stored.shape)  # noqa: E731
    np.testing.assert_allclose(stored, flat(own), rtol=0, atol=1e-6)  # a_theta, not the blend
    assert np.abs(stored - flat(executed)).max() > 0.1


def test_a_reward_wrapper_is_reported_not_silently_ignored():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    class Scale(VecEnvWrapper):
        def reset(self):
            return self.venv.reset()

        def step_wait(self):
            obs, r, d, i = self.venv.step_wait()
            return obs, 10 * r, d, i

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the plain env: no warning
        DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), guidance="none", **SMALL).learn(20)
    m = DualPPO("DualAgentPolicy", Scale(SpaceManipulatorVecEnv(2)), guidance="none", **SMALL)
    with pytest.warns(UserWarning, match="differs from the sum of info"):
        m.learn(20)
