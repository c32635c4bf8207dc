"""Exact resume: a run saved after update k and loaded with ``resume=True`` continues exactly
as the uninterrupted run does, with guidance, relabelling and episodes in flight."""

import numpy as np
import pytest
import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.experts import ExpertPolicy
from sb3_dacmp.experts.composite import CompositeExpert
from sb3_dacmp.experts.pid import PIDExpert


class ScriptedArm(ExpertPolicy):
    """A deterministic arm expert with per-episode state (a step counter): no planner time
    budget, so two runs of it are identical and a restore of its state is visible."""

    agents = ("manipulator",)
    state_attrs = ("steps",)

    def __init__(self, n_envs=1):
        super().__init__(n_envs)
        self.steps = [0] * n_envs

    def _reset(self, i, info):
        self.steps[i] = 0

    def _act(self, infos):
        out = np.zeros((self.n_envs, 6))
        for i, info in enumerate(infos):
            phase = 0.3 * self.steps[i]
            out[i] = 0.5 * np.sin(phase + np.arange(6)) - 0.2 * np.tanh(np.asarray(info["joint_angles"]) - 1.0)
            self.steps[i] += 1
        return {"manipulator": out}


def expert(n):
    return CompositeExpert(n, experts={"manipulator": ScriptedArm(n), "base": PIDExpert(n)})


N_ENVS, N_STEPS = 4, 30  # 30 steps per rollout, 50-step episodes: every save falls mid-episode


def make(seed=3, **kw):
    venv = SpaceManipulatorVecEnv(N_ENVS)
    venv.seed(seed)
    return DualPPO("DualAgentPolicy", venv, n_steps=N_STEPS, batch_size=40, n_epochs=2, expert=expert(N_ENVS), k_g=4,
                   her_updates=4, policy_kwargs=dict(net_arch=[16, 16]), seed=seed, **kw)


def _assert_same(a, b):
    for (k1, p1), (k2, p2) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        assert k1 == k2
        th.testing.assert_close(p1, p2, rtol=0, atol=0, msg=k1)
    for agent in a.agents:
        s1 = a.policy.policies[agent].optimizer.state_dict()["state"]
        s2 = b.policy.policies[agent].optimizer.state_dict()["state"]
        for key in s1:
            for name in s1[key]:
                th.testing.assert_close(s1[key][name], s2[key][name], rtol=0, atol=0)


@pytest.mark.parametrize("reward_scaling", [False, True])
def test_resumed_run_continues_exactly(tmp_path, reward_scaling):
    c = N_ENVS * N_STEPS
    straight = make(reward_scaling=reward_scaling)
    straight.learn(4 * c)  # the 4th rollout (steps 90-120) finishes the second episodes
    first = make(reward_scaling=reward_scaling)
    first.learn(c)
    assert first.guidance.active(first.n_updates_done) and first.relabeller is not None
    first.save(tmp_path / "ckpt")
    resumed = DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(N_ENVS), expert=expert(N_ENVS), resume=True)
    resumed.learn(3 * c, reset_num_timesteps=False)
    assert resumed.n_updates_done == straight.n_updates_done == 4
    assert resumed.num_timesteps == straight.num_timesteps
    _assert_same(straight, resumed)
    if reward_scaling:  # the return statistics and the returns in flight continued too
        for a in straight.agents:
            assert resumed.reward_rms[a].var == straight.reward_rms[a].var and resumed.reward_rms[a].count == straight.reward_rms[a].count
            np.testing.assert_array_equal(resumed._running_returns[a], straight._running_returns[a])
    # the guidance draws continued (the generator's state matches the uninterrupted run's)
    assert resumed._guidance_rng.bit_generator.state == straight._guidance_rng.bit_generator.state
    # the rollout statistics of the last update match too (same episodes, same expert share)
    assert straight.rollout_stats["episodes"] == N_ENVS
    for key in ("expert_fraction", "episodes", "her_episodes", "ASR", "APE"):
        assert resumed.rollout_stats[key] == straight.rollout_stats[key], key


def test_plain_load_resets_and_differs_from_resume(tmp_path):
    """Without resume=True the env is reset (SB3's behaviour): the run goes on from fresh
    episodes, so it differs from the uninterrupted one; the check shows the test above can fail."""
    c = N_ENVS * N_STEPS
    straight = make()
    straight.learn(2 * c)
    first = make()
    first.learn(c)
    first.save(tmp_path / "ckpt")
    plain = DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(N_ENVS), expert=expert(N_ENVS))
    plain.learn(c, reset_num_timesteps=False)
    diffs = [not th.equal(p1, p2) for p1, p2 in zip(straight.policy.state_dict().values(), plain.policy.state_dict().values())]
    assert any(diffs)


def test_resume_needs_the_env_and_validates(tmp_path):
    m = make()
    m.learn(N_ENVS * N_STEPS)
    m.save(tmp_path / "ckpt")
    with pytest.raises(ValueError, match="needs the env"):
        DualPPO.load(tmp_path / "ckpt", resume=True)
    with pytest.raises(ValueError, match="resume must be True or False"):
        DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(N_ENVS), resume="yes")
    with pytest.raises(ValueError, match="state is of 4"):
        venv = SpaceManipulatorVecEnv(2)
        venv.set_state(m.env.unwrapped.get_state())


def test_relabeller_choice_survives_save_load(tmp_path):
    m = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=10, batch_size=10, n_epochs=1, guidance="none",
                relabeller=None, policy_kwargs=dict(net_arch=[8]), seed=0)
    assert m.relabeller is None
    m.save(tmp_path / "m")
    loaded = DualPPO.load(tmp_path / "m", env=SpaceManipulatorVecEnv(2))
    assert loaded.relabeller is None and loaded.n_updates_done < loaded.her_updates


def test_set_env_adds_vec_monitor():
    from stable_baselines3.common.vec_env import VecMonitor, is_vecenv_wrapped

    m = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=10, batch_size=10, n_epochs=1, guidance="none",
                policy_kwargs=dict(net_arch=[8]), seed=0)
    m.set_env(SpaceManipulatorVecEnv(2))
    assert is_vecenv_wrapped(m.get_env(), VecMonitor)
    m.learn(120)  # 6 updates of 10 steps per env: the 50-step episodes finish and reach ep_info_buffer
    assert len(m.ep_info_buffer) > 0


def test_sb3_save_load_surface(tmp_path):
    """sb3-contrib's save/load checks: set_parameters (exact match), exclude, policy-only save/load."""
    from sb3_dacmp import DualAgentPolicy

    a = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=10, batch_size=10, n_epochs=2, guidance="none",
                policy_kwargs=dict(net_arch=[8]), seed=0)
    a.learn(20)
    b = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=10, batch_size=10, n_epochs=2, guidance="none",
                policy_kwargs=dict(net_arch=[8]), seed=1)
    obs = a.env.reset()
    assert not np.allclose(a.predict(obs, deterministic=True)[0][0]["manipulator"], b.predict(obs, deterministic=True)[0][0]["manipulator"])
    b.set_parameters(a.get_parameters(), exact_match=True)
    for x, y in zip(a.predict(obs, deterministic=True)[0], b.predict(obs, deterministic=True)[0]):
        np.testing.assert_array_equal(x["manipulator"], y["manipulator"])
    params = a.get_parameters()
    params["policy"] = {k: v for k, v in params["policy"].items() if "base" not in k}
    with pytest.raises(Exception):
        b.set_parameters(params, exact_match=True)
    a.save(tmp_path / "m", exclude=["n_epochs"])
    assert DualPPO.load(tmp_path / "m").n_epochs == 9  # excluded: the constructor's default
    a.policy.save(tmp_path / "policy.pth")
    policy = DualAgentPolicy.load(tmp_path / "policy.pth")
    for x, y in zip(a.predict(obs, deterministic=True)[0], [policy.predict(obs, deterministic=True)[0]][0]):
        np.testing.assert_array_equal(x["base"], y["base"])


def test_save_deflates_every_member_and_loads_the_same_model(tmp_path):
    """``DualPPO.save`` writes SB3's members deflated (SB3 stores them uncompressed), to a path
    (given SB3's ``.zip`` suffix) or an open file alike, and either loads to the same weights."""
    import io
    import json
    import zipfile

    a = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=10, batch_size=10, n_epochs=2, guidance="none",
                policy_kwargs=dict(net_arch=[8]), seed=0)
    a.learn(20)
    a.save(tmp_path / "m")
    buf = io.BytesIO()
    a.save(buf)
    with zipfile.ZipFile(tmp_path / "m.zip") as on_disk, zipfile.ZipFile(io.BytesIO(buf.getvalue())) as in_memory:
        infos = on_disk.infolist()
        assert {"data", "policy.pth", "pytorch_variables.pth", "_stable_baselines3_version"} <= set(on_disk.namelist())
        assert all(i.compress_type == zipfile.ZIP_DEFLATED for i in infos)
        assert sum(i.compress_size for i in infos) < sum(i.file_size for i in infos)
        assert on_disk.namelist() == in_memory.namelist()
        for name in on_disk.namelist():  # "data" pickles objects whose bytes vary between two saves
            if name.endswith(".pth"):
                assert on_disk.read(name) == in_memory.read(name), name
        assert json.loads(on_disk.read("data")).keys() == json.loads(in_memory.read("data")).keys()
    obs = a.env.reset()
    for source in (tmp_path / "m", io.BytesIO(buf.getvalue())):
        b = DualPPO.load(source)
        for name, p in a.policy.state_dict().items():
            assert th.equal(p, b.policy.state_dict()[name]), name
        for agent in ("manipulator", "base"):
            np.testing.assert_array_equal(a.predict(obs, deterministic=True)[0][0][agent],
                                          b.predict(obs, deterministic=True)[0][0][agent])
