"""Plan pools (issue 33, the optimiser as a teacher): the env's target pool, the pool file, the
trajectory-optimisation expert's lookup, the resumable build and the training command's options."""

import json

import numpy as np
import pytest

from envs.space_manipulator.env import SpaceManipulatorEnv
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp.experts import plan_pool as PP

ZERO = {"manipulator": np.zeros(6), "base": np.zeros(3)}


def _targets(n, seed=11):
    """n targets the env itself draws (reachable, inside the workspace)."""
    infos = PP.pool_targets(n, seed)
    return {"target_pos": np.stack([i["observed_target_pos"] for i in infos]),
            "target_quat": np.stack([i["observed_target_quat"] for i in infos])}


def _in_pool(pos, pool):
    return bool(np.any(np.all(np.abs(pool["target_pos"] - pos) <= 1e-12, axis=1)))


def _run_episodes(env, episodes):
    """The initial targets of ``episodes`` consecutive episodes of every env of a seeded vector env."""
    seen = [env.core.target_pos0.copy()]
    for _ in range(episodes - 1):
        for _ in range(env.core.episode_steps):
            env.step([ZERO] * env.num_envs)
        seen.append(env.core.target_pos0.copy())
    return np.stack(seen)  # (episodes, envs, 3)


def test_env_draws_its_first_episodes_targets_from_the_pool_then_samples_the_workspace():
    pool = _targets(3)
    env = SpaceManipulatorVecEnv(4, target_pool=pool, target_pool_episodes=2)
    env.seed(5)
    env.reset()
    seen = _run_episodes(env, 3)
    assert all(_in_pool(p, pool) for p in seen[:2].reshape(-1, 3))  # episodes 0 and 1 of every env
    assert not any(_in_pool(p, pool) for p in seen[2])  # episode 2: the workspace again
    assert len({tuple(p) for p in seen[:2].reshape(-1, 3)}) > 1  # drawn, not one fixed target
    # same seed, same pool draws; the goal configuration is solved for the pool's targets too
    again = SpaceManipulatorVecEnv(4, target_pool=pool, target_pool_episodes=2)
    again.seed(5)
    again.reset()
    np.testing.assert_array_equal(_run_episodes(again, 3), seen)
    assert np.all(np.isfinite(again.core.goal))


def test_pool_from_a_file_equals_the_mapping_and_reset_options_take_precedence(tmp_path):
    pool = _targets(3)
    path = tmp_path / "pool.npz"
    np.savez(path, **pool)
    a = SpaceManipulatorEnv(backend="momentum", target_pool=pool)
    b = SpaceManipulatorEnv(backend="momentum", target_pool=str(path))
    for seed in (0, 1, 2):
        ia, ib = a.reset(seed=seed)[1], b.reset(seed=seed)[1]
        np.testing.assert_array_equal(ia["target_pos"], ib["target_pos"])
        assert _in_pool(ia["target_pos"], pool)
    other = _targets(1, seed=99)
    info = a.reset(seed=0, options={"target_pos": other["target_pos"][0], "target_quat": other["target_quat"][0]})[1]
    np.testing.assert_array_equal(info["target_pos"], other["target_pos"][0])


def test_pool_episode_count_resumes_with_the_env_state():
    pool = _targets(2)
    env = SpaceManipulatorVecEnv(2, target_pool=pool, target_pool_episodes=2)
    env.seed(3)
    env.reset()
    for _ in range(50):  # into episode 1
        env.step([ZERO] * 2)
    state = env.get_state()
    rest = _run_episodes(env, 3)  # episode 1 (pool), 2 and 3 (workspace)
    fresh = SpaceManipulatorVecEnv(2, target_pool=pool, target_pool_episodes=2)
    fresh.set_state(state)
    np.testing.assert_array_equal(_run_episodes(fresh, 3), rest)
    assert all(_in_pool(p, pool) for p in rest[0]) and not any(_in_pool(p, pool) for p in rest[1:].reshape(-1, 3))


@pytest.mark.parametrize("kwargs, match", [
    ({"target_pool_episodes": 3}, "needs a target_pool"),
    ({"target_pool": "POOL", "target_pool_episodes": 0}, "target_pool_episodes must be"),
    ({"target_pool": "POOL", "target_pool_episodes": True}, "target_pool_episodes must be"),
    ({"target_pool": {"target_pos": np.zeros((2, 3))}}, "target_quat"),
    ({"target_pool": {"target_pos": np.zeros((2, 2)), "target_quat": np.zeros((2, 4))}}, r"shape \(P, 3\)"),
    ({"target_pool": {"target_pos": np.array([[0.0, 0.0, 5.0]]), "target_quat": np.array([[0.0, 0, 0, 1]])}},
     r"target_pool target_pos\[0\].*outside the workspace"),
    ({"target_pool": {"target_pos": np.array([[0.4, 0.0, 1.0]]), "target_quat": np.array([[0.0, 0, 0, 2]])}},
     r"target_quat\[0\] must be a unit quaternion"),
    ({"target_pool": "no/such/file.npz"}, "not a readable .npz file"),
    ({"target_pool": 5}, "must be a path to an .npz file or a mapping"),
])
def test_bad_target_pools_are_refused_by_name(kwargs, match):
    if kwargs.get("target_pool") == "POOL":
        kwargs = {**kwargs, "target_pool": _targets(1)}
    with pytest.raises(ValueError, match=match):
        SpaceManipulatorVecEnv(1, **kwargs)


# ---- the pool file and the expert ----------------------------------------------------------------
def _fake_pool(tmp_path, n=3, seed=11, kwargs=None):
    from sb3_dacmp.experts.trajopt import state_from_info

    infos = PP.pool_targets(n, seed)
    starts = [state_from_info(i) for i in infos]
    rng = np.random.default_rng(0)
    pool = PP.PlanPool(np.stack([i["observed_target_pos"] for i in infos]), np.stack([i["observed_target_quat"] for i in infos]),
                       np.stack([s[0] for s in starts]), np.stack([s[1] for s in starts]), rng.uniform(-1, 1, (n, 50, 9)),
                       np.array([True, False, True][:n]), np.full(n, 7.5), np.ones(n, bool), seed, kwargs or {})
    path = tmp_path / "pool.npz"
    pool.save(path)
    return pool, path


def test_pool_file_round_trips_and_refuses_other_files(tmp_path):
    pool, path = _fake_pool(tmp_path)
    back = PP.PlanPool.load(path)
    for k in PP.PlanPool.FIELDS:
        np.testing.assert_array_equal(getattr(back, k), getattr(pool, k))
    assert back.seed == 11 and back.expert_kwargs == {}
    assert back.summary() == {"plans": 3, "size": 3, "feasible": 2, "planning_s_mean": 7.5, "planning_s_total": 22.5}
    np.savez(tmp_path / "targets.npz", target_pos=pool.target_pos, target_quat=pool.target_quat)
    with pytest.raises(ValueError, match="lacks"):
        PP.PlanPool.load(tmp_path / "targets.npz")


def test_trajopt_expert_takes_the_pools_plan_for_the_envs_pool_targets_and_solves_others(tmp_path, monkeypatch):
    from sb3_dacmp.experts import trajopt as T

    pool, path = _fake_pool(tmp_path)
    expert = T.TrajOptExpert(2, plan_pool=str(path))
    assert expert.to_config()["kwargs"]["plan_pool"] == str(path)

    def no_solve(*a, **kw):
        raise AssertionError("solved a target the pool holds")

    monkeypatch.setattr(expert.optimizer, "solve", no_solve)
    env = SpaceManipulatorVecEnv(2, target_pool=str(path))  # the env's published reset infos, as DualPPO passes them
    env.seed(1)
    env.reset()
    for i, info in enumerate(env.reset_infos):
        expert.reset(i, info)
        row = expert.status[i]["pool_row"]
        assert expert.status[i]["source"] == "pool" and expert.status[i]["status"] == ("feasible" if pool.feasible[row] else "infeasible")
        np.testing.assert_array_equal(expert.plans[i], pool.controls[row])
        np.testing.assert_array_equal(env.core.target_pos0[i], pool.target_pos[row])
    a = expert.act(env.reset_infos)  # the plan's first step, in normalised units
    np.testing.assert_allclose(a["manipulator"][0], pool.controls[expert.status[0]["pool_row"], 0, :6] / T.VMAX)
    # a target the pool lacks, and a pool target from another start state, are solved
    solved = []

    def fake_solve(x0, com0, t_pos, t_rot, n, warm_q=None, warm_u=None, arm_speed=1.0):
        solved.append(t_pos)
        return T.Plan(np.zeros((n, 9)), np.zeros((n + 1, 13)), "Solve_Succeeded", 0.1, 0.0)

    monkeypatch.setattr(expert.optimizer, "solve", fake_solve)
    monkeypatch.setattr(T, "check_plan", lambda *a, **k: {"success": True})
    outside = SpaceManipulatorVecEnv(1)
    outside.seed(123)
    outside.reset()
    expert.reset(0, outside.reset_infos[0])
    assert expert.status[0]["source"] == "solved" and len(solved) == 1
    moved = SpaceManipulatorVecEnv(1, target_pool=str(path), initial_joint_angles=env.core.initial_joint_angles + 0.05)
    moved.seed(1)
    moved.reset()
    expert.reset(0, moved.reset_infos[0])
    assert expert.status[0]["source"] == "solved" and len(solved) == 2


def test_trajopt_expert_refuses_a_pool_solved_with_other_settings(tmp_path):
    from sb3_dacmp.experts import trajopt as T

    _, path = _fake_pool(tmp_path, kwargs={"goals": 1})
    with pytest.raises(ValueError, match="other settings.*goals"):
        T.TrajOptExpert(1, plan_pool=str(path))
    assert T.TrajOptExpert(1, goals=1, plan_pool=str(path)).pool is not None


def test_build_saves_as_it_goes_and_resumes_where_it_stopped(tmp_path, monkeypatch):
    calls = []

    def fake(job):
        k, info, kwargs = job
        if len(calls) == 2 and not fake.resumed:
            raise KeyboardInterrupt  # the build is stopped after two plans
        calls.append(k)
        from sb3_dacmp.experts.trajopt import state_from_info

        x0, com0 = state_from_info(info)
        return k, x0, com0, np.full((50, 9), k / 10), k % 2 == 0, 1.0 + k

    fake.resumed = False
    monkeypatch.setattr(PP, "_solve_one", fake)
    out = tmp_path / "p.npz"
    with pytest.raises(KeyboardInterrupt):
        PP.build(out, 4, seed=7, workers=1, save_every=1, log=lambda *a: None)
    part = PP.PlanPool.load(out)
    assert part.done.tolist() == [True, True, False, False]
    fake.resumed = True
    pool = PP.build(out, 4, seed=7, workers=1, save_every=1, log=lambda *a: None)
    assert calls == [0, 1, 2, 3]  # each target solved once over the two builds
    assert pool.done.all() and pool.feasible.tolist() == [True, False, True, False]
    np.testing.assert_array_equal(pool.controls[3], np.full((50, 9), 0.3))
    expect = _targets(4, seed=7)
    np.testing.assert_array_equal(pool.target_pos, expect["target_pos"])
    with pytest.raises(ValueError, match="seed 7"):
        PP.build(out, 4, seed=8, workers=1, log=lambda *a: None)
    with pytest.raises(ValueError, match="replan_every"):
        PP.build(tmp_path / "q.npz", 2, seed=7, workers=1, expert_kwargs={"replan_every": 5})


def test_dualppo_does_not_reset_an_expert_it_will_not_execute():
    """Once guidance is over (p(k) = 1) an expert that plans at reset is never asked to: a
    training run guided by the optimiser does not solve the unguided episodes' plans."""
    from sb3_dacmp import DualPPO
    from sb3_dacmp.experts.base import ExpertPolicy

    class Counting(ExpertPolicy):
        agents = ("manipulator", "base")
        resets = 0

        def _reset(self, i, info):
            Counting.resets += 1

        def _act(self, infos):
            return {"manipulator": np.zeros((self.n_envs, 6)), "base": np.zeros((self.n_envs, 3))}

    env = SpaceManipulatorVecEnv(2)
    unguided = DualPPO("DualAgentPolicy", env, n_steps=60, batch_size=60, n_epochs=1, expert=Counting(2), guidance_p0=1.0,
                       guidance_span=0.0, her_updates=0, policy_kwargs=dict(net_arch=[8]), seed=0)
    unguided.learn(120)
    assert Counting.resets == 0
    guided = DualPPO("DualAgentPolicy", env, n_steps=60, batch_size=60, n_epochs=1, expert=Counting(2), her_updates=0,
                     policy_kwargs=dict(net_arch=[8]), seed=0)
    guided.learn(60)
    assert Counting.resets == 4  # 2 envs at the start, 2 at step 50


def test_expert_plans_only_for_episodes_a_guided_update_will_run():
    """Episodes that begin on a guided rollout's last step belong to the next update: the expert
    plans for them only if that update is guided too (an optimiser prior would otherwise solve a
    batch of plans nobody executes when guidance ends), and a guided update plans first for the
    episodes that began without a plan."""
    from sb3_dacmp import DualPPO
    from sb3_dacmp.experts.base import ExpertPolicy

    class Logging(ExpertPolicy):
        agents = ("manipulator", "base")
        model = None
        log = []

        def _reset(self, i, info):
            Logging.log.append((Logging.model.n_updates_done, i))

        def _act(self, infos):
            return {"manipulator": np.zeros((self.n_envs, 6)), "base": np.zeros((self.n_envs, 3))}

    def run(active=None):
        Logging.log = []
        model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=50, batch_size=50, n_epochs=1, expert=Logging(2),
                        k_g=1, her_updates=0, policy_kwargs=dict(net_arch=[8]), seed=0)
        Logging.model = model
        if active is not None:
            model.guidance.active = active
        model.learn(3 * 100)  # 3 updates of 2 envs x 50 steps: every episode ends on a rollout's last step
        return Logging.log

    # TESG with k_g = 1 guides updates 0 and 1: plans at the start and for update 1's episodes, none after
    assert run() == [(0, 0), (0, 1), (0, 0), (0, 1)]
    # guidance off at update 1 and on again at 2: update 2 plans first for the episodes it inherits
    assert run(lambda k: k in (0, 2)) == [(0, 0), (0, 1), (2, 0), (2, 1)]


def test_train_cli_pool_options(tmp_path, monkeypatch, capsys):
    from sb3_dacmp import train

    monkeypatch.chdir(tmp_path)
    path = tmp_path / "pool.npz"
    np.savez(path, **_targets(2))
    common = ["--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--her-updates", "0", "--eval-episodes", "0",
              "--eval-every", "0", "--iterations", "1"]
    with pytest.raises(SystemExit):
        train.main(["--name", "a", "--target-pool-episodes", "3", *common])
    assert "--target-pool-episodes needs --target-pool" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--name", "b", "--target-pool", str(path), "--guidance", "none", *common])
    assert "give --target-pool-episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--name", "c", "--target-pool", str(tmp_path / "missing.npz"), *common])
    assert "not a readable .npz file" in capsys.readouterr().err
    from .test_train import spy_env_kwargs

    seen = spy_env_kwargs(monkeypatch)
    train.main(["--name", "d", "--target-pool", str(path), "--k-g", "3", "--guidance", "tesg", *common])
    assert seen["target_pool"] == str(path) and seen["target_pool_episodes"] == 4 * 50 // 50  # (k_g + 1) updates of 1 episode
    saved = json.loads((tmp_path / "runs" / "d" / train.RUN_CONFIG).read_text())
    assert saved["target_pool"] == str(path) and saved["target_pool_episodes"] is None


def test_tracking_the_planned_joint_path_equals_the_plan_on_it_and_returns_to_it_off_it(tmp_path, monkeypatch):
    """``track_joints``: where the arm is on its plan the command is the plan's; where other
    actions (the agents' steps in a TESG episode) moved it, the command leads back to the planned
    path, so the episode ends nearer the plan's final configuration than open-loop execution does."""
    from sb3_dacmp.experts import trajopt as T

    pool, path = _fake_pool(tmp_path)
    pool.controls[:] = 0.4 * np.sin(np.arange(50)[None, :, None] * 0.1 + np.arange(9)[None, None, :])  # smooth
    pool.controls[:, :, 6:] *= 0.1  # bus torque within its 0.1 N m, joint speeds within 2 rad/s
    pool.save(path)
    ends = {}
    for track in (False, True):
        expert = T.TrajOptExpert(1, plan_pool=str(path), track_joints=track)
        env = SpaceManipulatorVecEnv(1, target_pool=str(path))
        env.seed(1)
        env.reset()
        info = env.reset_infos[0]
        expert.reset(0, info)
        row = expert.status[0]["pool_row"]
        q_plan = info["joint_angles"] + 0.1 * np.cumsum(pool.controls[row, :, :6], axis=0)
        rng = np.random.default_rng(0)
        for k in range(49):
            a = expert.act([info])
            if k == 0 or not track:  # on the plan: the plan's own command, in either form
                np.testing.assert_allclose(a["manipulator"][0], pool.controls[row, k, :6] / T.VMAX, atol=1e-9)
            if rng.uniform() < 0.3:  # an agent's step instead of the expert's
                a = {"manipulator": rng.uniform(-1, 1, (1, 6)), "base": np.zeros((1, 3))}
            _, _, _, infos = env.step(a)
            info = infos[0]
        ends[track] = np.abs(np.asarray(info["joint_angles"]) - q_plan[48]).max()
        env.close()
    assert ends[True] < 0.05 < ends[False]
    assert T.TrajOptExpert(1, track_joints=True).to_config()["kwargs"]["track_joints"] is True
    with pytest.raises(ValueError, match="track_joints must be True or False"):
        T.TrajOptExpert(1, track_joints="yes")
