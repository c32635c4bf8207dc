"""Hindsight relabelling reproduces the env's own observations and rewards for the new goal."""

import numpy as np
import pytest

from envs.space_manipulator.env import SpaceManipulatorEnv
from envs.space_manipulator.kinematics import matrix_to_quat
from envs.space_manipulator.relabel import HindsightRelabeller, rotation_from_rot6


def run(env, actions, seed, options=None):
    obs, info = env.reset(seed=seed, options=options)
    manip, cmds, rewards, smooth = [obs["manipulator"]], [], [], []
    for a in actions:
        obs, _, _, _, info = env.step(a)
        manip.append(obs["manipulator"])
        cmds.append(info["joint_velocity_command"])
        rewards.append(info["rewards"]["manipulator"])
        smooth.append(info["reward_terms"]["manipulator"]["smooth"])
    run.smooth = np.array(smooth)
    return np.array(manip), np.array(cmds), np.array(rewards)


@pytest.mark.parametrize("goal_joint_obs,more", [(False, {}), (True, {}), (True, {"bus_obs": True, "coupling_obs": True}),
                                                 (True, {"bus_obs": True, "coupling_obs": True, "forecast_obs": True}),
                                                 (False, {"bus_obs": True, "forecast_obs": True})])
@pytest.mark.parametrize("backend", ["momentum", "pybullet"])
def test_relabelled_episode_matches_the_env_with_that_goal(backend, goal_joint_obs, more):
    """``more``: the bus state and the coupling term do not depend on the goal; the replay with the
    new goal must show them as recorded. The attitude forecast does: rebuilt for the new goal."""
    from envs.space_manipulator.layout import manipulator_layout

    lay = manipulator_layout(goal_joint_obs, **more)
    rng = np.random.default_rng(3)
    env = SpaceManipulatorEnv(backend=backend, episode_steps=20, goal_joint_obs=goal_joint_obs, **more)
    # a smooth motion bending the elbow (so the flange ends inside the workspace), with command
    # jumps every 7 steps large enough to trigger the smoothness penalty
    actions, jump = [], rng.choice([-1, 1], 6)
    for t in range(20):
        m = 0.15 * np.sin(0.3 * t + np.arange(6)) + 0.15 * (np.arange(6) == 2)
        if t % 7 in (0, 1):  # a jump and back: |change| up to 4 rad/s
            m = m + (0.6 if t % 7 == 0 else -0.6) * jump
        else:
            jump = rng.choice([-1, 1], 6)
        actions.append({"manipulator": np.clip(m, -1, 1), "base": rng.uniform(-1, 1, 3)})
    obs, cmds, rewards = run(env, actions, seed=11)
    relabeller = env.relabeller
    out = relabeller.relabel(obs, {"joint_velocity_command": cmds})
    assert out is not None, "the final pose of this motion lies in the workspace"
    new_obs, new_rewards = out
    assert not np.allclose(new_rewards, rewards, atol=1e-3)  # the goal did change

    goal_pos = env.origin + obs[-1, 0:3].astype(float)
    goal_quat = matrix_to_quat(rotation_from_rot6(obs[-1, 3:9]))
    ref_obs, ref_cmds, ref_rewards = run(env, actions, seed=11, options={"target_pos": goal_pos, "target_quat": goal_quat})
    np.testing.assert_allclose(ref_cmds, cmds)
    assert (run.smooth < 0).any(), "the motion should exercise the smoothness penalty"
    np.testing.assert_allclose(new_obs, ref_obs, atol=2e-5)
    np.testing.assert_allclose(new_rewards, ref_rewards, atol=2e-5)
    assert new_obs[-1, 27] < 1e-5 and new_obs[-1, 28] < 1e-3  # the final pose is the goal
    assert new_obs.shape == (21, lay.dim)
    if goal_joint_obs:  # the goal configuration's offset was rebuilt: another goal, and the env's own pick
        assert np.abs(new_obs[:, 41:47] - obs[:, 41:47]).max() > 0.1
        goal = np.asarray(env.unwrapped.core.goal[0])
        np.testing.assert_allclose(new_obs[:, 41:47], goal - ref_obs[:, 29:35], atol=2e-5)
    for field in ("bus_euler", "bus_ang_vel", "e_att", "bus_coupling"):  # kept as recorded, and carrying values
        if field in lay.slices:
            np.testing.assert_array_equal(new_obs[:, lay.slices[field]], obs[:, lay.slices[field]])
            assert np.abs(obs[1:, lay.slices[field]]).max() > 1e-4
    if "attitude_forecast" in lay.slices:  # rebuilt for the new goal (and equal to the env's above)
        sl = lay.slices["attitude_forecast"]
        assert np.abs(new_obs[:, sl] - obs[:, sl]).max() > 1e-3
    env.close()


def test_final_pose_outside_the_workspace_is_not_relabelled():
    r = HindsightRelabeller()
    obs = np.zeros((3, 41), np.float32)
    obs[:, 3] = obs[:, 7] = 1.0  # identity rotation in 6-D form
    obs[-1, 0:3] = [0.0, 0.0, -0.4]  # below the mount: outside the upper hemisphere shell
    assert r.relabel(obs, {"joint_velocity_command": np.zeros((2, 6))}) is None
    obs[-1, 0:3] = [0.0, 0.0, 0.4]
    assert r.relabel(obs, {"joint_velocity_command": np.zeros((2, 6))}) is not None
    obs[-1, 0:3] = [0.0, 0.0, 0.9]  # beyond the outer radius
    assert r.relabel(obs, {"joint_velocity_command": np.zeros((2, 6))}) is None


def test_relabel_rejects_bad_shapes():
    r = HindsightRelabeller()
    with pytest.raises(ValueError, match="obs must have shape"):
        r.relabel(np.zeros((3, 40)), {"joint_velocity_command": np.zeros((2, 6))})
    with pytest.raises(ValueError, match="joint_velocity_command"):
        r.relabel(np.zeros((3, 41)), {"joint_velocity_command": np.zeros((3, 6))})
    with pytest.raises(ValueError, match=r"obs must have shape \(T \+ 1, 47\)"):
        HindsightRelabeller(goal_joint_obs=True).relabel(np.zeros((3, 41)), {"joint_velocity_command": np.zeros((2, 6))})
    with pytest.raises(ValueError, match="goal_joint_obs must be True or False"):
        HindsightRelabeller(goal_joint_obs=1)


def test_goal_without_a_collision_free_configuration_is_not_replayed():
    """A final pose every IK solution of which puts the arm into the bus is a goal the env never
    draws (it resamples such targets), so it is not replayed; a pose with free solutions gets
    the nearest free one."""
    from envs.space_manipulator import collision
    from envs.space_manipulator.kinematics import analytic_ik, forward_kinematics, ik_candidates

    r = HindsightRelabeller(goal_joint_obs=True)
    # a pose in the workspace all 32 of whose configurations collide (found by sampling)
    pos, rot = forward_kinematics(np.array([2.552, 1.275, -1.843, 2.931, -0.992, 2.037]))
    assert r.in_workspace(pos)
    q, ok = analytic_ik(pos[None], rot[None])
    assert collision.in_collision(np.stack(ik_candidates(q[0], ok[0], np.zeros(6)))).all()
    assert r.goal_configuration(pos, rot, np.zeros(6)) is None
    obs = np.zeros((3, 47), np.float32)
    obs[:, 3:9] = [1, 0, 0, 0, 1, 0]
    obs[-1, 0:3], obs[-1, 3:9] = pos, np.concatenate([rot[:, 0], rot[:, 1]])
    assert r.relabel(obs, {"joint_velocity_command": np.zeros((2, 6))}) is None

    env = SpaceManipulatorEnv(backend="momentum")
    _, info = env.reset(seed=1)
    env.close()
    q_home = np.asarray(info["goal_joint_angles"])  # the env's pick for its target: free, in the workspace
    pos, rot = forward_kinematics(q_home)
    assert r.in_workspace(pos)
    q, ok = analytic_ik(pos[None], rot[None])
    cands = np.stack(ik_candidates(q[0], ok[0], q_home))
    free = ~collision.in_collision(cands)
    assert free[0] and np.abs(cands[0] - q_home).max() < 1e-6  # q_home itself, the nearest
    np.testing.assert_allclose(r.goal_configuration(pos, rot, q_home), q_home, atol=1e-6)
    obs[-1, 0:3], obs[-1, 3:9] = pos, np.concatenate([rot[:, 0], rot[:, 1]])
    obs[:, 29:35] = q_home
    new, _ = r.relabel(obs, {"joint_velocity_command": np.zeros((2, 6))})
    np.testing.assert_allclose(new[:, 41:], 0.0, atol=1e-5)  # the arm sits at its goal configuration


def _drive(env, action, steps, seed, key, options=None):
    """One episode with a constant action: manipulator observations, executed commands, the
    per-step ``info[key]``, manipulator rewards and reward terms."""
    obs, _ = env.reset(seed=seed, options=options)
    manip, cmds, extra, rewards, terms = [obs["manipulator"]], [], [], [], []
    for _ in range(steps):
        obs, _, _, _, info = env.step(action)
        manip.append(obs["manipulator"])
        cmds.append(info["joint_velocity_command"])
        extra.append(info[key])
        rewards.append(info["rewards"]["manipulator"])
        terms.append(info["reward_terms"]["manipulator"])
    return np.array(manip), np.array(cmds), np.array(extra), np.array(rewards), terms


def _assert_relabelling_replays(env, obs, infos, drive):
    """The relabelled rewards equal those of the same episode re-run with its final pose as the target."""
    relabeller = HindsightRelabeller(env.core.reward_config, workspace=(0.0, 5.0))
    assert relabeller.info_keys == tuple(infos)
    _, new_rewards = relabeller.relabel(obs, infos)
    goal = {"target_pos": env.origin + obs[-1, 0:3].astype(float), "target_quat": matrix_to_quat(rotation_from_rot6(obs[-1, 3:9]))}
    *_, ref_rewards, _ = drive(env, goal)
    np.testing.assert_allclose(new_rewards, ref_rewards, atol=2e-5)
    return relabeller


def test_collision_penalty_is_an_opt_in_term_that_relabelling_keeps():
    def drive(env, options=None):
        return _drive(env, {"manipulator": -0.6 * (np.arange(6) == 1), "base": np.zeros(3)}, 20, 11, "collision", options)

    *_, plain_terms = drive(SpaceManipulatorEnv(backend="momentum", episode_steps=20))
    assert "collision" not in plain_terms[0]  # the paper's reward by default
    # a wide workspace: the episode's final pose becomes the reset target of the replay
    env = SpaceManipulatorEnv(backend="momentum", episode_steps=20, reward_config={"k_collision": 0.5}, workspace=(0.0, 5.0))
    obs, cmds, cols, rewards, terms = drive(env)
    assert cols.any() and not cols.all()  # the shoulder swings the arm through the bus (no contact forces here)
    np.testing.assert_array_equal([t["collision"] for t in terms], -0.5 * cols)
    _assert_relabelling_replays(env, obs, {"joint_velocity_command": cmds, "collision": cols}, drive)
    with pytest.raises(ValueError, match="unknown key"):
        SpaceManipulatorEnv(backend="momentum", reward_config={"k_colision": 1.0})


@pytest.mark.parametrize("backend", ["momentum", "pybullet"])
def test_joint_stop_penalty_is_the_cut_command_and_relabelling_keeps_it(backend):
    from envs.space_manipulator import model

    q0 = model.HOME_JOINT_ANGLES.copy()
    q0[5] = np.pi - 0.25  # wrist 3: 2 rad/s for 0.1 s is free once, then 0.5 of 2 rad/s, then 0

    def drive(env, options=None):
        return _drive(env, {"manipulator": np.array([0, 0, 0, 0, 0, 1.0]), "base": np.zeros(3)}, 6, 3, "joint_stop_cut", options)

    kw = dict(backend=backend, episode_steps=6, initial_joint_angles=q0, workspace=(0.0, 5.0))
    *_, cuts, _, plain_terms = drive(SpaceManipulatorEnv(**kw))
    # (2 - 0.5) / 2, then 2 / 2 (PyBullet's motor leaves the joint ~1e-6 rad short of where it was sent)
    np.testing.assert_allclose(cuts, [0.0, 0.75, 1.0, 1.0, 1.0, 1.0], atol=1e-5)
    assert "joint_stop" not in plain_terms[0]  # the paper's reward by default
    env = SpaceManipulatorEnv(reward_config={"k_joint_stop": 0.2}, **kw)
    obs, cmds, cuts, rewards, terms = drive(env)
    np.testing.assert_allclose([t["joint_stop"] for t in terms], -0.2 * cuts)
    relabeller = _assert_relabelling_replays(env, obs, {"joint_velocity_command": cmds, "joint_stop_cut": cuts}, drive)
    with pytest.raises(ValueError, match="k_joint_stop is set: pass the per-step joint_stop_cut"):
        relabeller.relabel(obs, {"joint_velocity_command": cmds})
    env.close()


@pytest.mark.parametrize("backend", ["momentum", "pybullet"])
def test_arm_attitude_term_is_the_bus_attitude_error_and_relabelling_keeps_it(backend):
    """reward_config k_arm_attitude adds -k e_att (the bus attitude error after the step) to the
    arm's reward; the base's reward is unchanged; relabelled rewards replay the env's."""
    def drive(env, options=None):  # the shoulder swings: the bus turns the other way
        return _drive(env, {"manipulator": 0.8 * (np.arange(6) == 0), "base": np.zeros(3)}, 8, 5, "e_att", options)

    kw = dict(backend=backend, episode_steps=8, workspace=(0.0, 5.0))
    *_, plain_att, plain_rewards, plain_terms = drive(SpaceManipulatorEnv(**kw))
    assert "bus_attitude" not in plain_terms[0]
    env = SpaceManipulatorEnv(**kw, reward_config={"k_arm_attitude": 2.0})
    obs, cmds, att, rewards, terms = drive(env)
    assert att[-1] > 0.02  # the bus did turn (about 0.01 rad per step here)
    np.testing.assert_allclose(att, plain_att)
    np.testing.assert_allclose([t["bus_attitude"] for t in terms], -2.0 * att)
    np.testing.assert_allclose(rewards, plain_rewards - 2.0 * att, atol=1e-9)
    _assert_relabelling_replays(env, obs, {"joint_velocity_command": cmds, "e_att": att}, drive)
    env.close()
    from envs.space_manipulator import task

    z = np.zeros(6)
    with pytest.raises(ValueError, match="k_arm_attitude is set: pass the per-step bus attitude error"):
        task.manipulator_reward_terms(0.1, 0.2, 0.3, z, z, task.RewardConfig(k_arm_attitude=1.0))


def test_team_reward_pays_both_agents_on_successful_steps_and_relabelling_keeps_it():
    """reward_config k_team adds +k to both agents' rewards on each step that meets all three
    thresholds; a replay relabelled to the episode's final pose pays it where the re-run with that
    pose as the target does."""
    from envs.space_manipulator import task

    def drive(env, options=None):  # a slow shoulder swing: the bus turns a little
        return _drive(env, {"manipulator": 0.3 * (np.arange(6) == 0), "base": np.zeros(3)}, 8, 5, "e_att", options)

    kw = dict(backend="momentum", episode_steps=8, workspace=(0.0, 5.0))
    env = SpaceManipulatorEnv(**kw, reward_config={"k_team": 0.7})
    obs, cmds, att, rewards, terms = drive(env)
    relabeller = _assert_relabelling_replays(env, obs, {"joint_velocity_command": cmds, "e_att": att}, drive)
    assert relabeller.info_keys == ("joint_velocity_command", "e_att")
    # the re-run with the final pose as the target: the last steps succeed, and both agents are paid for them
    goal = {"target_pos": env.origin + obs[-1, 0:3].astype(float), "target_quat": matrix_to_quat(rotation_from_rot6(obs[-1, 3:9]))}
    env.reset(seed=5, options=goal)
    paid = []
    for _ in range(8):
        _, _, _, _, info = env.step({"manipulator": 0.3 * (np.arange(6) == 0), "base": np.zeros(3)})
        ok = task.within_thresholds(info["e_pos"], info["e_ori"], info["e_att"])
        assert info["reward_terms"]["manipulator"]["team"] == info["reward_terms"]["base"]["team"] == 0.7 * float(ok)
        paid.append(bool(ok))
    assert paid[-1] and not paid[0]  # both cases occur
    env.close()
    with pytest.raises(ValueError, match="k_team is set: pass the per-step flange errors"):
        task.base_reward_terms(0.01, 0.01, np.zeros(3), np.zeros(3), task.RewardConfig(k_team=1.0))
