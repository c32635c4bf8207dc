"""The path-shape analysis: the bus rotation of any joint path against the env's physics, the
bend measure, and the paths it reads from a model's rollouts and from a plan pool."""

import numpy as np
import pytest

from envs.space_manipulator.momentum import path_attitude
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp.analysis import path_shape
from sb3_dacmp.experts.trajopt import CONTROL_DT, VMAX


def drive(env, velocities):
    """Command joint velocities (rad/s) with zero bus torque; the joint path and the bus's rotation angle."""
    info0 = env.reset_infos[0]
    q, quat0 = np.asarray(info0["joint_angles"], float), np.asarray(info0["base_quat"], float)
    path = [q.copy()]
    for u in velocities:
        _, _, dones, infos = env.step({"manipulator": (np.asarray(u) / VMAX)[None], "base": np.zeros((1, 3))})
        assert not dones[0]
        path.append(np.asarray(infos[0]["joint_angles"], float).copy())
    quat1 = np.asarray(infos[0]["base_quat"], float)
    return np.array(path), 2 * np.arccos(min(1.0, abs(float(np.dot(quat0, quat1)))))


def loop(joints=(0, 1), rate=1.0, steps=5):
    out = []
    for j, sign in [(joints[0], 1), (joints[1], 1), (joints[0], -1), (joints[1], -1)]:
        for _ in range(steps):
            u = np.zeros(6)
            u[j] = sign * rate
            out.append(u)
    return out


def test_a_closed_joint_loop_turns_the_bus_as_the_env_does():
    """A loop that brings every joint back still leaves the bus turned (the path, not the end
    points, sets the rotation): path_attitude gives the momentum env's rotation within 0.5 %."""
    env = SpaceManipulatorVecEnv(1, backend="momentum")
    env.seed(0)
    env.reset()
    path, turned = drive(env, loop())
    np.testing.assert_allclose(path[-1], path[0], atol=1e-9)
    assert turned > 0.005
    assert path_attitude(path) == pytest.approx(turned, rel=5e-3)
    # straight out and straight back along the same line: no net rotation
    back = [np.r_[0.8, -0.6, 0.4, 0, 0, 0]] * 6 + [-np.r_[0.8, -0.6, 0.4, 0, 0, 0]] * 6
    env.reset()
    path2, turned2 = drive(env, back)
    assert turned2 < 1e-6 and path_attitude(path2) < 1e-9


def test_path_attitude_of_a_straight_polyline_matches_the_compiled_twin_and_batches():
    """The compiled kernel (its own loop, written separately) gives the same straight-path rotation."""
    from envs.space_manipulator import kernels

    rng = np.random.default_rng(0)
    q0 = np.array([1.2, -1.4, 1.7, -1.2, 0.3, -0.2])
    q1 = q0 + rng.uniform(-1, 1, (4, 6))
    s = np.linspace(0, 1, 11)[None, :, None]
    lines = q0[None, None] + s * (q1 - q0)[:, None]
    out = np.empty(4)
    kernels.straight_path_attitude(q0, q1, 10, out)
    np.testing.assert_allclose(path_attitude(lines), out, rtol=0, atol=1e-12)
    assert path_attitude(lines[2]) == pytest.approx(path_attitude(lines)[2], abs=1e-15)
    with pytest.raises(ValueError, match="paths must be"):
        path_attitude(np.zeros((5, 4)))


def test_bend_of_a_line_an_l_shape_and_a_loop():
    line = np.linspace(0, 1, 5)[:, None] * np.ones(6)
    ell = np.zeros((5, 6))  # (0,0) -> (1,0) -> (1,1): the corner lies 1/sqrt(2) from a chord of length sqrt(2)
    ell[1:, 0] = [0.5, 1.0, 1.0, 1.0]
    ell[3:, 1] = [0.5, 1.0]
    b = path_shape.bend(np.stack([line, ell]))
    np.testing.assert_allclose(b, [0.0, 0.5], atol=1e-12)
    closed = np.stack([np.zeros(6), np.ones(6), np.zeros(6)])
    assert np.isnan(path_shape.bend(closed[None]))[0]


def test_model_paths_start_at_the_reset_and_follow_the_joints():
    from sb3_dacmp import DualPPO

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=10, batch_size=10, guidance="none",
                    policy_kwargs=dict(net_arch=[8]), seed=0)
    got = path_shape.model_paths(model, episodes=3, seed=5, n_envs=2, env_kwargs={"episode_steps": 12})
    paths = got["paths"]
    assert paths.shape == (3, 13, 6) and len(got["records"]) == 3
    env = SpaceManipulatorVecEnv(2, episode_steps=12)
    env.seed(5)
    env.reset()
    np.testing.assert_allclose(paths[0, 0], env.reset_infos[0]["joint_angles"])
    steps = np.abs(np.diff(paths, axis=1))
    assert steps.max() <= VMAX * CONTROL_DT + 1e-9 and steps.max() > 0  # the joints move, within their rate limit per step


def test_pool_paths_integrate_the_feasible_plans(tmp_path):
    rng = np.random.default_rng(1)
    x0 = np.zeros((3, 13))
    x0[:, :6] = rng.uniform(-1, 1, (3, 6))
    controls = rng.uniform(-0.5, 0.5, (3, 4, 9))
    f = tmp_path / "pool.npz"
    np.savez(f, x0=x0, controls=controls, done=np.array([True, True, False]), feasible=np.array([True, False, True]))
    paths = path_shape.pool_paths(str(f))["paths"]
    assert paths.shape == (1, 5, 6)  # only the plan both solved and feasible
    np.testing.assert_allclose(paths[0, -1], x0[0, :6] + CONTROL_DT * controls[0, :, :6].sum(0))
    np.savez(f, x0=x0, controls=controls, done=np.zeros(3, bool), feasible=np.ones(3, bool))
    with pytest.raises(ValueError, match="no feasible plan"):
        path_shape.pool_paths(str(f))


def test_binned_rows_and_the_command(tmp_path, capsys):
    sh = {"chord_attitude": np.array([0.01, 0.04, 0.09, 0.1]), "path_attitude": np.array([0.01, 0.03, 0.04, 0.05]),
          "bend": np.array([0.1, 0.2, 0.5, 0.7])}
    rows = path_shape.binned(sh, [{"success": 1}, {"success": 0}, {"success": 1}, {"success": 0}])
    assert [r["episodes"] for r in rows] == [1, 1, 0, 2]
    assert rows[3]["success"] == 0.5 and rows[3]["path_attitude"] == pytest.approx(0.045) and rows[3]["bend"] == pytest.approx(0.6)
    with pytest.raises(SystemExit):
        path_shape.main([])
    assert "--model" in capsys.readouterr().err
