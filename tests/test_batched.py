"""The batched momentum backend against PyBullet, and the SB3 vector env."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, collision, model
from envs.space_manipulator.kinematics import dh_frames, quat_to_matrix, rotation_angle
from envs.space_manipulator.momentum import MomentumBackend, system_momentum
from envs.space_manipulator.robot import SpaceRobotSim
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

from .conftest import COLLISION_FREE_SEEDS, random_commands


@pytest.mark.parametrize("seed", COLLISION_FREE_SEEDS)
def test_momentum_backend_agrees_with_pybullet_at_1khz(seed):
    envs = {b: SpaceManipulatorEnv(backend=b, physics_dt=1e-3) for b in ("pybullet", "momentum")}
    for e in envs.values():
        e.reset(seed=0)
    torques = np.random.default_rng(100 + seed).uniform(-1, 1, (50, 3))
    worst_att = worst_ee = 0.0
    for a, tau in zip(random_commands(seed), torques):
        act = {"manipulator": a, "base": tau}
        i_pb = envs["pybullet"].step(act)[-1]
        i_mm = envs["momentum"].step(act)[-1]
        assert not i_pb["collision"] and not i_mm["collision"]
        r_pb, r_mm = quat_to_matrix(i_pb["base_quat"]), quat_to_matrix(i_mm["base_quat"])
        worst_att = max(worst_att, rotation_angle(r_pb.T @ r_mm))
        worst_ee = max(worst_ee, np.linalg.norm(i_pb["ee_pos"] - i_mm["ee_pos"]))
    assert i_pb["e_att"] > 0.02  # the episode really rotates the bus
    assert worst_att < 0.002 and worst_ee < 0.002


def test_collision_flags_agree_with_pybullet():
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (400, 6))
    cap, box = collision.clearances(q)
    clearance = np.minimum(cap.min(1), box.min(1))
    q = q[np.abs(clearance) > 0.003]  # leave out grazing contacts, where margins differ
    sim = SpaceRobotSim()
    ref = np.array([sim.in_collision_at(c) for c in q])
    mine = collision.in_collision(q)
    assert 0.2 < ref.mean() < 0.9  # both kinds are in the set
    np.testing.assert_array_equal(mine, ref)
    sim.close()


def _link_states(backend: MomentumBackend):
    """Every body's COM, rotation and velocities, built link by link from the state (finite
    differences of the forward kinematics), independently of the backend's momentum matrices."""
    s = backend.state()
    r_bus, w = quat_to_matrix(s["bus_quat"]), s["bus_ang_vel"]
    inertials = model.link_inertials()

    def bodies_in_bus_frame(q):
        f = dh_frames(q)
        com = [np.zeros((len(q), 3)), np.tile(np.array(model.MOUNT_POS) + model.UR5_BASE_COM, (len(q), 1))]
        rot = [np.tile(np.eye(3), (len(q), 1, 1))] * 2
        for i in range(6):
            r = f[:, i + 1, :3, :3]
            com.append(np.einsum("bij,j->bi", r, model.LINK_COMS[i]) + f[:, i + 1, :3, 3] + model.MOUNT_POS)
            rot.append(r)
        return np.stack(com, 1), np.stack(rot, 1)

    eps = 1e-5  # central differences along qdot
    com_b, rot_b = bodies_in_bus_frame(s["q"])
    com_b2, rot_b2 = bodies_in_bus_frame(s["q"] + eps * s["qdot"])
    com_b0, rot_b0 = bodies_in_bus_frame(s["q"] - eps * s["qdot"])
    dcom_b = (com_b2 - com_b0) / (2 * eps)
    com = s["bus_pos"][:, None] + np.einsum("bij,bnj->bni", r_bus, com_b)
    rot = np.einsum("bij,bnjk->bnik", r_bus, rot_b)
    rel = com - s["bus_pos"][:, None]
    lin = np.cross(w[:, None], rel) + np.einsum("bij,bnj->bni", r_bus, dcom_b)
    # The bus velocity follows from the fixed system centre of mass: sum m_i v_i = 0.
    m = np.array([i.mass for i in inertials])
    m[0] *= backend.mass_scale[0]
    v_bus = -(m[None, :, None] * lin).sum(1) / m.sum()
    lin = lin + v_bus[:, None]
    # link angular velocities from the rotation finite differences
    drot = np.einsum("bnij,bnkj->bnik", rot_b2, rot_b0)  # R(+eps) R(-eps)^T = exp(2 eps [w])
    w_rel = np.stack([drot[..., 2, 1] - drot[..., 1, 2], drot[..., 0, 2] - drot[..., 2, 0], drot[..., 1, 0] - drot[..., 0, 1]], -1) / (4 * eps)
    ang = w[:, None] + np.einsum("bij,bnj->bni", r_bus, w_rel)
    return com, rot, lin, ang, v_bus, s


def test_momentum_backend_conserves_momentum_to_round_off():
    backend = MomentumBackend(num_envs=3)
    for i in range(3):
        backend.reset(i, model.HOME_JOINT_ANGLES)
    rng = np.random.default_rng(0)
    for _ in range(30):
        backend.step(rng.uniform(-2, 2, (3, 6)), np.zeros((3, 3)))
    com, rot, lin, ang, v_bus, s = _link_states(backend)
    for b in range(3):
        c, p, l = system_momentum(com[b], rot[b], lin[b], ang[b])
        assert np.linalg.norm(l) < 1e-8  # round-off + O(eps^2) of the finite-difference check
        np.testing.assert_allclose(c, backend.com0[b], atol=1e-12)  # the centre of mass never moved
    np.testing.assert_allclose(backend.L, 0.0, atol=1e-12)


def test_bus_torque_changes_momentum_by_the_impulse():
    backend = MomentumBackend(num_envs=1)
    backend.reset(0, model.HOME_JOINT_ANGLES)
    for _ in range(10):
        backend.step(np.zeros((1, 6)), np.array([[0.0, 0.1, 0.0]]))
    np.testing.assert_allclose(np.linalg.norm(backend.L), 0.1 * 1.0, rtol=1e-6)


def test_vec_env_replays_single_envs_and_auto_resets():
    n = 3
    venv = SpaceManipulatorVecEnv(n, episode_steps=6)
    venv.seed(20)
    obs = venv.reset()
    assert obs["manipulator"].shape == (n, 41) and obs["base"].shape == (n, 15)
    single = SpaceManipulatorEnv(backend="momentum", episode_steps=6)
    o, _ = single.reset(seed=21)
    np.testing.assert_array_equal(obs["manipulator"][1], o["manipulator"])
    rng = np.random.default_rng(0)
    for t in range(6):
        acts = [{"manipulator": rng.uniform(-1, 1, 6), "base": rng.uniform(-1, 1, 3)} for _ in range(n)]
        obs, rew, dones, infos = venv.step(acts)
        o, r, _, trunc, info = single.step(acts[1])
        assert rew[1] == pytest.approx(r, rel=1e-6)
    assert dones.all() and trunc
    assert infos[1]["TimeLimit.truncated"]
    np.testing.assert_array_equal(infos[1]["terminal_observation"]["manipulator"], o["manipulator"])
    assert infos[1]["episode_metrics"]["ape"] == pytest.approx(info["episode_metrics"]["ape"])
    assert venv.reset_infos[1]["step"] == 0 and (obs["manipulator"][1] != o["manipulator"]).any()
    venv.close()


def test_vec_env_bad_actions_and_sb3_wrappers():
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    venv = VecNormalize(VecMonitor(SpaceManipulatorVecEnv(2, episode_steps=3)))
    venv.reset()
    for _ in range(3):
        obs, rew, dones, infos = venv.step([{"manipulator": np.zeros(6), "base": np.zeros(3)}] * 2)
    assert dones.all() and "episode" in infos[0]
    raw = SpaceManipulatorVecEnv(2)
    raw.reset()
    with pytest.raises(ValueError, match="one per env"):
        raw.step([{"manipulator": np.zeros(6), "base": np.zeros(3)}])
    with pytest.raises(ValueError, match="env 1"):
        raw.step([{"manipulator": np.zeros(6), "base": np.zeros(3)}, {"manipulator": np.full(6, 2.0), "base": np.zeros(3)}])
    with pytest.raises(ValueError, match="backend"):
        SpaceManipulatorVecEnv(2, backend="mujoco")
    with pytest.raises(ValueError, match="kinematic"):
        SpaceManipulatorVecEnv(2, actuation="ur5")


def test_bus_mass_variation_agrees_between_backends():
    infos = {}
    for b in ("pybullet", "momentum"):
        env = SpaceManipulatorEnv(backend=b, base_mass_variation=-0.5)
        env.reset(seed=0)
        for a in random_commands(COLLISION_FREE_SEEDS[0], 10):
            infos[b] = env.step({"manipulator": a, "base": np.zeros(3)})[-1]
        env.close()
    r = quat_to_matrix(infos["pybullet"]["base_quat"]).T @ quat_to_matrix(infos["momentum"]["base_quat"])
    assert rotation_angle(r) < 0.002 and infos["momentum"]["e_att"] > 0.01


@pytest.mark.parametrize("scenario", [
    {"disturbance_torque": 5.0},
    {"wheel_capacity": 3.0, "wheel_saturation": 1.0, "wheel_model": "physical"},
    {"wheel_capacity": 3.0, "wheel_saturation": 0.95, "wheel_model": "budget"},
], ids=["disturbance", "wheels_physical", "wheels_budget"])
def test_bus_scenarios_agree_between_backends(scenario):
    """The disturbance pulse and the reaction wheels (saturation, gyroscopic term) act the same in
    both backends: the bus attitudes agree to well under what the scenario itself changes."""
    bus_cmds = np.tile([1.0, -1.0, 1.0], (40, 1))  # one direction: the wheels fill up or block it
    quats = {}
    for kw in ({}, scenario):
        for b in ("pybullet", "momentum"):
            env = SpaceManipulatorEnv(backend=b, **kw)
            env.reset(seed=0)
            for a, tau in zip(random_commands(COLLISION_FREE_SEEDS[0], 40), bus_cmds):
                info = env.step({"manipulator": a, "base": tau})[-1]
            quats[(bool(kw), b)] = quat_to_matrix(info["base_quat"])
            env.close()
    between = rotation_angle(quats[(True, "pybullet")].T @ quats[(True, "momentum")])
    effect = rotation_angle(quats[(False, "momentum")].T @ quats[(True, "momentum")])
    assert effect > 0.005 and between < 0.05 * effect, (effect, between)


def test_momentum_env_renders_its_state_like_the_pybullet_env():
    frames = {}
    for backend in ("pybullet", "momentum"):
        env = SpaceManipulatorEnv(backend=backend, render_mode="rgb_array", render_size=(96, 72))
        env.reset(seed=2)
        first = env.render()
        for t in range(10):
            info = env.step({"manipulator": np.array([0.3, -0.3, 0.3, 0.3, 0.3, 0.3]), "base": np.zeros(3)})[4]
            assert not info["collision"]  # the backends agree only without contact forces
        frames[backend] = (first, env.render())
        env.close()
    (_, pb1), (mo0, mo1) = frames["pybullet"], frames["momentum"]
    moved = np.abs(mo1.astype(int) - mo0.astype(int)).mean()
    assert moved > 1.0  # the picture follows the arm
    assert np.abs(mo1.astype(int) - pb1.astype(int)).mean() < 0.1 * moved  # and shows the same state
