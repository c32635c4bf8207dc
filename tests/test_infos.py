"""Per-env infos made entry by entry (envs.space_manipulator.infos): they behave as the dicts they
stand for, and an entry read late holds what it held at its step."""

import copy
import pickle

import numpy as np
import pytest

from envs.space_manipulator.infos import InfoBatch, StepInfo
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv


def _batch():
    calls = []

    def make(key, value):
        def f(i):
            calls.append((key, i))
            return value * (i + 1)
        return f

    return InfoBatch(2, {"a": make("a", 1), "b": make("b", 10)}), calls


def test_an_entry_is_made_once_when_first_read():
    batch, calls = _batch()
    infos = batch.infos()
    assert calls == []
    assert infos[1]["b"] == 20 and infos[1]["b"] == 20 and calls == [("b", 1)]
    assert "a" in infos[0] and "zzz" not in infos[0] and calls == [("b", 1)]
    assert infos[0].get("zzz", 7) == 7
    with pytest.raises(KeyError):
        infos[0]["zzz"]


def test_it_behaves_as_the_dict_it_stands_for():
    batch, _ = _batch()
    info = batch.infos()[1]
    assert dict(info) == {"a": 2, "b": 20} and info == {"a": 2, "b": 20} and {"a": 2, "b": 20} == info
    assert list(info) == ["a", "b"] and len(info) == 2 and info != {"a": 2}
    info["c"] = 3
    info["a"] = 5
    assert list(info.items()) == [("a", 5), ("b", 20), ("c", 3)]
    del info["b"]
    assert "b" not in info and list(info) == ["a", "c"]
    with pytest.raises(KeyError):
        del info["b"]
    info["b"] = 1  # set again after deletion
    assert info["b"] == 1 and set(info) == {"a", "b", "c"}
    plain = info.copy()
    assert type(plain) is dict and plain == {"a": 5, "b": 1, "c": 3}
    assert type(pickle.loads(pickle.dumps(info))) is dict and pickle.loads(pickle.dumps(info)) == plain
    assert type(copy.deepcopy(info)) is dict and copy.deepcopy(info) == plain
    assert isinstance(info, StepInfo)


def test_entries_read_late_hold_their_steps_values_through_resets():
    """The same seeded run twice: every info read at once, and every info kept unread until the end
    (resets in between): equal entry for entry, key order and types included."""
    def run(read_now):
        venv = SpaceManipulatorVecEnv(8, episode_steps=7, goal_joint_obs=True)
        venv.seed(2)
        venv.reset()
        rng = np.random.default_rng(0)
        kept = []
        for _ in range(20):  # full-speed joint rates: episodes that end in contact, then a reset in the same step
            a = {"manipulator": rng.choice([-1.0, 1.0], (8, 6)), "base": rng.uniform(-1, 1, (8, 3))}
            infos = venv.step(a)[3]
            kept.append([i.copy() for i in infos] if read_now else infos)
        kept.append(venv.reset_infos)
        return [[dict(i) for i in step] for step in kept]

    def same(x, y):
        if type(x) is not type(y):
            return False
        if isinstance(x, dict):
            return list(x) == list(y) and all(same(x[k], y[k]) for k in x)
        if isinstance(x, (list, tuple)):
            return len(x) == len(y) and all(same(p, q) for p, q in zip(x, y))
        if isinstance(x, np.ndarray):
            return x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)
        return x == y or (x != x and y != y)

    now, late = run(True), run(False)
    assert len(now) == len(late) == 21
    for s_now, s_late in zip(now, late):
        for a, b in zip(s_now, s_late):
            assert same(a, b), [k for k in a if not same(a[k], b.get(k))]
    assert sum("episode_metrics" in d for s in late for d in s) == 8 * 2  # two episode ends per env in 20 steps of 7
    assert any(d["collision"] for s in late for d in s if "episode_metrics" in d)  # a contact on a step that reset


def test_the_gym_env_returns_plain_dicts():
    import gymnasium as gym

    import envs  # noqa: F401

    env = gym.make("envs:SpaceManipulator-v0", backend="momentum")
    _, info = env.reset(seed=0)
    assert type(info) is dict
    assert type(env.step(env.action_space.sample())[4]) is dict
    env.close()
