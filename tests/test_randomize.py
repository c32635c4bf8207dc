"""Domain randomisation (the ``randomize`` scenario keyword): per-episode perturbations drawn from
a side stream, reproducible from the seed, each episode the fixed scenario it drew, resumed exactly."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv
from envs.space_manipulator.scenario import RANDOMIZABLE, Scenario
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

RANGES = {"nominal": 0.2, "target_spin": [0.0, 0.2], "arm_efficiency_loss": [0.0, 0.5], "base_mass_variation": [-0.5, 0.0],
          "obs_delay": [0.0, 0.5], "action_delay": [0.0, 0.5], "target_pos_obs_error": [0.0, 0.2],
          "disturbance_torque": [0.0, 10.0], "base_efficiency_loss": [0.0, 0.5], "target_ori_obs_error": [0.0, 0.3]}
OPTS = dict(backend="momentum", goal_joint_obs=True, bus_obs=True, forecast_obs=True)


def _actions(n, steps, seed=0):
    rng = np.random.default_rng(seed)
    return [{"manipulator": rng.uniform(-1, 1, (n, 6)).astype(np.float32), "base": rng.uniform(-1, 1, (n, 3)).astype(np.float32)}
            for _ in range(steps)]


def test_draws_are_one_keyword_an_episode_from_the_seed_and_the_nominal_share_holds():
    venv = SpaceManipulatorVecEnv(16, randomize=RANGES, **OPTS)
    venv.seed(3)
    venv.reset()
    drawn = [venv.core.sc.episode_scenario(i) for i in range(16)]
    again = SpaceManipulatorVecEnv(16, randomize=RANGES, **OPTS)
    again.seed(3)
    again.reset()
    assert drawn == [again.core.sc.episode_scenario(i) for i in range(16)]  # from the seed
    other = SpaceManipulatorVecEnv(16, randomize=RANGES, **OPTS)
    other.seed(4)
    other.reset()
    assert drawn != [other.core.sc.episode_scenario(i) for i in range(16)]
    # many episodes: at most one keyword each, within its range, nominal about a fifth of the time
    rng_env = SpaceManipulatorEnv(randomize=RANGES, **OPTS)
    counts = {k: 0 for k in RANDOMIZABLE}
    nominal = 0
    for ep in range(400):
        rng_env.reset(seed=ep)
        vals = rng_env.core.sc.episode_scenario(0)
        on = [k for k, v in vals.items() if v != 0]
        assert len(on) <= 1
        for k in on:
            lo, hi = RANGES[k]
            assert lo <= vals[k] <= hi
            counts[k] += 1
        nominal += not on
    assert 0.14 < nominal / 400 < 0.26, nominal  # 0.2 +- 3 sd of a binomial of 400
    assert all(c > 15 for c in counts.values()), counts  # every keyword drawn (expected ~36 each)


def test_the_targets_are_the_nominal_env_s_and_an_episode_is_the_scenario_it_drew():
    """On the same seed the randomised env runs the nominal env's target, and its episode is the
    one an env with the drawn value fixed runs: same observations, rewards and infos."""
    seen = set()
    for seed in range(60):
        env = SpaceManipulatorEnv(randomize=RANGES, **OPTS)
        obs, info = env.reset(seed=seed)
        vals = env.core.sc.episode_scenario(0)
        on = {k: v for k, v in vals.items() if v != 0}
        key = next(iter(on), "nominal")
        if key in seen:
            env.close()
            continue
        seen.add(key)
        nominal = SpaceManipulatorEnv(**OPTS)
        _, info_n = nominal.reset(seed=seed)
        np.testing.assert_array_equal(info["target_pos"], info_n["target_pos"])
        fixed = SpaceManipulatorEnv(**OPTS, **on)
        obs_f, info_f = fixed.reset(seed=seed)
        for k in obs:
            np.testing.assert_array_equal(obs[k], obs_f[k])
        for a in _actions(1, 25, seed):
            act = {k: v[0] for k, v in a.items()}
            o1, r1, t1, tr1, i1 = env.step(act)
            o2, r2, t2, tr2, i2 = fixed.step(act)
            for k in o1:
                np.testing.assert_array_equal(o1[k], o2[k], err_msg=f"{key}: obs {k}")
            assert r1 == r2 and i1["e_att"] == i2["e_att"] and i1["collision"] == i2["collision"], key
        for e in (env, nominal, fixed):
            e.close()
    assert seen == set(RANDOMIZABLE) | {"nominal"}, seen


def test_a_randomised_vec_env_resumes_exactly_from_its_state():
    venv = SpaceManipulatorVecEnv(8, randomize=RANGES, **OPTS)
    venv.seed(11)
    venv.reset()
    acts = _actions(8, 120, seed=2)  # 120 steps: every env has reset (and drawn again) at least once
    for a in acts[:60]:
        venv.step(a)
    state = venv.get_state()
    rest = [venv.step(a) for a in acts[60:]]
    other = SpaceManipulatorVecEnv(8, randomize=RANGES, **OPTS)
    other.set_state(state)
    for (o1, r1, d1, _), a in zip(rest, acts[60:]):
        o2, r2, d2, _ = other.step(a)
        for k in o1:
            np.testing.assert_array_equal(o1[k], o2[k])
        np.testing.assert_array_equal(r1, r2)
        np.testing.assert_array_equal(d1, d2)


@pytest.mark.parametrize("spec, match", [
    ({"target_spin": [0.3, 0.1]}, "low <= high"),
    ({"wheel_capacity": [1.0, 3.0]}, "keywords it may draw"),
    ({"nominal": 1.0, "target_spin": [0, 0.2]}, "nominal"),
    ({"nominal": 0.5}, "names no keyword"),
    ({"obs_delay": [0.0, 1.5]}, "obs_delay"),
    ({"target_spin": 0.2}, r"\[low, high\]"),
    ([("target_spin", (0, 1))], "mapping"),
])
def test_bad_randomisation_specs_are_refused_with_the_argument_named(spec, match):
    with pytest.raises(ValueError, match=match):
        Scenario(randomize=spec)


def test_a_keyword_cannot_be_both_set_and_randomised():
    with pytest.raises(ValueError, match="both set"):
        SpaceManipulatorEnv(backend="momentum", target_spin=0.1, randomize={"target_spin": [0.0, 0.2]})


def test_a_scenario_state_pickled_before_per_env_values_resumes_with_its_fixed_values():
    # checkpoints saved before the per-env values (e.g. the Table 2 grid's) pickled no "values"
    import pickle

    from envs.space_manipulator.scenario import ScenarioState

    st = ScenarioState(Scenario(obs_delay=0.5, target_spin=0.2), num_envs=3, control_dt=0.1, n_substeps=100)
    old = pickle.loads(pickle.dumps(st))
    del old.__dict__["values"]
    back = pickle.loads(pickle.dumps(old))
    assert back.values["obs_delay"].tolist() == [0.5] * 3
    assert back.values["target_spin"].tolist() == [0.2] * 3
    assert back.values["action_delay"].tolist() == [0.0] * 3
