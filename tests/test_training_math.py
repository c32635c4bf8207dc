"""What DualPPO trains on, checked against independent recomputations: each agent's own reward
in its buffer, the timeout bootstrap, the GAE recursion, the number of gradient steps, the
relabelled samples in train(), the parameter groups and what predict returns."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from envs.space_manipulator.relabel import HindsightRelabeller
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO

TINY = dict(net_arch=[16, 16])


def small(n_envs=2, n_steps=15, **kw):
    # fp32: these tests count the samples evaluate_actions sees per minibatch; bf16 adds one pass over
    # the buffer before the first step to recompute the log-probabilities (tests/test_dual_ppo.py)
    args = dict(n_steps=n_steps, batch_size=10, n_epochs=2, guidance="none", policy_kwargs=TINY, seed=1, her_updates=0,
                train_precision="fp32")
    args.update(kw)
    return DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(n_envs, episode_steps=10), **args)


def count_optimizer_steps(m):
    """{agent: number of optimizer steps}, counted from now on (each agent's Adam step wrapped)."""
    steps = {a: 0 for a in m.agents}
    for a in m.agents:
        opt = m.policy.policies[a].optimizer
        orig = opt.step

        def counted(*args, _a=a, _orig=orig, **kw):
            steps[_a] += 1
            return _orig(*args, **kw)
        opt.step = counted
    return steps


def count_training_samples(m):
    """{agent: samples evaluate_actions sees in training mode}, counted from now on."""
    samples = {a: 0 for a in m.agents}
    orig_eval = m.policy.evaluate_actions

    def seen(agent, obs, actions):
        if m.policy.training:
            samples[agent] += len(actions)
        return orig_eval(agent, obs, actions)
    m.policy.evaluate_actions = seen
    return samples


class Record(BaseCallback):
    """Per step, from the rollout's locals: each agent's info reward, the dones, and the value
    of the terminal observation under the policy of that moment (computed here, independently)."""

    def _on_rollout_start(self):
        self.rewards, self.dones, self.v_term = [], [], []

    def _on_step(self):
        loc, m = self.locals, self.model
        self.rewards.append({a: np.array([i["rewards"][a] for i in loc["infos"]]) for a in m.agents})
        self.dones.append(np.array(loc["dones"]))
        v = {a: np.zeros(m.n_envs) for a in m.agents}
        for i in np.flatnonzero(loc["dones"]):
            assert loc["infos"][i]["TimeLimit.truncated"]
            for a in m.agents:
                x = m.policy.normalize(a, th.as_tensor(loc["infos"][i]["terminal_observation"][a][None]).float())
                with th.no_grad():
                    v[a][i] = float(m.policy.policies[a].predict_values(x)[0, 0])
        self.v_term.append(v)
        return True

    def _on_rollout_end(self):
        m = self.model
        last = m.policy.agent_obs(self.locals["new_obs"])
        with th.no_grad():
            self.v_last = {a: m.policy.predict_values(a, last[a]).numpy().ravel() for a in m.agents}
        self.buffers = {a: {k: np.array(getattr(m.rollout_buffer[a], k)) for k in ("rewards", "values", "advantages", "returns", "episode_starts")}
                        for a in m.agents}


def test_each_agent_trains_on_its_own_reward_with_the_timeout_bootstrap_and_gae():
    m = small()
    cb = Record()
    m.learn(30, callback=cb)  # one rollout of 15 steps per env: the 10-step episodes time out once
    g, lam = m.gamma, m.gae_lambda
    dones = np.stack(cb.dones)
    assert dones.any() and not dones.all()
    for a in m.agents:
        buf = cb.buffers[a]
        r_info = np.stack([r[a] for r in cb.rewards])
        v_term = np.stack([v[a] for v in cb.v_term])
        # own reward; at a timeout plus gamma V(terminal observation)
        np.testing.assert_allclose(buf["rewards"], r_info + g * v_term * dones, rtol=0, atol=1e-5)
        # GAE, recomputed backwards: a timeout ends the recursion (its bootstrap is in the reward)
        values, adv = buf["values"], np.zeros_like(buf["values"])
        nxt_adv, nxt_v = np.zeros(m.n_envs), cb.v_last[a]
        for t in reversed(range(len(values))):
            live = 1.0 - dones[t]  # the step after t starts a new episode where dones[t]
            delta = buf["rewards"][t] + g * nxt_v * live - values[t]
            adv[t] = delta + g * lam * live * nxt_adv
            nxt_adv, nxt_v = adv[t], values[t]
        np.testing.assert_allclose(buf["advantages"], adv, rtol=0, atol=1e-5)
        np.testing.assert_allclose(buf["returns"], adv + values, rtol=0, atol=1e-5)
    # the two agents' rewards differ, so a buffer holding the other's would fail above
    assert not np.allclose(cb.buffers["manipulator"]["rewards"], cb.buffers["base"]["rewards"])


def test_gradient_steps_and_relabelled_samples_reach_train():
    wide = HindsightRelabeller(workspace=(0.0, 5.0))  # every final pose accepted
    m = small(n_steps=10, her_updates=1, relabeller=wide, batch_size=8, n_epochs=3, her_minibatches="extra")
    steps = count_optimizer_steps(m)
    samples = count_training_samples(m)
    m.learn(20)  # one update, C = 20; both 10-step episodes relabelled: the manipulator sees 40
    her = m._her_data
    assert her["episodes"] == 2 and len(her["actions"]) == 20
    assert samples == {"manipulator": 3 * 40, "base": 3 * 20}
    assert steps == {"manipulator": 3 * 5, "base": 3 * 3}  # ceil(40 / 8) and ceil(20 / 8) per epoch
    # what the update reports (the speed benchmark's floor is computed from these)
    assert {k: m.timings[k] for k in ("gradient_steps_manipulator", "gradient_steps_base", "minibatch_manipulator")} == \
        {"gradient_steps_manipulator": 15, "gradient_steps_base": 9, "minibatch_manipulator": 8}


def test_bf16_takes_the_same_gradient_steps_with_one_extra_pass_to_recompute_log_probs():
    wide = HindsightRelabeller(workspace=(0.0, 5.0))
    m = small(n_steps=10, her_updates=1, relabeller=wide, batch_size=8, n_epochs=3, her_minibatches="extra",
              train_precision="bf16")
    steps = count_optimizer_steps(m)
    samples = count_training_samples(m)
    m.learn(20)
    assert steps == {"manipulator": 3 * 5, "base": 3 * 3}  # as in fp32 above
    assert samples == {"manipulator": 4 * 40, "base": 4 * 20}  # 3 epochs + the recompute over every sample


def test_parameter_groups_hold_the_actor_and_the_critic():
    m = small()
    for a in m.agents:
        p = m.policy.policies[a]
        groups = {g["name"]: {id(x) for x in g["params"]} for g in p.optimizer.param_groups}
        critic = {id(x) for x in list(p.mlp_extractor.value_net.parameters()) + list(p.value_net.parameters())}
        actor = {id(x) for x in list(p.mlp_extractor.policy_net.parameters()) + list(p.action_net.parameters())} | {id(p.log_std)}
        assert groups == {"actor": actor, "critic": critic}
        assert {g["name"]: g["lr"] for g in p.optimizer.param_groups} == {"actor": 2e-4, "critic": 1e-4}


def test_predict_returns_the_clipped_mean_of_the_normalised_observation():
    m = small()
    obs = m.env.reset()
    got = m.predict(obs, deterministic=True)[0]
    for a in m.agents:
        nz = m.policy.normalizers[a]
        x = th.clamp((th.as_tensor(obs[a]).float() - nz.mean.float()) / th.sqrt(nz.var.float() + 1e-8), -10, 10)
        p = m.policy.policies[a]
        mean = p.action_net(p.mlp_extractor.forward_actor(x)).detach().numpy()
        np.testing.assert_allclose(np.stack([g[a] for g in got]), np.clip(mean, -1, 1), rtol=0, atol=1e-6)
    # predict puts every sub-policy in evaluation mode, also one switched to training on its own
    m.policy.set_training_mode(False)
    m.policy.policies["base"].set_training_mode(True)
    m.predict(obs, deterministic=True)
    assert not any(mod.training for p in m.policy.policies.values() for mod in p.modules())


def test_fixed_her_minibatches_keep_the_gradient_steps_and_separate_clipping_clips_each_group(monkeypatch):
    wide = HindsightRelabeller(workspace=(0.0, 5.0))
    m = small(n_steps=10, her_updates=1, relabeller=wide, batch_size=8, n_epochs=3, grad_clip="separate")  # "fixed": the default
    steps = count_optimizer_steps(m)
    clipped = []
    real_clip = th.nn.utils.clip_grad_norm_

    def record(params, max_norm, *args, **kw):
        params = list(params)
        clipped.append({id(p) for p in params})
        return real_clip(params, max_norm, *args, **kw)
    monkeypatch.setattr(th.nn.utils, "clip_grad_norm_", record)
    m.learn(20)
    assert len(m._her_data["actions"]) == 20  # 40 manipulator samples, as above
    assert steps == {"manipulator": 3 * 3, "base": 3 * 3}  # ceil(20 / 8) minibatches per epoch, also with HER
    assert (m.timings["gradient_steps_manipulator"], m.timings["minibatch_manipulator"], m.timings["minibatch_base"]) == (9, 14, 8)
    groups = [{id(p) for p in g["params"]} for a in m.agents for g in m.policy.policies[a].optimizer.param_groups]
    assert all(c in groups for c in clipped) and len(clipped) == 2 * (9 + 9)
    with pytest.raises(ValueError, match="grad_clip must be"):
        small(grad_clip="both")
    with pytest.raises(ValueError, match="her_minibatches must be"):
        small(her_minibatches="more")


def test_gradient_steps_option_runs_exactly_k_minibatches_over_fresh_shuffles():
    """gradient_steps = K: K minibatch updates per agent (a partial last pass), every sample of the
    buffer seen in each whole pass; refused together with n_epochs."""
    m = small(n_steps=10, batch_size=8, n_epochs=None, gradient_steps=7)  # C = 20: 3 minibatches per pass
    steps = count_optimizer_steps(m)
    seen = {a: [] for a in m.agents}
    orig_eval = m.policy.evaluate_actions

    def record(agent, obs, actions):
        if m.policy.training:
            seen[agent].append(len(actions))
        return orig_eval(agent, obs, actions)
    m.policy.evaluate_actions = record
    m.learn(20)
    assert steps == {"manipulator": 7, "base": 7}
    assert seen["manipulator"] == [8, 8, 4, 8, 8, 4, 8]  # two whole passes over 20 samples, then one minibatch
    with pytest.raises(ValueError, match="not both"):
        small(n_epochs=3, gradient_steps=5)
    with pytest.raises(ValueError, match="gradient_steps must be an integer"):
        small(n_epochs=None, gradient_steps=0)
