"""DualPPO's demonstration term (DAPG): a demonstration set collected from an expert, its weight
decaying per update, the set checked on load by its digest, and exact resume with it."""

import numpy as np
import pytest
import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.dual_ppo.demonstrations import (collect_demonstrations, digest, load_demonstrations,
                                               save_demonstrations)
from sb3_dacmp.experts import ExpertPolicy

from .test_resume import _assert_same


class ConstantArm(ExpertPolicy):
    """Commands the same normalised joint velocities on every step (some beyond the action bound)."""

    agents = ("manipulator",)

    def __init__(self, n_envs=1, value=(0.6, -0.4, 0.2, 1.7, 0.0, -0.3)):
        super().__init__(n_envs)
        self.value = np.asarray(value, float)
        self.resets = 0

    def _reset(self, i, info):
        self.resets += 1

    def _act(self, infos):
        return {"manipulator": np.tile(self.value, (self.n_envs, 1))}


def demos(n_envs=2, episodes=4, steps=5, keep=None):
    twin = SpaceManipulatorVecEnv(n_envs, episode_steps=steps)
    twin.seed(0)
    first = twin.reset()  # what the collector's own (identically seeded) reset gives
    env = SpaceManipulatorVecEnv(n_envs, episode_steps=steps)
    env.seed(0)
    expert = ConstantArm(n_envs)
    got = collect_demonstrations(expert, env, episodes, keep=keep)
    return got, first, expert


def test_collect_keeps_the_experts_clipped_actions_and_every_agents_observation_on_the_same_rows():
    got, first, expert = demos()
    assert set(got["actions"]) == {"manipulator"}  # the agents the expert acts for
    assert set(got["observations"]) == {"manipulator", "base"}  # every agent (a central critic reads them all)
    arm, obs = got["actions"]["manipulator"], got["observations"]
    spaces = SpaceManipulatorVecEnv(1).observation_space
    assert obs["manipulator"].shape == (4 * 5,) + spaces["manipulator"].shape and arm.shape == (20, 6)
    assert obs["base"].shape == (20,) + spaces["base"].shape
    np.testing.assert_array_equal(arm, np.tile(np.clip(expert.value, -1, 1), (20, 1)).astype(np.float32))
    for a in ("manipulator", "base"):  # row 0: the reset state of env 0, seeded alike
        np.testing.assert_allclose(obs[a][0], first[a][0], rtol=0, atol=0)
    assert expert.resets == 2 + 4  # every env at the start and after each ended episode
    with pytest.raises(ValueError, match="none of the 4"):
        demos(keep=lambda info: False)
    ended = []
    some, _, _ = demos(keep=lambda info: ended.append(1) or len(ended) % 2 == 0)  # every second episode
    assert len(ended) == 4 and len(some["actions"]["manipulator"]) == len(some["observations"]["base"]) == 2 * 5


def test_rows_are_steps_of_one_episode_for_every_agent():
    """Row i+1 is the step after row i in both agents' observations: the base's attitude error
    moves as the arm's constant command turns the bus, in the rows of the arm's own steps."""
    got, _, _ = demos(n_envs=1, episodes=1, steps=5)
    env = SpaceManipulatorVecEnv(1, episode_steps=5)
    env.seed(0)
    obs = env.reset()
    value = np.clip(ConstantArm().value, -1, 1).astype(np.float32)[None]
    for t in range(5):
        for a in ("manipulator", "base"):
            np.testing.assert_array_equal(got["observations"][a][t], obs[a][0])
        obs, _, _, _ = env.step({"manipulator": value, "base": np.zeros((1, 3), np.float32)})


def test_save_load_digest_round_trip(tmp_path):
    got, _, _ = demos()
    save_demonstrations(tmp_path / "d.npz", got)
    back = load_demonstrations(tmp_path / "d.npz")
    assert digest(back) == digest(got)
    back["actions"]["manipulator"][0, 0] += 1e-3
    assert digest(back) != digest(got)
    back = load_demonstrations(tmp_path / "d.npz")
    back["observations"]["base"][3, 1] += 1e-3  # an observation the arm's own entries do not show
    assert digest(back) != digest(got)


def make(demonstrations, seed=0, **kw):
    venv = SpaceManipulatorVecEnv(2)
    venv.seed(seed)
    kw = {"n_epochs": 2, **kw}
    return DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=20, guidance="none",
                   policy_kwargs=dict(net_arch=[16]), seed=seed, demonstrations=demonstrations, **kw)


def env_demos(n=200, seed=0):
    """Demonstrations on observations of the default env: the arm's action 0.6 on every joint."""
    venv = SpaceManipulatorVecEnv(2)
    rng = np.random.default_rng(seed)
    obs = {a: rng.normal(size=(n,) + venv.observation_space[a].shape).astype(np.float32) for a in venv.observation_space.spaces}
    return {"observations": obs, "actions": {"manipulator": np.full((n, 6), 0.6, np.float32)}}


def mean_action(model, obs):
    """The arm's deterministic action as the model predicts it (normalised, joint where central)."""
    with th.no_grad():
        inputs = model.policy.agent_obs(obs)["manipulator"]
        return model.policy.policies["manipulator"].get_distribution(inputs).distribution.mean.numpy()


def test_the_term_pulls_the_actor_mean_to_the_demonstrations():
    d = env_demos()
    obs = {a: x[:50] for a, x in d["observations"].items()}
    with_term = make(d, demo_coef=5.0, demo_decay=0.9, learning_rate=1e-2, n_epochs=10)
    without = make(d, demo_coef=0.0, learning_rate=1e-2, n_epochs=10)
    before = mean_action(with_term, obs)
    np.testing.assert_array_equal(before, mean_action(without, obs))  # same seed, same start
    with_term.learn(3 * 40)
    without.learn(3 * 40)
    err = lambda m: float(np.mean((mean_action(m, obs) - 0.6) ** 2))
    assert err(with_term) < 0.5 * err(without)
    assert "demo_loss_manipulator" in with_term.timings and "demo_loss_manipulator" not in without.timings
    assert "demo_loss_base" not in with_term.timings  # the set holds the arm only


def test_the_weight_is_coef_times_decay_per_completed_update():
    model = make(env_demos(), demo_coef=2.0, demo_decay=0.5)
    seen = []
    for k in range(3):
        model.learn(40, reset_num_timesteps=k == 0)
        seen.append(model.timings["demo_weight_manipulator"])
    assert seen == [2.0, 2.0 * 0.5, 2.0 * 0.25]


def test_checks_name_the_argument():
    d = env_demos()
    with pytest.raises(ValueError, match="demo_coef > 0 needs demonstrations"):
        make(None, demo_coef=1.0)
    with pytest.raises(ValueError, match="demo_decay must be"):
        make(d, demo_coef=1.0, demo_decay=0.0)
    with pytest.raises(ValueError, match="demo_coef names agents"):
        make(d, demo_coef={"wheel": 1.0})
    with pytest.raises(ValueError, match="hold no actions"):
        make(d, demo_coef={"base": 1.0})
    bad = {"observations": {**d["observations"], "manipulator": d["observations"]["manipulator"][:, :5]}, "actions": d["actions"]}
    with pytest.raises(ValueError, match=r"demonstrations\['observations'\]\['manipulator'\] has shape \(200, 5\)"):
        make(bad, demo_coef=1.0)
    short = {"observations": {**d["observations"], "base": d["observations"]["base"][:150]}, "actions": d["actions"]}
    with pytest.raises(ValueError, match="same number of rows.*'observations/base': 150"):
        make(short, demo_coef=1.0)
    arm_only = {"observations": {"manipulator": d["observations"]["manipulator"]}, "actions": d["actions"]}
    with pytest.raises(ValueError, match="must hold every agent of the env"):
        make(arm_only, demo_coef=1.0)
    with pytest.raises(ValueError, match="demonstrations must be"):
        make({"manipulator": {"observations": d["observations"]["manipulator"], "actions": d["actions"]["manipulator"]}}, demo_coef=1.0)
    with pytest.raises(ValueError, match="demo_coef must be"):
        make(d, demo_coef=-1.0)


def test_saved_model_records_the_digest_and_resumes_exactly_with_its_set(tmp_path):
    d = env_demos()
    straight = make(d, demo_coef=1.0, demo_decay=0.9)
    straight.learn(3 * 40)
    first = make(d, demo_coef=1.0, demo_decay=0.9)
    first.learn(40)
    first.save(tmp_path / "ckpt")
    # without the set: predicts, refuses to train
    plain = DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(2))
    plain.predict(plain.env.reset(), deterministic=True)
    with pytest.raises(ValueError, match="loaded without its demonstrations"):
        plain.learn(40, reset_num_timesteps=False)
    other = env_demos(seed=1)
    with pytest.raises(ValueError, match="not the set this model was trained with"):
        DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(2), demonstrations=other)
    save_demonstrations(tmp_path / "d.npz", d)
    resumed = DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(2), resume=True, demonstrations=str(tmp_path / "d.npz"))
    resumed.learn(2 * 40, reset_num_timesteps=False)
    assert resumed.n_updates_done == straight.n_updates_done == 3
    _assert_same(straight, resumed)


def test_the_term_trains_on_the_inputs_the_policy_reads_normalised_and_joint_for_a_central_critic():
    """The target depends on the observation, and the observations sit far from the running
    statistics' start: the term must fit the actor where prediction reads it — the normalised
    observation, joined with the other agents' for a central-critic agent."""
    d = env_demos(400)
    arm = d["observations"]["manipulator"]
    d["observations"] = {a: 20.0 + 10.0 * x for a, x in d["observations"].items()}  # raw: mean 20, std 10
    d["actions"]["manipulator"] = np.tanh(arm[:, :6]).astype(np.float32)  # a function of the observation
    target = d["actions"]["manipulator"][:100]
    obs = {a: x[:100] for a, x in d["observations"].items()}
    errs = {}
    for central in (False, True):
        kw = dict(policy_kwargs=dict(net_arch=[32], central_critic=central), learning_rate=3e-3, n_epochs=10)
        model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=20, batch_size=20, guidance="none", seed=0,
                        demonstrations=d, demo_coef=20.0, **kw)
        model.policy.update_normalizers(d["observations"])  # statistics of the set's own observations
        before = float(np.mean((mean_action(model, obs) - target) ** 2))
        model.learn(6 * 40)
        errs[central] = (before, float(np.mean((mean_action(model, obs) - target) ** 2)))
    # measured: 0.39 -> 0.036 for both; a term fed the raw observations leaves the arm at 0.20
    for central, (before, after) in errs.items():
        assert after < 0.25 * before, (central, before, after)
