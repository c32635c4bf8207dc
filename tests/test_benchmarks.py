"""The learning benchmark's fine-tuning options and the noise diagnostic's argument checks."""

import math

import pytest
import torch as th

from benchmarks import learning, noise_success
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO


def _trained_once():
    venv = SpaceManipulatorVecEnv(2)
    model = DualPPO("DualAgentPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, guidance="none", her_updates=0, seed=0)
    model.learn(16)
    return model


def test_reset_sigma_sets_every_agent_and_drops_only_log_std_optimizer_state():
    model = _trained_once()
    kept = {}
    for agent, policy in model.policy.policies.items():
        assert policy.log_std in policy.optimizer.state  # a step was taken: Adam holds moments for it
        kept[agent] = [p for p in policy.parameters() if p is not policy.log_std and p in policy.optimizer.state]
        assert kept[agent]
    before = {a: [p.detach().clone() for p in pol.mlp_extractor.parameters()] for a, pol in model.policy.policies.items()}
    learning.reset_sigma(model, 0.05)
    for agent, policy in model.policy.policies.items():
        assert th.allclose(policy.log_std.exp(), th.full_like(policy.log_std, 0.05))
        assert policy.log_std not in policy.optimizer.state
        assert all(p in policy.optimizer.state for p in kept[agent])
        for a, b in zip(before[agent], policy.mlp_extractor.parameters()):
            assert th.equal(a, b)
    model.learn(16, reset_num_timesteps=False)  # training goes on from the new value
    for policy in model.policy.policies.values():
        assert abs(float(policy.log_std.exp().mean()) - 0.05) < 0.01


@pytest.mark.parametrize("bad", [0.0, -0.1, math.inf, math.nan])
def test_reset_sigma_refuses_non_positive_or_non_finite(bad):
    with pytest.raises(ValueError, match="sigma must be a finite value > 0"):
        learning.reset_sigma(_trained_once(), bad)


def test_learning_cli_refuses_reset_sigma_without_a_model_to_fine_tune(capsys):
    with pytest.raises(SystemExit):
        learning.main(["--name", "x", "--reset-sigma", "0.05"])
    assert "--from-model" in capsys.readouterr().err


@pytest.mark.parametrize("sigmas", ["0,0.1", "a", "nan"])
def test_noise_diagnostic_refuses_bad_sigmas(sigmas, capsys):
    with pytest.raises(SystemExit):
        noise_success.main(["--sigmas", sigmas])
    assert "--sigmas" in capsys.readouterr().err


@pytest.mark.parametrize("argv, match", [
    (["--sigma-schedule", "1,0.05"], "START,END,UPDATES"),
    (["--sigma-schedule", "1,0.05,x"], "START,END,UPDATES"),
    (["--sigma-schedule", "1,0.05,150", "--log-std-init", "-1"], "drop --log-std-init"),
    (["--sigma-schedule", "1,0.05,150", "--from-model", "m.zip"], "run from scratch"),
    (["--reward-scaling", "--from-model", "m.zip"], "--reward-scaling applies to a run from scratch"),
])
def test_learning_cli_refuses_bad_sigma_schedules_and_fine_tuning_options(argv, match, capsys):
    with pytest.raises(SystemExit):
        learning.main(["--name", "x", *argv])
    assert match in capsys.readouterr().err
