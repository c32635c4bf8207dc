"""The clearance shield (sb3_dacmp/shield.py): a safety filter on the arm's joint-velocity command."""

import numpy as np
import pytest

from envs.space_manipulator import collision, model
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp.shield import VMAX, ClearanceShield, ShieldVecEnv, clearance_filter, rate_box


def _free_configs(n, seed=0):
    """Collision-free configurations with some pair within 0.05 m (where the shield matters)."""
    rng = np.random.default_rng(seed)
    q = model.HOME_JOINT_ANGLES + rng.normal(0, 1.2, (40 * n, 6))
    q = np.clip(q, -model.JOINT_LIMITS + 0.05, model.JOINT_LIMITS - 0.05)
    clear, grad = collision.clearance_jacobians(q)
    movable = np.abs(grad).max(2) > 1e-6  # some pairs no joint can move apart (a capsule turning about its axis)
    closest = np.where(movable, clear, np.inf).min(1)
    q = q[(closest > 0.005) & (closest < 0.05) & ~collision.in_collision(q)][:n]
    assert len(q) == n
    return q


def _approach(q):
    """Full-speed rates straight toward each configuration's closest movable pair."""
    clear, grad = collision.clearance_jacobians(q)
    clear = np.where(np.abs(grad).max(2) > 1e-6, clear, np.inf)
    g = grad[np.arange(len(q)), clear.argmin(1)]
    return -VMAX * g / np.abs(g).max(1, keepdims=True)


def test_compiled_and_reference_filters_agree():
    q = _free_configs(40)
    qdot = np.random.default_rng(1).uniform(-VMAX, VMAX, q.shape)
    qdot[::2] = _approach(q[::2])
    a, acted_a = clearance_filter(q, qdot, 0.01, 0.3, engine="numba", respect_limits=True)
    b, acted_b = clearance_filter(q, qdot, 0.01, 0.3, engine="numpy", respect_limits=True)
    assert acted_a.sum() >= 5  # the comparison covers real projections
    np.testing.assert_array_equal(acted_a, acted_b)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


def test_commands_that_keep_every_pair_clear_pass_unchanged_and_others_are_made_safe():
    q = _free_configs(120, seed=2)
    qdot = np.random.default_rng(3).uniform(-VMAX, VMAX, q.shape) * 0.3
    qdot[::3] = _approach(q[::3])
    out, acted = clearance_filter(q, qdot, 0.01, 0.3, engine="numpy", respect_limits=True)
    clear, grad = collision.clearance_jacobians(q)
    watched = (clear < 0.3) & (np.einsum("npj,npj->np", grad, grad) >= 1e-12)  # the pairs a joint can move
    lo, hi = zip(*(rate_box(x) for x in q))
    inside_box = np.all((qdot >= np.array(lo)) & (qdot <= np.array(hi)), axis=1)
    safe_before = np.all(~watched | (clear + 0.1 * np.einsum("npj,nj->np", grad, qdot) >= 0.01), axis=1)
    keep = safe_before & inside_box
    assert keep.sum() >= 10 and (~keep).sum() >= 5
    np.testing.assert_array_equal(out[keep], qdot[keep])
    assert not acted[keep].any()
    # every changed command meets every watched pair's linearised bound (the projection converged)
    after = clear + 0.1 * np.einsum("npj,nj->np", grad, out)
    assert np.all(~watched | (after >= 0.01 - 1e-6))


def test_a_two_step_guard_keeps_the_clearance_if_the_command_is_executed_twice():
    """steps=2: every watched pair's linearised clearance holds after two steps at the filtered
    rate (a command the env may execute again, as under an action delay), where the one-step
    filter's does not always; the compiled filter equals the reference; bad steps are refused."""
    q = _free_configs(60, seed=4)
    qdot = _approach(q)
    clear, grad = collision.clearance_jacobians(q)
    watched = (clear < 0.3) & (np.einsum("npj,npj->np", grad, grad) >= 1e-12)
    two = lambda out: clear + 0.2 * np.einsum("npj,nj->np", grad, out)  # noqa: E731
    one_step, _ = clearance_filter(q, qdot, 0.01, 0.3, engine="numpy", respect_limits=True)
    guarded, acted = clearance_filter(q, qdot, 0.01, 0.3, engine="numpy", respect_limits=True, steps=2)
    assert np.all(~watched | (two(guarded) >= 0.01 - 1e-6))
    assert np.any(watched & (two(one_step) < 0.01 - 1e-3))  # the guard is what made them safe
    compiled, acted_c = clearance_filter(q, qdot, 0.01, 0.3, engine="numba", respect_limits=True, steps=2)
    np.testing.assert_array_equal(acted_c, acted)
    np.testing.assert_allclose(compiled, guarded, rtol=0, atol=1e-9)
    for bad in (0, 1.5, True):
        with pytest.raises(ValueError, match="steps"):
            clearance_filter(q, qdot, steps=bad)


def test_the_shield_keeps_full_speed_commands_off_the_bus():
    """16 envs driven at constant random full-speed joint rates: without the shield every one
    touches the bus or itself within 50 steps; with it none does (momentum backend with contacts)."""
    rates = np.random.default_rng(0).uniform(-1, 1, (16, 6))
    touched = {}
    for shielded in (False, True):
        venv = SpaceManipulatorVecEnv(16)
        if shielded:
            venv = ShieldVecEnv(venv, ClearanceShield())
        venv.seed(0)
        venv.reset()
        hit = np.zeros(16, bool)
        for _ in range(50):
            infos = venv.step({"manipulator": rates, "base": np.zeros((16, 3))})[3]
            hit |= np.array([bool(i["collision"]) for i in infos])
        touched[shielded] = int(hit.sum())
        venv.close()
    assert touched == {False: 16, True: 0}


def test_the_delay_guard_cuts_the_contacts_of_commands_executed_a_step_late():
    """guard_steps=2 under an action delay (every second step, on average, the env executes the
    preceding command): 32 momentum envs driven by fresh random full-speed commands each step
    touch the bus or the arm itself in 14 envs with the plain shield and in 3 with the guard."""
    touched = {}
    for guard in (1, 2):
        venv = ShieldVecEnv(SpaceManipulatorVecEnv(32, action_delay=0.5), ClearanceShield(guard_steps=guard))
        venv.seed(0)
        venv.reset()
        rng = np.random.default_rng(1)
        hit = np.zeros(32, bool)
        for _ in range(50):
            infos = venv.step({"manipulator": rng.uniform(-1, 1, (32, 6)), "base": np.zeros((32, 3))})[3]
            hit |= np.array([bool(i["collision"]) for i in infos])
        touched[guard] = int(hit.sum())
        venv.close()
    assert touched[1] >= 8 and 3 * touched[2] <= touched[1], touched


def test_the_delay_guard_remembers_what_it_passed_until_the_episode_restarts():
    """The guard filters from where the preceding passed command would leave the arm: the same
    command at the same state passes differently after a fast command than on a fresh shield, and
    the same again once ``reset`` forgot the env; the plain shield keeps no state."""
    q = _free_configs(8, seed=2)
    toward = _approach(q) / VMAX
    guard, fresh = ClearanceShield(guard_steps=2), ClearanceShield(guard_steps=2)
    first, _ = fresh(q, toward)
    guard(q, np.clip(3 * toward, -1, 1))  # a fast command first, toward the obstacles
    after, _ = guard(q, toward)
    assert not np.allclose(after, first)
    guard.reset(range(4))
    again, _ = guard(q, toward)
    np.testing.assert_array_equal(again[:4], ClearanceShield(guard_steps=2)(q[:4], toward[:4])[0])
    plain = ClearanceShield()
    np.testing.assert_array_equal(plain(q, toward)[0], plain(q, toward)[0])
    assert ClearanceShield(guard_steps=2).config()["guard_steps"] == 2 and "guard_steps" not in plain.config()


def test_shield_steps_count_the_steps_it_changed_in_each_episode():
    venv = ShieldVecEnv(SpaceManipulatorVecEnv(4, episode_steps=20), ClearanceShield())
    venv.seed(0)
    venv.reset()
    rates = np.random.default_rng(5).uniform(-1, 1, (4, 6))
    acted = np.zeros(4, int)
    finished = []
    for _ in range(45):
        _, _, dones, infos = venv.step([{"manipulator": r, "base": np.zeros(3)} for r in rates])
        acted += [i["shield_acted"] for i in infos]
        for i in np.flatnonzero(dones):
            finished.append((infos[i]["shield_steps"], acted[i]))
            acted[i] = 0
    assert len(finished) == 8 and all(a == b for a, b in finished) and sum(a for a, _ in finished) > 0


def test_bad_shield_arguments_are_refused():
    with pytest.raises(ValueError, match="stop_distance < watch_distance"):
        ClearanceShield(0.1, 0.05)
    with pytest.raises(ValueError, match="ClearanceShield"):
        ShieldVecEnv(SpaceManipulatorVecEnv(1), shield=0.3)
    with pytest.raises(ValueError, match=r"\(n, 6\)"):
        clearance_filter(np.zeros(6), np.zeros(6))
    for bad in (0, 1.5, True, "2"):
        with pytest.raises(ValueError, match="guard_steps must be an integer >= 1"):
            ClearanceShield(guard_steps=bad)


def test_evaluation_with_the_shield(capsys):
    from sb3_dacmp.evaluate import evaluate_model, main
    from sb3_dacmp.reference import load_reference

    m = load_reference()
    res = evaluate_model(m, 4, 0, 4, {"backend": "momentum"}, shield=True)
    assert res["config"]["shield"] == {"stop_distance": 0.01, "watch_distance": 0.3}
    steps = [r["shield_steps"] for r in res["per_episode"]]
    assert res["shield"]["episodes_acted"] == pytest.approx(np.mean(np.array(steps) > 0))
    with pytest.raises(ValueError, match="shield must be"):
        evaluate_model(m, 1, 0, 1, {"backend": "momentum"}, shield="yes")
    for argv in (["--expert", "gjm", "--shield"], ["--model", "reference", "--shield-stop-distance", "0.02"],
                 ["--model", "reference", "--shield-guard-steps", "2"]):
        with pytest.raises(SystemExit):
            main(argv + ["--episodes", "1", "--backend", "momentum", "--no-progress"])
        assert "shield" in capsys.readouterr().err


class _Recording(ClearanceShield):
    """The default shield, recording what it changed: [(q, actions in, actions out, acted)]."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __call__(self, joint_angles, arm_actions):
        out, acted = super().__call__(joint_angles, arm_actions)
        self.calls.append((np.array(joint_angles), np.array(arm_actions), out.copy(), acted.copy()))
        return out, acted


def test_dualppo_with_the_shield_executes_stores_and_trains_on_the_filtered_action(tmp_path):
    import torch as th
    from stable_baselines3.common.callbacks import BaseCallback

    from sb3_dacmp import DualPPO
    from sb3_dacmp.evaluate import evaluate_model

    shield = _Recording()
    m = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(8, episode_steps=20), n_steps=40, batch_size=80, n_epochs=1,
                guidance="none", her_updates=0, seed=0, shield=shield,
                policy_kwargs={"net_arch": [16], "log_std_init": 1.0})  # wide exploration: full-speed commands

    class Check(BaseCallback):
        def _on_step(self):
            return True

        def _on_rollout_end(self):
            buf = self.model.rollout_buffer["manipulator"]
            self.actions, self.log_probs = buf.actions.copy(), buf.log_probs.copy()
            with th.no_grad():
                obs = th.as_tensor(buf.observations.reshape(-1, buf.observations.shape[-1]))
                _, lp, _ = self.model.policy.evaluate_actions("manipulator", obs, th.as_tensor(buf.actions.reshape(-1, 6)))
            self.policy_lp = lp.numpy().reshape(buf.log_probs.shape)

    cb = Check()
    m.learn(320, callback=cb)
    assert len(shield.calls) == 40
    acted = np.stack([c[3] for c in shield.calls])  # (steps, envs)
    assert acted.sum() > 0
    outs = np.stack([c[2] for c in shield.calls])
    np.testing.assert_allclose(cb.actions[acted], outs[acted], rtol=0, atol=1e-6)  # stored = executed
    np.testing.assert_allclose(cb.log_probs, cb.policy_lp, rtol=0, atol=1e-4)  # its log-probability, recomputed
    assert m.rollout_stats["shield_fraction"] == pytest.approx(acted.mean())
    # saved with the model; evaluation applies it unless told not to
    m.save(tmp_path / "m.zip")
    loaded = DualPPO.load(tmp_path / "m.zip", device="cpu")
    assert loaded.shield.config() == {"stop_distance": 0.01, "watch_distance": 0.3}
    assert evaluate_model(loaded, 2, 0, 2, {"backend": "momentum", "episode_steps": 10})["config"]["shield"] is not None
    assert evaluate_model(loaded, 2, 0, 2, {"backend": "momentum", "episode_steps": 10}, shield=False)["config"]["shield"] is None
    with pytest.raises(ValueError, match="shield must be"):
        DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(1), guidance="none", shield="on")
    from envs.wrappers import AgentView

    with pytest.raises(ValueError, match="'manipulator' agent"):
        DualPPO("DualAgentPolicy", AgentView(SpaceManipulatorVecEnv(1), layout="joint"), guidance="none", shield=True)
