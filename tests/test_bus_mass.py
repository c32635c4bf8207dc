"""The online bus-mass estimate (sb3_dacmp/experts/bus_mass.py) against the true mass of simulated
episodes, and the optimiser fallback's bus-mass watch that acts on it (experts/fallback.py)."""

import numpy as np
import pytest

from envs.space_manipulator import model, momentum
from envs.space_manipulator.env import SpaceManipulatorEnv
from sb3_dacmp.experts.bus_mass import BusMassEstimator
from sb3_dacmp.experts.base import ExpertPolicy
from sb3_dacmp.experts.fallback import MASS_MISFIT_LIMIT, OptimiserFallback, fallback_from_flags

ARM = np.array([0.6, -0.5, 0.7, -0.4, 0.5, 0.3])  # normalised joint command: a motion that turns the bus


def _estimates(backend, steps=(2, 3, 6), seed=3, **scenario):
    """(scale, misfit) after each of ``steps`` steps of an episode driven by a fixed arm command and a
    small bus torque."""
    env = SpaceManipulatorEnv(backend=backend, **scenario)
    _, info = env.reset(seed=seed)
    est = BusMassEstimator(1)
    est.reset(0, info)
    out = {}
    for k in range(1, max(steps) + 1):
        _, _, _, _, info = env.step({"manipulator": ARM * np.cos(0.3 * k), "base": np.array([0.5, -0.3, 0.2])})
        est.observe(0, info)
        if k in steps:
            out[k] = est.estimate(0)
    env.close()
    assert est.steps(0) == max(steps)
    return out


@pytest.mark.parametrize("backend", ["momentum", "pybullet"])
@pytest.mark.parametrize("variation", [-0.5, 0.0, 0.3])
def test_the_estimate_is_the_true_bus_mass(backend, variation):
    for k, (scale, misfit) in _estimates(backend, base_mass_variation=variation).items():
        assert scale == pytest.approx(1 + variation, rel=0.01), f"after {k} steps"
        assert misfit < 0.01


def test_the_estimate_reads_the_delivered_torque_so_a_weaker_actuator_does_not_fool_it():
    # half the commanded torque delivered: info["bus_torque"] is what acted
    for scale, misfit in _estimates("momentum", base_efficiency_loss=0.5, base_mass_variation=-0.5).values():
        assert scale == pytest.approx(0.5, rel=0.01) and misfit < 0.01


def test_an_unmeasured_torque_shows_as_a_misfit():
    # a 10 N m pulse in the first step: momentum that no delivered torque accounts for
    for scale, misfit in _estimates("momentum", disturbance_torque=10.0).values():
        assert misfit > MASS_MISFIT_LIMIT


def test_nothing_to_fit_before_the_arm_moves():
    env = SpaceManipulatorEnv(backend="momentum")
    est = BusMassEstimator(1)
    est.reset(0, env.reset(seed=0)[1])
    assert est.estimate(0)[1] == float("inf")
    with pytest.raises(ValueError, match="no episode recorded"):
        BusMassEstimator(2).estimate(1)


def test_the_compiled_forecast_takes_the_bus_mass():
    rng = np.random.default_rng(0)
    q0 = np.asarray(model.HOME_JOINT_ANGLES, float)
    q1 = q0 + rng.uniform(-1.2, 1.2, (4, 6))
    nominal = momentum.attitude_costs(q0, q1)
    np.testing.assert_array_equal(momentum.attitude_costs(q0, q1, 1.0), nominal)
    # against the momentum backend moving straight with half the bus (no torque, from rest)
    for row in q1:
        backend = momentum.MomentumBackend(1, contacts=False)
        backend.set_bus_mass_scale(0, 0.5)
        backend.reset(0, q0)
        qdot = ((row - q0) / (20 * backend.control_dt))[None]
        for _ in range(20):
            backend.step(qdot, np.zeros((1, 3)))
        quat = backend.state()["bus_quat"][0]
        simulated = 2 * np.arccos(min(1.0, abs(quat[3])))
        assert momentum.attitude_costs(q0, row, 0.5)[0] == pytest.approx(simulated, rel=2e-2)
        assert momentum.attitude_costs(q0, row, 0.5)[0] > 1.2 * momentum.attitude_costs(q0, row)[0]


class Planning(ExpertPolicy):
    """Stands in for the optimiser: the first row of its plan as the action (0.5 planned at reset, 0.75
    late), recording late plans and re-solves with the bus they are made for."""

    agents = ("manipulator", "base")

    def __init__(self, n_envs):
        super().__init__(n_envs)
        self.plans = [None] * n_envs
        self.late, self.replans = [], []

    def _reset(self, i, info):
        self.plans[i] = np.full((50, 9), 0.5)

    def _act(self, infos):
        arm = np.array([np.full(6, 0.0 if p is None else p[0, 0]) for p in self.plans])
        return {"manipulator": arm, "base": -arm[:, :3]}

    def plan_from(self, i, info, k, mass_scale=1.0, arm_speed=1.0):
        self.late.append((k, mass_scale, round(arm_speed, 2)))
        self.plans[i] = np.full((50, 9), 0.75)

    def _replan(self, i, info, k, spin=None, mass_scale=None, arm_speed=None):
        self.replans.append((k, mass_scale, None if arm_speed is None else round(arm_speed, 2)))


@pytest.mark.parametrize("late_gate, late", [(0.0, True), (1e9, False)])
def test_a_kept_episode_of_a_light_bus_is_handed_over_at_the_watched_step(late_gate, late, fallback_episode):
    env = SpaceManipulatorEnv(backend="momentum", base_mass_variation=-0.5)
    fb = OptimiserFallback(1, gate=1e9, check_replans=False, watch_step=3, late_gate=late_gate)
    fb._expert = Planning(1)
    handed, sent = fallback_episode(fb, env)
    assert not handed
    status = fb.status(0)
    assert status["fallback_mass_estimate"] == pytest.approx(0.5, rel=0.01)
    assert status["fallback_late"] == (3 if late else None)
    assert fb._expert.late == ([(3, 0.5, 1.0)] if late else [])  # planned for the estimate, rounded to MASS_STEP
    assert sent == [-0.25] * 3 + [0.75 if late else -0.25] * (len(sent) - 3)


def test_the_late_gate_is_the_forecast_for_the_estimated_bus(fallback_episode):
    env = SpaceManipulatorEnv(backend="momentum", base_mass_variation=-0.5)
    info = env.reset(seed=4)[1]
    light, nominal = OptimiserFallback.forecast_of(info, 0.5), OptimiserFallback.forecast_of(info)
    assert light > nominal
    for gate, late in ((0.5 * (light + nominal), True), (1.01 * light, False)):
        fb = OptimiserFallback(1, gate=1e9, check_replans=False, watch_step=3, late_gate=gate)
        fb._expert = Planning(1)
        fallback_episode(fb, env)
        assert (fb.status(0)["fallback_late"] is not None) == late


def test_an_episode_handed_over_at_reset_is_re_solved_for_the_estimated_bus(fallback_episode):
    env = SpaceManipulatorEnv(backend="momentum", base_mass_variation=-0.5)
    fb = OptimiserFallback(1, gate=0.0, check_replans=False, watch_step=3)
    fb._expert = Planning(1)
    handed, sent = fallback_episode(fb, env)
    assert handed and fb._expert.replans == [(3, 0.5, 1.0)] and fb._expert.late == []
    assert fb.status(0)["fallback_watch_replan"] and sent == [0.5] * len(sent)


@pytest.mark.parametrize("gate, late_gate", [(0.0, None), (1e9, 0.0)])
def test_a_slowed_arm_is_planned_for_at_the_speed_it_shows(gate, late_gate, fallback_episode):
    """Half the arm's speed (an efficiency loss): the measured rates are half the ones sent, so a
    handed episode is re-solved, or a kept one planned late, for an arm at 0.5 (the nominal bus)."""
    env = SpaceManipulatorEnv(backend="momentum", arm_efficiency_loss=0.5)
    fb = OptimiserFallback(1, gate=gate, check_replans=False, watch_step=3, late_gate=late_gate)
    fb._expert = Planning(1)
    handed, _ = fallback_episode(fb, env)
    assert fb.status(0)["fallback_speed_estimate"] == pytest.approx(0.5, abs=1e-9)
    assert fb.status(0)["fallback_mass_estimate"] == pytest.approx(1.0, rel=0.01)
    assert (fb._expert.replans, fb._expert.late) == (([(3, 1.0, 0.5)], []) if handed else ([], [(3, 1.0, 0.5)]))


@pytest.mark.parametrize("scenario", [{}, {"base_mass_variation": 0.2}, {"disturbance_torque": 10.0}, {"base_efficiency_loss": 0.5},
                                      {"arm_efficiency_loss": 0.15}, {"obs_delay": 0.5}, {"action_delay": 0.5}, {"target_spin": 0.2}])
def test_a_bus_near_nominal_or_a_misfit_leaves_the_episode_as_it_was(scenario, fallback_episode):
    """Within the tolerance (a bus 20 % heavier, an arm 15 % slower, stale measurements or repeated
    commands that put the speed estimate a few per cent off), or where the mass fit does not hold (a
    pulse), nothing is re-planned and the actions are those of the fallback without the watch, step
    for step."""
    runs = []
    for watch in (0, 3):
        env = SpaceManipulatorEnv(backend="momentum", **scenario)
        fb = OptimiserFallback(1, gate=1e9, **({"watch_step": watch, "late_gate": 0.0} if watch else {}))
        fb._expert = Planning(1)
        runs.append(fallback_episode(fb, env))
        if watch:
            assert fb._expert.late == [] and fb._expert.replans == []
            assert fb.status(0)["fallback_mass_estimate"] is not None
    assert runs[0] == runs[1]


def test_the_bus_mass_watch_refuses_what_it_cannot_do():
    with pytest.raises(ValueError, match="watch_step must be an integer"):
        OptimiserFallback(1, watch_step=-1)
    with pytest.raises(ValueError, match="watch_step must be an integer"):
        OptimiserFallback(1, watch_step=50)  # no step left to plan
    with pytest.raises(ValueError, match="no effect without watch_step"):
        OptimiserFallback(1, watch_tolerance=0.2)
    with pytest.raises(ValueError, match="no effect without watch_step"):
        OptimiserFallback(1, late_gate=0.0)
    with pytest.raises(ValueError, match="use one or the other"):
        OptimiserFallback(1, watch_step=3, replan_every=10)
    for bad in (0.0, -0.1, float("nan"), True):
        with pytest.raises(ValueError, match="watch_tolerance"):
            OptimiserFallback(1, watch_step=3, watch_tolerance=bad)
    with pytest.raises(ValueError, match="late_gate"):
        OptimiserFallback(1, watch_step=3, late_gate=-1.0)
    with pytest.raises(ValueError, match="--fallback-watch-step needs --fallback-gate"):
        fallback_from_flags(None, watch_step=3)
    with pytest.raises(ValueError, match="--fallback-late-gate needs --fallback-watch-step"):
        fallback_from_flags(0.07, late_gate=0.0)
    assert fallback_from_flags(0.07, watch_step=3) == {"gate": 0.07, "replan_every": 0, "watch_step": 3,
                                                       "watch_tolerance": 0.25, "late_gate": None}


def test_a_late_plan_starts_at_its_step_for_the_bus_it_is_given():
    pytest.importorskip("casadi")
    from sb3_dacmp.experts.trajopt import TrajOptExpert

    env = SpaceManipulatorEnv(backend="momentum", episode_steps=12, base_mass_variation=-0.5)
    _, info = env.reset(seed=2)
    for _ in range(3):
        _, _, _, _, info = env.step({"manipulator": ARM * 0.3, "base": np.zeros(3)})
    expert = TrajOptExpert(1, goals=1, episode_steps=12, max_iter=30)
    expert.plan_from(0, info, 3, 0.5)
    plan = expert.plans[0]
    assert plan.shape == (12, 9) and not plan[:3].any() and np.abs(plan[3:]).max() > 0
    assert expert.steps[0] == 3 and expert.status[0]["from_step"] == 3 and expert.status[0]["mass_scale"] == 0.5
    assert expert.optimizer_for(0.5).mass_scale == 0.5 and expert.optimizer_for(1.0) is expert.optimizer
    act = expert.act([info])
    np.testing.assert_allclose(act["manipulator"][0] * 2.0, plan[3, :6])  # the plan's step 3, in units of VMAX
    # an arm at half speed: the plan's (realised) rates within half the limit, the commands sent twice them
    expert.plan_from(0, info, 3, 0.5, arm_speed=0.5)
    plan = expert.plans[0]
    assert np.abs(plan[3:, :6]).max() <= 1.0 + 1e-9 and expert.status[0]["arm_speed"] == 0.5
    np.testing.assert_allclose(expert.act([info])["manipulator"][0] * 2.0 * 0.5, plan[3, :6])
    with pytest.raises(ValueError, match="mass_scale"):
        expert.optimizer_for(0.0)
    with pytest.raises(ValueError, match="arm_speed must be a number in"):
        expert.optimizer.solve(np.zeros(13), np.zeros(3), np.zeros(3), np.eye(3), 9, arm_speed=0.0)
