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


def test_collect_keeps_the_experts_observations_and_clipped_actions():
    got, first, expert = demos()
    arm = got["manipulator"]
    assert set(got) == {"manipulator"}  # only the agents the expert acts for
    assert arm["observations"].shape == (4 * 5, 54 - 13) and arm["actions"].shape == (20, 6)
    np.testing.assert_array_equal(arm["actions"], np.tile(np.clip(expert.value, -1, 1), (20, 1)).astype(np.float32))
    np.testing.assert_allclose(arm["observations"][0], first["manipulator"][0], rtol=0, atol=0)  # the reset state, seeded alike
    assert expert.resets == 2 + 4  # every env at the start and after each ended episode
    with pytest.raises(ValueError, match="none of the 4"):
        demos(keep=lambda info: False)
    ended = []
    some, _, _ = demos(keep=lambda info: ended.append(1) or len(ended) % 2 == 0)  # every second episode
    assert len(ended) == 4 and len(some["manipulator"]["actions"]) == 2 * 5


def test_save_load_digest_round_trip(tmp_path):
    got, _, _ = demos()
    save_demonstrations(tmp_path / "d.npz", got)
    back = load_demonstrations(tmp_path / "d.npz")
    assert digest(back) == digest(got)
    back["manipulator"]["actions"][0, 0] += 1e-3
    assert digest(back) != digest(got)


def make(demonstrations, seed=0, **kw):
    venv = SpaceManipulatorVecEnv(2)
    venv.seed(seed)
    kw = {"n_epochs": 2, **kw}
    return DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=20, guidance="none",
                   policy_kwargs=dict(net_arch=[16]), seed=seed, demonstrations=demonstrations, **kw)


def env_demos(n=200):
    """Demonstrations on observations of the default env: the arm's action 0.6 on every joint."""
    venv = SpaceManipulatorVecEnv(2)
    dim = venv.observation_space["manipulator"].shape[0]
    rng = np.random.default_rng(0)
    return {"manipulator": {"observations": rng.normal(size=(n, dim)).astype(np.float32),
                            "actions": np.full((n, 6), 0.6, np.float32)}}


def mean_action(model, obs):
    with th.no_grad():
        return model.policy.policies["manipulator"].get_distribution(th.as_tensor(obs)).distribution.mean.numpy()


def test_the_term_pulls_the_actor_mean_to_the_demonstrations():
    d = env_demos()
    obs = d["manipulator"]["observations"][:50]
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
    with pytest.raises(ValueError, match="hold nothing"):
        make(d, demo_coef={"base": 1.0})
    bad = {"manipulator": {"observations": d["manipulator"]["observations"][:, :5], "actions": d["manipulator"]["actions"]}}
    with pytest.raises(ValueError, match=r"demonstrations\['manipulator'\]"):
        make(bad, demo_coef=1.0)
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
    other = env_demos(150)
    with pytest.raises(ValueError, match="not the set this model was trained with"):
        DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(2), demonstrations=other)
    save_demonstrations(tmp_path / "d.npz", d)
    resumed = DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(2), resume=True, demonstrations=str(tmp_path / "d.npz"))
    resumed.learn(2 * 40, reset_num_timesteps=False)
    assert resumed.n_updates_done == straight.n_updates_done == 3
    _assert_same(straight, resumed)
