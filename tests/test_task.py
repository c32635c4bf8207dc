"""Reward and metric formulas against hand-computed values (paper, section 3.2.3 and 4.1)."""

import numpy as np
import pytest

from envs.space_manipulator import task
from envs.space_manipulator.kinematics import axis_angle_to_matrix


def test_manipulator_reward_terms_by_hand():
    # e_pos 0.03 m, e_ori 0.05 rad, previous e_ori 0.08, one joint changed by 2.5 rad/s.
    qdot = np.array([2.0, 0, 0, 0, 0, 0])
    prev = np.array([-0.5, 0, 0, 0, 0, 0])
    terms = task.manipulator_reward_terms(0.03, 0.05, 0.08, qdot, prev)
    assert terms["pose"] == pytest.approx(-(0.5 * 0.03 + 0.125 * 0.05))
    assert terms["smooth"] == pytest.approx(-0.1 * (2.5 - 2.0))
    assert terms["align"] == pytest.approx(0.15 * 0.03)
    assert terms["done"] == pytest.approx(0.1 * ((0.05 - 0.03) / 0.05 + (0.1 - 0.05) / 0.1))


def test_alignment_rewards_only_a_decrease_of_the_orientation_error():
    grow = task.manipulator_reward_terms(0.2, 0.5, 0.3, np.zeros(6), np.zeros(6))
    assert grow["align"] == 0.0
    assert grow["done"] == 0.0


def test_manipulator_reward_is_a_pure_function_of_poses_and_history():
    target_rot = axis_angle_to_matrix(np.array([0.0, 0.0, 0.04]))
    r, terms = task.compute_manipulator_reward(
        np.zeros(3), np.eye(3), np.array([0.0, 0.03, 0.04]), target_rot, 0.09, np.zeros(6), np.zeros(6)
    )
    assert terms["pose"] == pytest.approx(-(0.5 * 0.05 + 0.125 * 0.04))
    assert terms["align"] == pytest.approx(0.15 * 0.05)
    assert r == pytest.approx(sum(terms.values()))
    # batched, as relabelling uses it
    rb, _ = task.compute_manipulator_reward(
        np.zeros((4, 3)), np.tile(np.eye(3), (4, 1, 1)), np.tile([0.0, 0.03, 0.04], (4, 1)),
        np.tile(target_rot, (4, 1, 1)), np.full(4, 0.09), np.zeros((4, 6)), np.zeros((4, 6)),
    )
    np.testing.assert_allclose(rb, r)


def test_base_reward_terms_by_hand():
    terms = task.base_reward_terms(0.02, 0.03, np.array([0.01, -0.01, 0.005]), np.array([0.02, -0.01, 0.0]))
    assert terms["attitude"] == pytest.approx(-2.5 * 0.02)
    assert terms["variation"] == pytest.approx(2.5 * ((0.03 - 0.02) + (0.03 - 0.025)))
    assert terms["done"] == pytest.approx(0.2 * (0.05 - 0.02) / 0.05)
    assert task.base_reward_terms(0.06, 0.06, np.zeros(3), np.zeros(3))["done"] == 0.0


def test_success_needs_ten_consecutive_steps_at_the_end():
    good = dict(e_pos=0.01, e_ori=0.05, e_att=0.01)
    n = 50
    e_pos, e_ori, e_att = np.full(n, 0.2), np.full(n, 0.5), np.full(n, 0.01)
    e_pos[-9:], e_ori[-9:] = good["e_pos"], good["e_ori"]  # only nine steps
    assert task.episode_metrics(e_pos, e_ori, e_att)["success"] == 0.0
    e_pos[-10:], e_ori[-10:] = good["e_pos"], good["e_ori"]
    m = task.episode_metrics(e_pos, e_ori, e_att)
    assert m["success"] == 1.0 and m["first_success_step"] == 50.0
    # a break inside the window spoils it; each threshold counts
    e_att2 = e_att.copy()
    e_att2[-5] = 0.051
    assert task.episode_metrics(e_pos, e_ori, e_att2)["success"] == 0.0


def test_metrics_average_the_final_ten_steps():
    e = np.arange(50, dtype=float)
    m = task.episode_metrics(e, 2 * e, 3 * e, collisions=[False] * 49 + [True])
    assert m["ape"] == pytest.approx(np.mean(np.arange(40, 50)))
    assert m["aoe"] == pytest.approx(2 * np.mean(np.arange(40, 50)))
    assert m["abae"] == pytest.approx(3 * np.mean(np.arange(40, 50)))
    assert m["collision"] == 1.0 and np.isnan(m["first_success_step"])
    agg = task.aggregate_metrics([m, dict(m, success=1.0, first_success_step=20.0)])
    assert agg["ASR"] == 0.5 and agg["mean_first_success_step"] == 20.0 and agg["collision_rate"] == 1.0


def test_metrics_reject_ragged_input():
    with pytest.raises(ValueError, match="equal length"):
        task.episode_metrics([0.1], [0.1, 0.2], [0.1])


def test_targets_lie_in_the_hollow_upper_hemisphere():
    rng = np.random.default_rng(0)
    center = np.array([0.0, -0.4, 0.6])
    pts = np.array([task.sample_target(rng, center)[0] for _ in range(2000)]) - center
    r = np.linalg.norm(pts, axis=1)
    assert r.min() >= 0.25 and r.max() <= 0.65 and pts[:, 2].min() >= 0
    # volume-uniform: the median radius solves r^3 = (0.25^3 + 0.65^3) / 2
    assert np.median(r) == pytest.approx(np.cbrt((0.25**3 + 0.65**3) / 2), abs=0.01)
