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


def test_sigma_sweep_rows_are_the_probe_at_that_sigma_and_restore_it(reference):
    """A sweep row at σ = v is the probe's arm-only row for a model whose arm σ is v everywhere;
    a vanishing σ is the deterministic evaluation; the learned σ comes back."""
    kw = {**model_env_kwargs(reference), "backend": "momentum"}
    pol = reference.policy.policies
    before = {a: pol[a].log_std.detach().clone() for a in reference.agents}
    rows = noise.sigma_sweep(reference, "manipulator", [1e-13, 0.08], 4, seed=3, n_envs=2, env_kwargs=kw)
    for a in reference.agents:
        assert th.equal(pol[a].log_std, before[a])
    assert [r["sigma"] for r in rows] == [{"manipulator": 1e-13}, {"manipulator": 0.08}]
    det = evaluate_model(reference, 4, seed=3, n_envs=2, env_kwargs=kw)
    for k in noise.METRICS:
        np.testing.assert_allclose(rows[0][k], det[k], rtol=1e-6, atol=1e-9, err_msg=k)
    try:
        pol["manipulator"].log_std.data.fill_(float(np.log(0.08)))
        probe = noise.noise_probe(reference, 4, seed=3, n_envs=2, env_kwargs=kw, subsets=[["manipulator"]])
    finally:
        pol["manipulator"].log_std.data.copy_(before["manipulator"])
    for k in noise.METRICS:
        assert rows[1][k] == pytest.approx(probe[0][k], rel=1e-9), k
    assert rows[1]["AOE"] != rows[0]["AOE"]
    assert "manipulator (0.080)" in noise.table(rows)


@pytest.mark.parametrize("agent, values, match", [("arm", [0.1], r"names agent 'arm'"),
                                                   ("manipulator", [0.0], "positive finite"),
                                                   ("manipulator", [], "positive finite")])
def test_sigma_sweep_refuses_bad_arguments_by_name(reference, agent, values, match):
    with pytest.raises(ValueError, match=match):
        noise.sigma_sweep(reference, agent, values, 2, seed=0, n_envs=1)


def test_sigma_flag_refuses_a_malformed_value(capsys):
    with pytest.raises(SystemExit):
        noise.main(["--model", "reference", "--sigma", "manipulator:0.1"])
    assert "--sigma must be AGENT=V1,V2" in capsys.readouterr().err
