"""The compiled twins of the forecast-descent rule and the clearance projection
(``sb3_dacmp.kernels``) against their NumPy references."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, collision
from envs.space_manipulator.kinematics import axis_angle_to_matrix
from sb3_dacmp.experts.descent import descent_step, descent_prior
from sb3_dacmp.shield import VMAX, project_clearance, rate_box


def _rows(n, seed, spread=2.0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(-2.5, 2.5, (n, 6))
    goal = q + rng.uniform(-spread, spread, (n, 6))
    rot = axis_angle_to_matrix(rng.normal(0.0, 0.05, (n, 3)))
    left = rng.integers(1, 31, n)
    return q, goal, rot, left


@pytest.mark.parametrize("bend, clearance", [(0.0, 0.0), (0.4, 0.0), (1.0, 0.015), (2.0, 0.05)])
def test_the_compiled_descent_step_is_the_numpy_rule_to_round_off(bend, clearance):
    q, goal, rot, left = _rows(300, seed=int(10 * bend + 100 * clearance))
    ref = descent_step(q, goal, rot, left, bend, clearance, engine="numpy")
    fast = descent_step(q, goal, rot, left, bend, clearance, engine="numba")
    straight = q + (goal - q) / np.maximum(left, 1)[:, None]
    if bend > 0:
        assert (np.abs(ref - straight).max(1) > 1e-6).sum() > 60  # the comparison covers real bends
    # round-off, amplified by the slope's finite difference (1e-3 rad), never a different candidate
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-8)


def test_descent_step_refuses_an_unknown_engine():
    q, goal, rot, left = _rows(2, seed=0)
    with pytest.raises(ValueError, match="engine"):
        descent_step(q, goal, rot, left, 1.0, engine="cuda")


def test_the_compiled_projection_is_the_numpy_one_pair_by_pair():
    from sb3_dacmp import kernels as compiled

    rng = np.random.default_rng(7)
    acted_any = 0
    for _ in range(200):
        q = rng.uniform(-2.5, 2.5, 6)
        clear, grad = collision.clearance_jacobians(q[None])
        clear, grad = clear[0], grad[0]
        qdot = rng.uniform(-VMAX, VMAX, 6)
        for box in (None, rate_box(q)):
            ref, acted = project_clearance(clear, grad, qdot.copy(), 0.01, 0.3, box=box)
            got = qdot.copy()
            lo, hi = (np.zeros(6), np.zeros(6)) if box is None else box
            acted_c = compiled.project_clearance(clear, np.ascontiguousarray(grad), len(clear), got, 0.01, 0.3, 0.1, 10,
                                                 box is not None, lo, hi)
            assert acted_c == acted
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
            acted_any += acted
    assert acted_any > 50


def test_the_descent_prior_on_both_engines_drives_the_same_episode():
    """Closed loop over a whole episode (bends, the servo, the clearance filter): the compiled
    rule's actions stay within round-off of the NumPy rule's."""
    import sb3_dacmp.experts.descent as descent

    def episode(engine):
        env = SpaceManipulatorEnv(backend="momentum", goal_choice="attitude:0.06")
        prior = descent_prior(1, bend=1.0, clearance=0.015)
        original = descent.descent_step
        descent.descent_step = lambda *a, **k: original(*a, **k, engine=engine)
        try:
            _, info = env.reset(seed=3)
            prior.reset(0, info)
            acts = []
            for _ in range(60):
                a = {k: v[0] for k, v in prior.act([info]).items()}
                acts.append(np.concatenate([a["manipulator"], a["base"]]))
                _, _, term, trunc, info = env.step(a)
                if term or trunc:
                    break
        finally:
            descent.descent_step = original
            env.close()
        return np.array(acts)

    ref, fast = episode("numpy"), episode("numba")
    assert len(ref) == len(fast) >= 30
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-6)


def test_a_lighter_bus_in_the_forecast_changes_the_bends_and_bad_masses_are_refused():
    from sb3_dacmp.experts.descent import ForecastDescentArmExpert

    q, goal, rot, left = _rows(200, seed=9)
    nominal = descent_step(q, goal, rot, left, 1.0, 0.0)
    light = descent_step(q, goal, rot, left, 1.0, 0.0, mass_scale=0.5)
    assert (np.abs(light - nominal).max(1) > 1e-6).sum() > 20  # the forecast, hence the chosen bend, differs
    with pytest.raises(ValueError, match="needs engine='numba'"):
        descent_step(q, goal, rot, left, 1.0, engine="numpy", mass_scale=0.5)
    for bad in (0.0, -1.0, float("inf"), True):
        with pytest.raises(ValueError, match="mass_scale"):
            ForecastDescentArmExpert(1, mass_scale=bad)
    assert ForecastDescentArmExpert(1, mass_scale=0.5).to_config()["kwargs"]["mass_scale"] == 0.5
