"""Cost constraints (issue 34 item 3, the constrained form): the env's per-step costs, DualPPO's
PPO-Lagrangian pricing of them, the dual step of the multipliers, relabelled episodes, and exact
save / resume of the multipliers."""

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from envs.space_manipulator import task
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.dual_ppo.buffers import HindsightRecorder

from .test_resume import N_ENVS, _assert_same, expert, make


class Infos(BaseCallback):
    """Keeps every step's infos (the env's rewards and costs, before DualPPO prices them)."""

    def __init__(self):
        super().__init__()
        self.steps = []

    def _on_step(self):
        self.steps.append([dict(i) for i in self.locals["infos"]])
        return True


def test_env_publishes_the_attitude_and_contact_costs_of_each_step():
    env = SpaceManipulatorVecEnv(8)
    env.seed(0)
    env.reset()
    rng = np.random.default_rng(0)
    arm = np.zeros((8, 6))
    arm[:4] = rng.uniform(-1, 1, (4, 6))  # envs 0-3 wander
    arm[4:, 1] = [1, -1, 1, -1]  # envs 4-7 drive the shoulder to its end: into the bus
    seen_att = seen_contact = 0
    for _ in range(49):  # within the first episode: the core's state is the step's
        _, _, _, infos = env.step({"manipulator": arm, "base": rng.uniform(-1, 1, (8, 3))})
        for i, info in enumerate(infos):
            assert info["costs"]["attitude"] == float(env.core.state["e_att"][i] > task.DEFAULT_REWARD.eps_att)
            assert info["costs"]["contact"] == float(bool(env.core.collision_pairs[i]))
            seen_att += info["costs"]["attitude"]
            seen_contact += info["costs"]["contact"]
    assert seen_att > 0 and seen_contact > 0  # both costs occur, so both comparisons above saw ones and zeros


def test_recovery_margin_is_the_angle_a_limit_torque_turns_the_lightest_axis_in_the_time_left():
    # 0.5 * (0.1 N m / 41.6 kg m^2) * (30 steps * 0.1 s)^2 = 0.0108173 rad
    got = task.attitude_recovery_margin([30, 0, -2], 0.1, 0.1, (41.6, 52.9, 52.9))
    np.testing.assert_allclose(got, [0.5 * 0.1 / 41.6 * 9.0, 0.0, 0.0], rtol=1e-12)
    assert got[0] == pytest.approx(0.0108173, rel=1e-5)


def test_unrecoverable_attitude_cost_fires_above_threshold_plus_the_time_left_margin():
    """The arm swings at full speed (its reaction turns the bus well past the threshold, and does
    so early, where the margin is large) and the bus torque is off."""
    env = SpaceManipulatorVecEnv(4)
    env.seed(2)
    env.reset()
    eps = task.DEFAULT_REWARD.eps_att
    arm = np.array([[1, 0, 0, 1, 1, 1], [-1, 0, 0, -1, 1, -1], [1, 0, 0, 0, 0, 0], [0, 0, 0, 1, -1, 1]], float)
    fired_att_only = fired_both = 0
    for step in range(1, 50):  # within the first episode: the history is this episode's
        _, _, _, infos = env.step({"manipulator": arm, "base": np.zeros((4, 3))})
        margin = 0.5 * 0.1 / 41.6 * ((50 - step) * 0.1) ** 2
        for i, info in enumerate(infos):
            e_att = env.core.history["e_att"][i, step - 1]
            assert info["costs"]["attitude_unrecoverable"] == float(e_att > eps + margin), (step, i)
            fired_both += info["costs"]["attitude_unrecoverable"]
            fired_att_only += info["costs"]["attitude"] - info["costs"]["attitude_unrecoverable"]
    assert fired_both > 0 and fired_att_only > 0  # steps on both sides of the margin were seen


def _constrained(constraints, n_steps=20, **kw):
    env = SpaceManipulatorVecEnv(2)
    env.seed(1)
    return DualPPO("DualAgentPolicy", env, n_steps=n_steps, batch_size=20, n_epochs=1, guidance="none", her_updates=0,
                   policy_kwargs=dict(net_arch=[8]), seed=0, cost_constraints=constraints, **kw)


def test_named_agents_train_on_the_priced_rewards_and_the_multiplier_takes_the_dual_step():
    cons = {"attitude": {"agents": ["base"], "limit": 0.1, "lr": 0.5, "init": 2.0},
            "contact": {"limit": 0.0, "lr": 0.25}}  # every agent, λ from 0
    model = _constrained(cons)
    cb = Infos()
    model.learn(40, callback=cb)  # one rollout of 20 steps x 2 envs, no episode ends (no bootstrap)
    steps = cb.steps
    assert len(steps) == 20
    att = np.array([[i["costs"]["attitude"] for i in s] for s in steps])
    contact = np.array([[i["costs"]["contact"] for i in s] for s in steps])
    r = {a: np.array([[i["rewards"][a] for i in s] for s in steps], np.float32) for a in ("manipulator", "base")}
    buf = model.rollout_buffer
    # λ_attitude = 2 priced the base agent's rewards only; λ_contact was 0 in this rollout
    np.testing.assert_allclose(buf["base"].rewards, r["base"] - 2.0 * att, rtol=0, atol=1e-6)
    np.testing.assert_allclose(buf["manipulator"].rewards, r["manipulator"], rtol=0, atol=1e-6)
    assert att.any()
    # the dual step with the rollout's mean costs per step
    assert model.lagrange_multipliers["attitude"] == pytest.approx(max(0.0, 2.0 + 0.5 * (att.mean() - 0.1)))
    assert model.lagrange_multipliers["contact"] == pytest.approx(0.25 * contact.mean())
    assert model.rollout_stats["costs"] == pytest.approx({"attitude": att.mean(), "contact": contact.mean()})


def test_a_met_constraint_lowers_its_price_to_zero_not_below():
    model = _constrained({"attitude": {"limit": 1.0, "lr": 10.0, "init": 0.5}})
    model.learn(40)
    assert model.lagrange_multipliers["attitude"] == 0.0  # J <= 1 always: 0.5 + 10 (J - 1) < 0, held at 0


def test_relabelled_episodes_carry_the_penalty_of_their_steps():
    class Relabeller:
        agent, info_keys = "manipulator", ()

        def relabel(self, obs, infos):
            return obs + 1.0, np.arange(len(obs) - 1, dtype=np.float32)

    rec = HindsightRecorder(Relabeller(), n_steps=4, n_envs=1, obs_dim=2)
    for t in range(4):
        term = {"terminal_observation": {"manipulator": np.zeros(2)}, "TimeLimit.truncated": True} if t == 3 else {}
        rec.record(t, {"manipulator": np.full((1, 2), t, np.float32)}, np.array([t == 0]), [term], np.array([t == 3]))
    offset = np.array([[-0.5], [0.0], [-1.0], [-2.0]], np.float32)
    (plain,), (priced,) = rec.relabelled_episodes(np.zeros((4, 1, 6))), rec.relabelled_episodes(np.zeros((4, 1, 6)), offset)
    np.testing.assert_array_equal(plain[1], [0, 1, 2, 3])
    np.testing.assert_array_equal(priced[1], [-0.5, 1.0, 1.0, 1.0])


def test_multipliers_are_saved_and_a_resumed_run_continues_exactly(tmp_path):
    cons = {"attitude": {"agents": "all", "limit": 0.05, "lr": 0.3}, "contact": {"agents": ["manipulator"], "limit": 0.0, "lr": 1.0}}
    c = N_ENVS * 30
    straight = make(cost_constraints=cons)
    straight.learn(3 * c)
    first = make(cost_constraints=cons)
    first.learn(c)
    assert first.lagrange_multipliers["attitude"] > 0  # priced from the first rollout on: a run that resumes must keep it
    first.save(tmp_path / "ckpt")
    plain = DualPPO.load(tmp_path / "ckpt", device="cpu")
    assert plain.lagrange_multipliers == first.lagrange_multipliers and plain.cost_constraints == first.cost_constraints
    resumed = DualPPO.load(tmp_path / "ckpt", env=SpaceManipulatorVecEnv(N_ENVS), expert=expert(N_ENVS), resume=True)
    resumed.learn(2 * c, reset_num_timesteps=False)
    assert resumed.lagrange_multipliers == straight.lagrange_multipliers
    _assert_same(straight, resumed)


@pytest.mark.parametrize("cons, match", [
    ({}, "non-empty dict"),
    ({"attitude": 0.1}, r"cost_constraints\['attitude'\] must map"),
    ({"attitude": {"agents": "all"}}, r"'limit' required"),
    ({"attitude": {"limit": 0.1, "rate": 1}}, r"takes the keys"),
    ({"attitude": {"limit": -0.1}}, r"\['limit'\] must be a finite number >= 0"),
    ({"attitude": {"limit": 0.1, "lr": 0}}, r"\['lr'\] must be a finite number > 0"),
    ({"attitude": {"limit": 0.1, "init": float("nan")}}, r"\['init'\] must be a finite number >= 0"),
    ({"attitude": {"limit": 0.1, "agents": ["arm"]}}, r"\['agents'\] must be 'all' or agents of this env"),
])
def test_bad_cost_constraints_are_refused_by_name(cons, match):
    with pytest.raises(ValueError, match=match):
        _constrained(cons)


def test_a_cost_the_env_does_not_publish_is_refused_by_name():
    model = _constrained({"fuel": {"limit": 0.1}})
    with pytest.raises(ValueError, match=r"no info\['costs'\]\['fuel'\]"):
        model.learn(40)
    with pytest.raises(ValueError, match="cost_info_key must be"):
        _constrained({"attitude": {"limit": 0.1}}, cost_info_key="")


def test_train_cli_parses_cost_constraints_and_refuses_bad_ones(tmp_path, monkeypatch, capsys):
    import json

    from sb3_dacmp import train

    assert train.parse_cost_constraints(["attitude=0.05", "contact=0,0.5,manipulator+base"]) == {
        "attitude": {"limit": 0.05}, "contact": {"limit": 0.0, "lr": 0.5, "agents": ["manipulator", "base"]}}
    for bad in (["attitude"], ["attitude=x"], ["attitude=0.1", "attitude=0.2"], ["=0.1"], ["a=1,2,all,4"]):
        with pytest.raises(ValueError, match="--cost-constraint"):
            train.parse_cost_constraints(bad)
    monkeypatch.chdir(tmp_path)
    common = ["--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--guidance", "none", "--her-updates", "0",
              "--eval-episodes", "0", "--eval-every", "0", "--iterations", "1"]
    with pytest.raises(SystemExit):
        train.main(["--name", "bad", "--cost-constraint", "attitude=0.1,0.1,arm", *common])
    assert "--cost-constraint: cost_constraints['attitude']['agents']" in capsys.readouterr().err
    train.main(["--name", "c", "--cost-constraint", "attitude=0.02,0.5,base", *common])
    model = DualPPO.load(tmp_path / "runs" / "c" / "model.zip", device="cpu")
    assert model.cost_constraints == {"attitude": {"agents": ["base"], "limit": 0.02, "lr": 0.5, "init": 0.0}}
    row = (tmp_path / "runs" / "c" / "c_curve.csv").read_text().splitlines()
    header, values = row[0].split(","), row[1].split(",")
    assert float(values[header.index("lambda_attitude")]) == 0.0  # the first rollout's price
    cost = float(values[header.index("cost_attitude")])
    assert model.lagrange_multipliers["attitude"] == pytest.approx(max(0.0, 0.5 * (cost - 0.02)))
    assert json.loads((tmp_path / "runs" / "c" / train.RUN_CONFIG).read_text())["cost_constraint"] == ["attitude=0.02,0.5,base"]
