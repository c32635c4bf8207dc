"""The evaluation command: metrics table, JSON, determinism, bad flags."""

import json

import pytest
import numpy as np

from sb3_dacmp import evaluate


def test_evaluate_expert_is_deterministic_and_writes_json(tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert evaluate.main(["--expert", "--episodes", "3", "--seed", "4", "--no-progress", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for label in ("ASR", "APE", "AOE", "ABAE", "collision rate", "mean first success step"):
        assert label in text
    first = json.loads(out.read_text())
    assert {"ASR", "APE", "AOE", "ABAE", "collision_rate", "planning", "per_episode"} <= set(first)
    assert len(first["per_episode"]) == 3 and 0.0 <= first["ASR"] <= 1.0
    again = evaluate.evaluate_expert(episodes=3, seed=4, expert_kwargs={"seed": 4})
    straight = all(r["planning_status"] == "straight" for r in first["per_episode"])
    for key in ("APE", "AOE", "ABAE"):
        if straight:  # RRT* stops on a time budget; straight plans are exactly repeatable
            assert again[key] == first[key]


def test_evaluate_with_two_envs_and_a_scenario():
    res = evaluate.evaluate_expert(episodes=3, seed=0, n_envs=2, env_kwargs={"episode_steps": 12, "obs_delay": 0.5})
    assert res["episodes"] == 3 and res["config"]["env_kwargs"]["obs_delay"] == 0.5


def test_bad_flags_get_a_clear_error(capsys):
    with pytest.raises(SystemExit):
        evaluate.main(["--expert", "--episodes", "1", "--obs-delay", "2"])
    assert "obs_delay must be in [0.0, 1.0]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--episodes", "1"])  # neither --expert nor a model
    with pytest.raises(SystemExit):
        evaluate.main(["--expert", "gjm", "--episodes", "1", "--planning-time", "1.0"])
    assert "--planning-time is RRT*'s time budget; --expert gjm does not plan" in capsys.readouterr().err


def test_closed_loop_prior_is_an_expert_kind_of_its_own():
    res = evaluate.evaluate_expert(2, seed=0, env_kwargs={"episode_steps": 20, "backend": "momentum"}, kind="rrt-closed")
    assert res["config"]["policy"] == "RRT*+PID, closed loop" and res["config"]["expert_kwargs"] == {"replan_frame": "bus"}
    assert res["planning"]["mean_replans"] > 0 and all(r["replans"] > 0 for r in res["per_episode"])  # the bus turns
    assert evaluate.evaluate_expert(1, seed=0, env_kwargs={"episode_steps": 20, "backend": "momentum"})["planning"][
        "mean_replans"] == 0  # the paper's open loop plans once
    with pytest.raises(ValueError, match="kind='rrt-closed' sets replan_frame='bus'"):
        evaluate.evaluate_expert(1, expert_kwargs={"replan_frame": "inertial"}, kind="rrt-closed")


def test_evaluate_a_saved_model_and_reject_bad_model_files(tmp_path, capsys):
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2, episode_steps=10), n_steps=10, batch_size=20,
                    guidance="none", policy_kwargs=dict(net_arch=[8]), seed=0)
    path = tmp_path / "m.zip"
    model.save(path)
    args = ["--model", str(path), "--episodes", "3", "--episode-steps", "10", "--backend", "momentum", "--no-progress"]
    assert evaluate.main(args + ["--json", str(tmp_path / "a.json")]) == 0
    assert evaluate.main(args + ["--json", str(tmp_path / "b.json")]) == 0
    a, b = (json.loads((tmp_path / f"{n}.json").read_text()) for n in "ab")
    assert a["per_episode"] == b["per_episode"] and a["config"]["policy"] == "DualPPO"  # same seed, same result
    capsys.readouterr()
    with pytest.raises(SystemExit):
        evaluate.main(["--model", str(tmp_path / "missing.zip"), "--episodes", "1"])
    assert "--model" in capsys.readouterr().err
    (tmp_path / "junk.zip").write_text("not a model")
    with pytest.raises(SystemExit):
        evaluate.main(["--model", str(tmp_path / "junk.zip"), "--episodes", "1"])
    assert "not a model saved by this package" in capsys.readouterr().err


def test_a_model_trained_with_goal_joints_is_evaluated_with_them():
    """A model of the 47-D manipulator observation gets envs with goal_joint_obs=True (PyBullet and
    momentum) without being told; a contradicting keyword is refused; a 41-D model gets none."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    def tiny(**kw):
        return DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2, episode_steps=4, **kw), n_steps=4, batch_size=8,
                       guidance="none", policy_kwargs=dict(net_arch=[8]), seed=0)

    model = tiny(goal_joint_obs=True)
    assert evaluate.model_env_kwargs(model, {"backend": "pybullet"}) == {"backend": "pybullet", "observation": ["goal_joints"],
                                                                       "goal_choice": "nearest"}  # recorded from its env
    res = evaluate.evaluate_model(model, 2, n_envs=1, env_kwargs={"episode_steps": 4})
    assert res["config"]["env_kwargs"]["observation"] == ["goal_joints"] and len(res["per_episode"]) == 2
    with pytest.raises(ValueError, match=r"goal_joint_obs'\] does not fit the model, whose observation \(47-D manipulator"):
        evaluate.evaluate_model(model, 1, env_kwargs={"goal_joint_obs": False})
    # ... also under the scenarios that move the perceived target (its goal is re-solved each step)
    for scenario in ({"target_spin": 0.2}, {"target_pos_obs_error": 0.1, "target_ori_obs_error": 0.2}):
        res = evaluate.evaluate_model(model, 1, n_envs=1, env_kwargs={"episode_steps": 4, **scenario})
        assert res["config"]["env_kwargs"] == {"episode_steps": 4, **scenario, "observation": ["goal_joints"], "goal_choice": "nearest"}
    assert evaluate.model_env_kwargs(tiny(), {"backend": "momentum"}) == {"backend": "momentum", "goal_choice": "nearest", "observation": []}
    with pytest.raises(ValueError, match=r"'observation'\]=\['bus'\] does not fit the model"):
        evaluate.model_env_kwargs(model, {"observation": ["bus"]})
    with pytest.raises(ValueError, match="41-D"):
        evaluate.model_env_kwargs(tiny(), {"goal_joint_obs": True})


def _same_records(a, b):
    assert json.dumps(a, sort_keys=True) == json.dumps(b, sort_keys=True)  # NaN-aware, exact


def test_worker_processes_give_each_env_its_own_run():
    """With workers, env i (seed + i) runs its share in its own process: the records equal those
    of each env run alone in this process, in env order."""
    kw = {"episode_steps": 15}
    par = evaluate.evaluate_expert(5, seed=3, n_envs=2, env_kwargs=kw, kind="gjm")
    assert par["config"]["workers"] is True
    alone = [evaluate.evaluate_expert(k, seed=s, n_envs=1, env_kwargs=kw, kind="gjm")["per_episode"]
             for k, s in ((3, 3), (2, 4))]
    _same_records(par["per_episode"], alone[0] + alone[1])
    inproc = evaluate.evaluate_expert(5, seed=3, n_envs=2, env_kwargs=kw, kind="gjm", workers=False)
    assert inproc["config"]["workers"] is False
    _same_records(par["per_episode"], inproc["per_episode"])


def test_worker_evaluation_of_a_model_and_its_errors():
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2, episode_steps=10), n_steps=10, batch_size=20,
                    guidance="none", policy_kwargs=dict(net_arch=[8]), seed=0)
    kw = {"episode_steps": 10}
    par = evaluate.evaluate_model(model, 3, seed=1, n_envs=2, env_kwargs=kw)
    first = evaluate.evaluate_model(model, 2, seed=1, n_envs=1, env_kwargs=kw)
    second = evaluate.evaluate_model(model, 1, seed=2, n_envs=1, env_kwargs=kw)
    _same_records(par["per_episode"], first["per_episode"] + second["per_episode"])
    with pytest.raises(ValueError, match="workers=True needs the PyBullet backend"):
        evaluate.evaluate_model(model, 2, n_envs=2, env_kwargs={"backend": "momentum", **kw}, workers=True)
    with pytest.raises(ValueError, match="workers must be True, False or None"):
        evaluate.evaluate_model(model, 2, n_envs=2, env_kwargs=kw, workers="yes")

    class Broken:
        def predict(self, obs, deterministic=True):
            raise KeyError("no policy here")

    with pytest.raises(RuntimeError, match="evaluation worker failed(.|\n)*no policy here"):
        evaluate.evaluate_model(Broken(), 2, n_envs=2, env_kwargs=kw)


def test_paired_comparison_matches_episodes_by_env_and_index():
    from sb3_dacmp.analysis.paired import compare, sign_test
    from sb3_dacmp.evaluate import evaluate_expert

    kw = {"backend": "momentum", "episode_steps": 15}
    long = evaluate_expert(6, 0, 2, kw, {}, kind="gjm")
    short = evaluate_expert(4, 0, 2, kw, {}, kind="gjm")  # episodes 0-1 of each env: the same tasks
    res = compare(long, short)
    assert res["episodes"] == 4 and res["won"] == res["lost"] == 0
    shared = long["per_episode"][:2] + long["per_episode"][3:5]
    assert res["metrics"]["ape"][0] == pytest.approx(np.mean([r["ape"] for r in shared]))
    assert res["metrics"]["ape"][1] == pytest.approx(res["metrics"]["ape"][0], rel=1e-9)  # same episodes, same expert
    assert sign_test(7, 0) == pytest.approx(2 / 128) and sign_test(3, 3) == 1.0
    with pytest.raises(ValueError, match="env keywords"):
        compare(long, evaluate_expert(2, 0, 2, {**kw, "disturbance_torque": 1.0}, {}, kind="gjm"))
    # a model of the goal-configuration observation plays the same episodes: it pairs
    seen = {**short, "config": {**short["config"], "env_kwargs": {**kw, "goal_joint_obs": True}}}
    assert compare(long, seen)["episodes"] == 4


def test_one_env_vec_env_steps_as_dummy_vec_env_and_its_kept_infos_stay_as_returned():
    """The workers' one-env VecEnv drops DummyVecEnv's deep copy of the infos: the same steps,
    and an info kept from one step must not change when the env steps on (what the copy guarded)."""
    import copy

    from stable_baselines3.common.vec_env import DummyVecEnv

    from envs.space_manipulator import SpaceManipulatorEnv

    fn = lambda: SpaceManipulatorEnv(episode_steps=7)  # noqa: E731 - resets within the run
    ours, sb3 = evaluate.OneEnvVecEnv(fn), DummyVecEnv([fn])
    for v in (ours, sb3):
        v.seed(3)
    obs_a, obs_b = ours.reset(), sb3.reset()
    rng = np.random.default_rng(0)
    kept, snapshots, dones = [], [], 0
    for _ in range(16):
        act = [{k: rng.uniform(s.low, s.high).astype(s.dtype) for k, s in ours.action_space.spaces.items()}]
        (obs_a, rew_a, done_a, info_a), (obs_b, rew_b, done_b, info_b) = ours.step(act), sb3.step(act)
        for k in obs_a:
            np.testing.assert_array_equal(obs_a[k], obs_b[k])
        np.testing.assert_array_equal(rew_a, rew_b)
        np.testing.assert_array_equal(done_a, done_b)
        assert info_a[0].keys() == info_b[0].keys()
        for k, v in info_a[0].items():
            if isinstance(v, (np.ndarray, dict)):
                continue
            assert v == info_b[0][k], k
        np.testing.assert_array_equal(info_a[0]["ee_pos"], info_b[0]["ee_pos"])
        dones += int(done_a[0])
        kept.append(info_a[0])
        snapshots.append(copy.deepcopy(info_a[0]))
    assert dones == 2  # two episodes ended (and reset) inside the run
    for info, snap in zip(kept, snapshots):
        np.testing.assert_array_equal(info["ee_pos"], snap["ee_pos"])
        np.testing.assert_array_equal(info["joint_angles"], snap["joint_angles"])
        assert info["step"] == snap["step"] and info["collision_pairs"] == snap["collision_pairs"]
    ours.close(), sb3.close()


def test_prior_setting_changes_a_residual_models_prior_and_is_refused_elsewhere(tmp_path, capsys):
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    prior = {"class": "sb3_dacmp.experts.descent_prior", "kwargs": {"bend": 1.0, "clearance": 0.015}}
    venv = SpaceManipulatorVecEnv(2, goal_joint_obs=True)
    residual = DualPPO("DualAgentPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, guidance="none", her_updates=0, residual=prior)
    residual.save(tmp_path / "r.zip")
    plain = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=1, guidance="none", her_updates=0)
    plain.save(tmp_path / "p.zip")
    out = tmp_path / "r.json"
    evaluate.main(["--model", str(tmp_path / "r.zip"), "--episodes", "1", "--backend", "momentum", "--no-progress",
                   "--prior-setting", "predict_stale=true", "--json", str(out)])
    assert json.loads(out.read_text())["config"]["prior_setting"] == {"predict_stale": True}
    model = DualPPO.load(tmp_path / "r.zip")
    evaluate.set_prior_kwargs(model, {"predict_stale": True})
    assert model.residual_config["kwargs"] == {"bend": 1.0, "clearance": 0.015, "predict_stale": True}
    for argv, match in ((["--model", str(tmp_path / "p.zip")], "has none"), (["--model", str(tmp_path / "r.zip")], "does not take"),
                        (["--expert", "gjm"], "expert alone")):
        setting = ["--prior-setting", "nope=1"] if "does not take" in match else ["--prior-setting", "predict_stale=true"]
        with pytest.raises(SystemExit):
            evaluate.main(argv + ["--episodes", "1", "--backend", "momentum"] + setting)
        assert match in capsys.readouterr().err


def test_the_index_scheme_runs_the_same_episodes_for_any_env_count():
    # episode k seeded by (seed, k): 1 env, 2 workers, 3 in-process envs and the batched momentum
    # env (its own physics) each run episodes 0..4 of seed 7, in episode order
    kw = {"episode_steps": 15}
    one = evaluate.evaluate_expert(5, seed=7, n_envs=1, env_kwargs=kw, kind="gjm", episode_scheme="index")
    two = evaluate.evaluate_expert(5, seed=7, n_envs=2, env_kwargs=kw, kind="gjm", episode_scheme="index")
    assert two["config"]["workers"] is True and two["config"]["episode_scheme"] == "index"
    _same_records(one["per_episode"], two["per_episode"])
    three = evaluate.evaluate_expert(5, seed=7, n_envs=3, env_kwargs=kw, kind="gjm", workers=False, episode_scheme="index")
    _same_records(one["per_episode"], three["per_episode"])
    # the scheme changes which episodes a seed gives: not the env scheme's
    old = evaluate.evaluate_expert(5, seed=7, n_envs=1, env_kwargs=kw, kind="gjm")
    assert [r["ape"] for r in old["per_episode"]] != [r["ape"] for r in one["per_episode"]]
    mom = {"backend": "momentum", **kw}
    m1, m4 = (evaluate.evaluate_expert(6, seed=7, n_envs=n, env_kwargs=mom, kind="gjm", episode_scheme="index")
              for n in (1, 4))
    _same_records(m1["per_episode"], m4["per_episode"])
    with pytest.raises(ValueError, match="episode_scheme must be one of"):
        evaluate.evaluate_expert(1, env_kwargs=kw, kind="gjm", episode_scheme="per-env")


def test_paired_comparison_pairs_index_scheme_evaluations_across_env_counts():
    from sb3_dacmp.analysis.paired import compare

    kw = {"backend": "momentum", "episode_steps": 15}
    one = evaluate.evaluate_expert(4, 2, 1, kw, {}, kind="gjm", episode_scheme="index")
    three = evaluate.evaluate_expert(6, 2, 3, kw, {}, kind="gjm", episode_scheme="index")
    res = compare(one, three)
    assert res["episodes"] == 4 and res["won"] == res["lost"] == 0
    with pytest.raises(ValueError, match="different episode schemes"):
        compare(one, evaluate.evaluate_expert(4, 2, 1, kw, {}, kind="gjm"))
    with pytest.raises(ValueError, match="n_envs"):  # the env scheme still needs the same env count
        compare(evaluate.evaluate_expert(2, 2, 1, kw, {}, kind="gjm"), evaluate.evaluate_expert(2, 2, 2, kw, {}, kind="gjm"))


def test_episode_seeds_refuse_bad_arguments_with_the_argument_named():
    from envs.space_manipulator import SpaceManipulatorEnv

    env = SpaceManipulatorEnv(episode_steps=5)
    for args, name in (((-1,), "seed"), ((1, -2), "first"), ((1, 0, 0), "stride"), ((1.5,), "seed")):
        with pytest.raises(ValueError, match=f"{name} must be an integer"):
            env.set_episode_seeds(*args)
    env.set_episode_seeds(3, 5)  # episode 5 of seed 3, then back to the env's own stream
    first = env.reset()[1]["target_pos"]
    env.set_episode_seeds(3, 5)
    assert np.array_equal(env.reset()[1]["target_pos"], first)
    env.set_episode_seeds(None)
    assert not np.array_equal(env.reset(seed=0)[1]["target_pos"], first)
    env.close()
