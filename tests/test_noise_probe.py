"""``python -m sb3_dacmp.analysis.noise``: the deterministic row is the deterministic evaluation,
a sampling agent changes the episodes, and the model's σ is left as it was."""

import numpy as np
import pytest
import torch as th

from sb3_dacmp.analysis import noise
from sb3_dacmp.evaluation import evaluate_model, load_model, model_env_kwargs


@pytest.fixture(scope="module")
def reference():
    return load_model("reference")


def test_probe_rows_match_deterministic_and_sampled_evaluations_and_restore_sigma(reference):
    before = {a: reference.policy.policies[a].log_std.detach().clone() for a in reference.agents}
    kw = {**model_env_kwargs(reference), "backend": "momentum"}
    rows = noise.noise_probe(reference, 4, seed=3, n_envs=2, env_kwargs=kw)
    assert list(reference.agents) == ["base", "manipulator"]  # the Dict space's order
    assert [r["noisy"] for r in rows] == [[], ["base"], ["manipulator"], ["base", "manipulator"]]
    det = evaluate_model(reference, 4, seed=3, n_envs=2, env_kwargs=kw)
    for k in noise.METRICS:
        np.testing.assert_allclose(rows[0][k], det[k], rtol=1e-6, atol=1e-9, err_msg=k)
    th.manual_seed(3)
    both = evaluate_model(reference, 4, seed=3, n_envs=2, env_kwargs=kw, deterministic=False)
    for k in noise.METRICS:  # every agent sampling is the plain stochastic evaluation, same noise stream
        assert rows[3][k] == pytest.approx(both[k], rel=1e-9), k
    assert rows[2]["APE"] != rows[0]["APE"]  # the arm's noise moves the flange
    for a in reference.agents:
        assert th.equal(reference.policy.policies[a].log_std, before[a])
    assert "manipulator (" in noise.table(rows) and "none (the deterministic policy)" in noise.table(rows)


def test_probe_refuses_unknown_agents_by_name(reference):
    with pytest.raises(ValueError, match=r"names agents \['arm'\]"):
        noise.noise_probe(reference, 2, seed=0, n_envs=1, subsets=[["arm"]])
