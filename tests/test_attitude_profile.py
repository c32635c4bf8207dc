"""``python -m sb3_dacmp.analysis.attitude_profile``: the recorded per-step errors are the ones the
env's episode metrics are computed from, and the per-class summary reads them right."""

import numpy as np
import pytest

from sb3_dacmp.analysis import attitude_profile as ap
from sb3_dacmp.analysis.failures import failure_class
from sb3_dacmp.evaluation import load_model, model_env_kwargs


def test_profiles_give_back_the_envs_episode_metrics():
    model = load_model("reference")
    kw = {k: v for k, v in model_env_kwargs(model).items() if k != "backend"}
    prof = ap.attitude_profiles(model, 5, seed=3, n_envs=2, env_kwargs=kw)
    assert prof["e_att"].shape == (5, 50) and len(prof["records"]) == 5 and prof["control_dt"] == 0.1
    for key, name in (("e_att", "abae"), ("e_pos", "ape"), ("e_ori", "aoe")):
        np.testing.assert_allclose(prof[key][:, -10:].mean(axis=1), [r[name] for r in prof["records"]], rtol=1e-9, err_msg=key)
    held = (prof["e_pos"][:, -10:] <= 0.05) & (prof["e_ori"][:, -10:] <= 0.1) & (prof["e_att"][:, -10:] <= 0.05)
    assert held.all(axis=1).tolist() == [bool(r["success"]) for r in prof["records"]]
    assert len({tuple(np.round(a, 6)) for a in prof["e_att"]}) == 5  # five different episodes, not one repeated
    assert prof["effort"].shape == (5, 50) and np.abs(prof["effort"]).max() > 0.1  # the bus torque acted
    rows = ap.summary(prof, eps_att=0.05)
    assert all(set(r["effort"]) == set(ap.EFFORT_WINDOWS) for r in rows) and "effort, steps 1–15" in ap.table(rows)


def test_summary_of_hand_made_profiles():
    steps = 12
    att = np.zeros((3, steps))
    att[0, :] = 0.01; att[0, 2] = 0.06                     # success that crossed 0.05 at step 3
    att[1, :] = 0.07; att[1, 4] = 0.09                      # attitude alone, peak at step 5
    att[2, :] = 0.02                                        # success, never crossed
    recs = [{"success": 1.0, "ape": 0.01, "aoe": 0.01, "abae": 0.01},
            {"success": 0.0, "ape": 0.01, "aoe": 0.01, "abae": 0.07},
            {"success": 1.0, "ape": 0.01, "aoe": 0.01, "abae": 0.02}]
    assert [failure_class(r) for r in recs] == ["success", "att", "success"]
    rows = ap.summary({"e_att": att, "records": recs}, eps_att=0.05, steps=(3, 12))
    assert [(r["class"], r["episodes"]) for r in rows] == [("success", 2), ("att", 1)]
    s, a = rows
    assert s["at_step"] == pytest.approx({3: 0.04, 12: 0.015})
    assert s["peak"] == pytest.approx(0.04) and s["peak_step"] == pytest.approx((3 + 1) / 2) and s["crossed"] == 0.5
    assert a["peak"] == pytest.approx(0.09) and a["peak_step"] == 5 and a["crossed"] == 1.0
    assert "| att | 1 |" in ap.table(rows)
    margin = np.full(steps, 0.03)  # over 0.08: only the attitude failure's peak step
    m_rows = ap.summary({"e_att": att, "records": recs}, eps_att=0.05, steps=(3, 12), margin=margin)
    assert m_rows[0]["unrecoverable_episodes"] == 0.0 and m_rows[1]["unrecoverable_episodes"] == 1.0
    assert m_rows[1]["unrecoverable_steps"] == pytest.approx(1 / steps)
    assert "unrecoverable: episodes" in ap.table(m_rows)


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="steps must lie in 1..4"):
        ap.summary({"e_att": np.zeros((1, 4)), "records": [{"success": 1.0}]}, 0.05, steps=(5,))
    with pytest.raises(ValueError, match="episodes and n_envs must be >= 1"):
        ap.attitude_profiles(None, 0, seed=0)


def test_torque_effort_of_hand_made_torques():
    from scipy.spatial.transform import Rotation

    limit, u = 0.1, np.array([1.0, -2.0, 0.0])
    eye = np.tile(np.eye(3), (3, 1, 1))
    best = -limit * np.sign(u)  # the box corner against the error: (-0.1, +0.1, 0)
    torque = np.stack([best, -best, np.zeros(3)])
    np.testing.assert_allclose(ap.torque_effort(torque, eye, 0.07 * u / np.linalg.norm(u), limit), [1.0, -1.0, 0.0])
    # in a bus frame turned by 90 degrees about z the same torque no longer pushes against the error
    # the most; the corner of that frame does
    rot = np.tile(Rotation.from_euler("z", 90, degrees=True).as_matrix(), (2, 1, 1))
    d = rot[0].T @ u
    got = ap.torque_effort(np.stack([best, -limit * np.sign(d)]), rot, u, limit)
    assert got[0] < 0.5 and got[1] == pytest.approx(1.0)
    np.testing.assert_array_equal(ap.torque_effort(torque, eye, np.zeros(3), limit), 0.0)
