"""Residual policy learning (``DualPPO(residual=...)``): the env receives the prior's action plus
the agent's own, the agent trains on its own, and evaluation, save, load and resume keep the prior."""

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import VecEnvWrapper

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.evaluation import evaluate_expert, evaluate_model
from sb3_dacmp.experts import ExpertPolicy
from sb3_dacmp.experts.composite import CompositeExpert
from sb3_dacmp.experts.pid import PIDExpert

N_ENVS, N_STEPS = 3, 20


class Offset(ExpertPolicy):
    """A constant arm command that counts its steps (state to save and resume)."""

    agents = ("manipulator",)
    state_attrs = ("steps",)

    def __init__(self, n_envs=1, value=0.5):
        super().__init__(n_envs, value=value)
        self.value, self.steps = value, [0] * n_envs

    def _reset(self, i, info):
        self.steps[i] = 0

    def _act(self, infos):
        for i in range(self.n_envs):
            self.steps[i] += 1
        return {"manipulator": np.full((self.n_envs, 6), self.value)}


class Recorder(VecEnvWrapper):
    """Keeps the actions the envs were sent."""

    def __init__(self, venv):
        super().__init__(venv)
        self.sent = []

    def reset(self):
        return self.venv.reset()

    def step_async(self, actions):
        self.sent.append({a: np.array(v, copy=True) for a, v in actions.items()})
        self.venv.step_async(actions)

    def step_wait(self):
        return self.venv.step_wait()


def make(env, residual, seed=1, **kw):
    return DualPPO("DualAgentPolicy", env, n_steps=N_STEPS, batch_size=30, n_epochs=1, residual=residual, guidance="none",
                   her_updates=0, policy_kwargs=dict(net_arch=[16, 16]), seed=seed, **kw)


def test_env_gets_the_prior_plus_the_clipped_own_action_and_the_buffer_keeps_the_own():
    venv = SpaceManipulatorVecEnv(N_ENVS, episode_steps=10)
    venv.seed(0)
    rec = Recorder(venv)
    model = make(rec, Offset(N_ENVS, 0.5))
    model.learn(N_ENVS * N_STEPS)
    def unflat(x):  # the buffer is flattened by env after the update: back to (n_steps, n_envs, dim)
        return x.reshape(N_ENVS, N_STEPS, -1).swapaxes(0, 1)

    own = unflat(model.rollout_buffer["manipulator"].actions)  # what the arm is trained on
    sent = np.stack([s["manipulator"] for s in rec.sent])
    assert sent.shape == own.shape
    np.testing.assert_allclose(sent, np.clip(np.clip(own, -1, 1) + 0.5, -1, 1), rtol=0, atol=1e-6)
    assert not np.allclose(sent, np.clip(own, -1, 1))  # the prior's part is really in what was sent
    base_own = unflat(model.rollout_buffer["base"].actions)  # the prior does not act for the base: its action passes as it is
    np.testing.assert_allclose(np.stack([s["base"] for s in rec.sent]), np.clip(base_own, -1, 1), rtol=0, atol=1e-6)
    # the prior was reset at each episode start: 10-step episodes, so its counters are within one
    assert max(model.residual_expert.steps) <= 10


def _zero_mean(model):
    for agent in model.agents:
        net = model.policy.policies[agent].action_net
        th.nn.init.zeros_(net.weight)
        th.nn.init.zeros_(net.bias)


def test_a_zero_correction_evaluates_as_its_prior_alone():
    prior = {"class": "sb3_dacmp.experts.descent_prior", "kwargs": {"bend": 1.0, "clearance": 0.015}}
    model = make(SpaceManipulatorVecEnv(2), prior)
    _zero_mean(model)
    kw = {"backend": "momentum"}
    res = evaluate_model(model, episodes=6, seed=4, n_envs=2, env_kwargs=kw)
    ref = evaluate_expert(episodes=6, seed=4, n_envs=2, env_kwargs=kw, kind="descent-clear")  # the same prior
    assert res["config"]["residual"] == prior
    for a, b in zip(res["per_episode"], ref["per_episode"]):
        for key in ("success", "ape", "aoe", "abae", "collision"):
            assert a[key] == pytest.approx(b[key], abs=1e-9), key
    # and without the prior the same zero policy does something else (the arm stays put)
    model.residual_config = None
    bare = evaluate_model(model, episodes=6, seed=4, n_envs=2, env_kwargs=kw)
    assert [r["ape"] for r in bare["per_episode"]] != pytest.approx([r["ape"] for r in ref["per_episode"]])


def prior(n):
    return CompositeExpert(n, experts={"manipulator": Offset(n, 0.3), "base": PIDExpert(n)})


def snapshot(expert):
    state = expert.get_state()["parts"]
    pids = {k: np.nan_to_num(np.asarray(state["base"][k]), nan=-9.0).tolist() for k in ("sums", "prevs")}  # NaN: no step yet
    return state["manipulator"]["steps"], pids


def test_saved_residual_model_resumes_exactly(tmp_path):
    c = N_ENVS * N_STEPS

    def env():
        v = SpaceManipulatorVecEnv(N_ENVS, episode_steps=15)  # saves fall mid-episode
        v.seed(2)
        return v

    straight = make(env(), prior(N_ENVS))
    straight.learn(3 * c)
    first = make(env(), prior(N_ENVS))
    first.learn(c)
    first.save(tmp_path / "ckpt")
    resumed = DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(N_ENVS, episode_steps=15), residual=prior(N_ENVS), resume=True)
    assert resumed.residual_config == straight.residual_config
    assert snapshot(resumed.residual_expert) == snapshot(first.residual_expert)  # the counters and the PID's integrators
    resumed.learn(2 * c, reset_num_timesteps=False)
    for (k1, p1), (k2, p2) in zip(straight.policy.state_dict().items(), resumed.policy.state_dict().items()):
        th.testing.assert_close(p1, p2, rtol=0, atol=0, msg=k1)
    assert snapshot(resumed.residual_expert) == snapshot(straight.residual_expert)


def test_saved_config_rebuilds_the_prior_on_load(tmp_path):
    spec = {"class": "sb3_dacmp.experts.descent_prior", "kwargs": {"bend": 1.0, "clearance": 0.015}}
    make(SpaceManipulatorVecEnv(2), spec).save(tmp_path / "m")
    loaded = DualPPO.load(tmp_path / "m", env=SpaceManipulatorVecEnv(2))
    assert loaded.residual_config == spec and loaded.residual_expert.to_config()["class"].endswith("CompositeExpert")
    old = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=N_STEPS, batch_size=30, guidance="none", seed=0)
    assert old.residual_config is None and old.residual_expert is None


def test_residual_refuses_what_it_cannot_honour():
    env = SpaceManipulatorVecEnv(2)
    with pytest.raises(ValueError, match="guidance='none'"):
        DualPPO("DualAgentPolicy", env, n_steps=N_STEPS, residual=prior(2), guidance="tesg", expert=prior(2), her_updates=0)
    with pytest.raises(ValueError, match="her_updates=0"):
        DualPPO("DualAgentPolicy", env, n_steps=N_STEPS, residual=prior(2), guidance="none")
    with pytest.raises(ValueError, match="shield"):
        DualPPO("DualAgentPolicy", env, n_steps=N_STEPS, residual=prior(2), guidance="none", her_updates=0, shield=True)
    residual = make(env, prior(2))
    with pytest.raises(ValueError, match="residual model: predict.. would return its corrections"):
        residual.predict(env.reset())  # SB3's EvalCallback would have scored the corrections alone
    model = DualPPO("DualAgentPolicy", env, n_steps=N_STEPS, batch_size=30, guidance="none", seed=0)
    with pytest.raises(ValueError, match="no residual prior"):
        model.residual_actions({"manipulator": np.zeros((2, 6))}, [{}, {}])


def test_the_replay_command_adds_the_prior_too():
    from envs.space_manipulator import SpaceManipulatorEnv
    from sb3_dacmp.enjoy import replay_policy
    from sb3_dacmp.experts.descent import CLEAR, descent_prior

    model = make(SpaceManipulatorVecEnv(2), {"class": "sb3_dacmp.experts.descent_prior", "kwargs": dict(CLEAR)})
    _zero_mean(model)
    env, policy = replay_policy(SpaceManipulatorEnv(backend="momentum", episode_steps=12), model, deterministic=True)
    twin = descent_prior(1, **CLEAR)
    largest = 0.0
    for episode in range(2):  # the second episode checks that the prior was reset
        obs, info = env.reset(seed=episode)
        twin.reset(0, info)
        for _ in range(12):
            action = policy(obs, info)
            want = twin.act([info])
            for a in ("manipulator", "base"):
                np.testing.assert_allclose(action[a], np.clip(want[a][0], -1, 1), rtol=0, atol=1e-6)
            largest = max(largest, float(np.abs(action["manipulator"]).max()))
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
    assert largest > 0.1  # the arm moved: the replayed actions are the prior's, not the zero correction
