"""The training command (``python -m sb3_dacmp.train``): its fine-tuning options, argument checks,
run configuration and resume."""

import json
import math

import numpy as np
import pytest
import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO, train


def spy_env_kwargs(monkeypatch) -> dict:
    """The keywords the training command builds its env with, filled in as it runs."""
    seen = {}
    real = train.SpaceManipulatorVecEnv

    def spy(*a, **kw):
        seen.update(kw)
        return real(*a, **kw)

    monkeypatch.setattr(train, "SpaceManipulatorVecEnv", spy)
    return seen


def _quick_run(name: str) -> list:
    """The training command's options for a tiny run from scratch named ``name`` (no guidance,
    relabelling or evaluation)."""
    return ["--name", name, "--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--guidance", "none",
            "--her-updates", "0", "--eval-episodes", "0", "--eval-every", "0"]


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
    train.reset_sigma(model, 0.05)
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
        train.reset_sigma(_trained_once(), bad)


def test_train_cli_refuses_reset_sigma_without_a_model_to_fine_tune(capsys):
    with pytest.raises(SystemExit):
        train.main(["--name", "x", "--reset-sigma", "0.05"])
    assert "--from-model" in capsys.readouterr().err


@pytest.mark.parametrize("argv, match", [
    (["--sigma-schedule", "1,0.05"], "START,END,UPDATES"),
    (["--sigma-schedule", "1,0.05,x"], "START,END,UPDATES"),
    (["--sigma-schedule", "1,0.05,150", "--log-std-init", "-1"], "drop --log-std-init"),
    (["--sigma-schedule", "base=1,0.05,150", "1,0.05,150"], "AGENT=START,END,UPDATES each"),
    (["--sigma-schedule", "base=1,0.05,150", "base=1,0.1,150"], "names 'base' twice"),
    (["--sigma-schedule", "base=1,0.05"], "START,END,UPDATES"),
    (["--sigma-schedule", "1,0.05,150", "--from-model", "m.zip"], "--sigma-schedule applies to a run from scratch"),
    (["--reward-scaling", "--from-model", "m.zip"], "--reward-scaling applies to a run from scratch"),
    (["--squash-mean", "--from-model", "m.zip"], "--squash-mean applies to a run from scratch"),
    (["--k-g", "30", "--from-model", "m.zip"], "--k-g applies to a run from scratch"),
    (["--log-std-init", "-1", "--from-model", "m.zip"], "--log-std-init applies to a run from scratch"),
    (["--grad-clip", "separate", "--from-model", "m.zip"], "--grad-clip applies to a run from scratch"),
    (["--k-g", "30", "--guidance", "none"], "--k-g applies to a guided run"),
    (["--k-g", "0"], "--k-g must be >= 1"),
])
def test_train_cli_refuses_bad_sigma_schedules_and_fine_tuning_options(argv, match, capsys):
    with pytest.raises(SystemExit):
        train.main(["--name", "x", *argv])
    assert match in capsys.readouterr().err


def test_sigma_schedule_values_parse_to_one_schedule_or_one_per_agent():
    assert train.parse_sigma_schedule(["1,0.05,150"]) == {"start": 1.0, "end": 0.05, "updates": 150}
    assert train.parse_sigma_schedule("1,0.05,150") == {"start": 1.0, "end": 0.05, "updates": 150}  # an older run config's string
    assert train.parse_sigma_schedule(["base=1,0.05,150", "manipulator=0.5,0.1,100"]) == {
        "base": {"start": 1.0, "end": 0.05, "updates": 150}, "manipulator": {"start": 0.5, "end": 0.1, "updates": 100}}


def test_fine_tuning_with_shield_turns_the_shield_on_for_the_loaded_model(tmp_path, monkeypatch):
    # whole 50-step episodes per update: the training command checkpoints after updates that end episodes
    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=50, batch_size=50, n_epochs=1, guidance="none",
                    her_updates=0, seed=0, policy_kwargs={"net_arch": [8]})
    model.learn(100)
    assert model.shield is None
    model.save(tmp_path / "m.zip")
    monkeypatch.chdir(tmp_path)  # runs/<name>/ (and the results in it) stay out of the repository
    train.main(["--name", "ft", "--from-model", str(tmp_path / "m.zip"), "--iterations", str(model.n_updates_done + 1),
                   "--n-envs", "2", "--eval-episodes", "0", "--eval-every", "0", "--shield"])
    tuned = DualPPO.load(tmp_path / "runs" / "ft" / "model.zip", device="cpu")
    assert tuned.n_updates_done == model.n_updates_done + 1
    assert tuned.shield is not None
    import csv
    rows = list(csv.DictReader((tmp_path / "runs" / "ft" / "ft_curve.csv").open()))
    assert rows[-1]["shield_fraction"] != ""  # the fine-tuning rollout ran through the shield


def test_log_std_init_per_agent_sets_each_agents_initial_sigma(capsys):
    kw = train._sigma_policy_kwargs(train._log_std_init("manipulator=-1"))
    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, guidance="none", her_updates=0,
                    policy_kwargs={**kw, "net_arch": [8]})
    sigma = {a: p.log_std.exp().detach().numpy() for a, p in model.policy.policies.items()}
    np.testing.assert_allclose(sigma["manipulator"], np.exp(-1.0), rtol=1e-6)
    np.testing.assert_allclose(sigma["base"], 1.0)  # not named: SB3's 0
    assert train._sigma_policy_kwargs(train._log_std_init("-0.5")) == {"log_std_init": -0.5}
    for bad in ("arm=-1", "manipulator=x", "manipulator=-1,manipulator=0", "nan"):
        with pytest.raises(SystemExit):
            train.main(["--name", "x", "--log-std-init", bad])
        assert "--log-std-init" in capsys.readouterr().err


def test_resume_takes_the_runs_own_env_options_and_refuses_contradicting_ones(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # runs/<name>/ (and the results in it) stay out of the repository
    common = ["--name", "r", "--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--guidance", "none",
              "--her-updates", "0", "--eval-episodes", "0", "--eval-every", "0"]
    train.main(common + ["--iterations", "1", "--goal-joints", "--coupling-obs", "--bus-obs", "--forecast-obs", "--forecast-grad-obs",
                         "--k-arm-attitude", "0.5"])
    saved = json.loads((tmp_path / "runs" / "r" / train.RUN_CONFIG).read_text())
    assert saved["goal_joints"] is True and saved["k_arm_attitude"] == 0.5 and saved["guidance"] == "none"
    assert saved["coupling_obs"] is True and saved["forecast_obs"] is True and saved["forecast_grad_obs"] is True
    # a contradicting option is refused before anything trains
    with pytest.raises(SystemExit):
        train.main(["--name", "r", "--n-envs", "2", "--resume", "--iterations", "2", "--k-arm-attitude", "1"])
    err = capsys.readouterr().err
    assert "--k-arm-attitude" in err and "0.5" in err
    assert DualPPO.load(tmp_path / "runs" / "r" / "model.zip", device="cpu").n_updates_done == 1
    # --resume alone continues the run as it was started: the 75-D observation (without it SB3's
    # space check refuses the checkpoint) and the reward term
    seen = spy_env_kwargs(monkeypatch)
    train.main(["--name", "r", "--n-envs", "2", "--resume", "--iterations", "2", "--eval-episodes", "0", "--eval-every", "0"])
    assert seen["observation"] == ["goal_joints", "bus", "coupling", "forecast", "forecast_gradient"]
    assert seen["reward_config"]["k_arm_attitude"] == 0.5
    resumed = DualPPO.load(tmp_path / "runs" / "r" / "model.zip", device="cpu")
    assert resumed.n_updates_done == 2 and resumed.observation_space["manipulator"].shape == (47 + 7 + 18 + 3 + 6,)




def test_residual_option_trains_on_its_prior_and_refuses_guidance_or_relabelling(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    common = ["--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--eval-episodes", "0", "--eval-every", "0", "--iterations", "1"]
    with pytest.raises(SystemExit):  # TESG on (the default) would replace the prior's sum by an expert's action
        train.main(["--name", "bad", "--residual", "descent-clear", "--her-updates", "0", *common])
    assert "--residual descent-clear needs --guidance none and --her-updates 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.main(["--name", "bad", "--residual", "descent", "--guidance", "none", *common])
    assert "--her-updates 70" in capsys.readouterr().err
    seen = []
    real = train.curve_evaluation
    monkeypatch.setattr(train, "curve_evaluation", lambda m, n, env_kwargs=None: seen.append(env_kwargs) or real(m, n, env_kwargs=env_kwargs))
    train.main(["--name", "r", "--residual", "descent-clear", "--guidance", "none", "--her-updates", "0", "--goal-joints",
                "--goal-choice", "attitude", *common[:-4], "--eval-every", "1", "--curve-episodes", "4", "--iterations", "1"])
    assert seen == [{"backend": "momentum", "goal_choice": "attitude"}]  # the periodic evaluation walks to the run's goals
    model = DualPPO.load(tmp_path / "runs" / "r" / "model.zip", device="cpu")
    assert model.residual_config == {"class": "sb3_dacmp.experts.descent_prior", "kwargs": {"bend": 1.0, "clearance": 0.015}}
    assert json.loads((tmp_path / "runs" / "r" / train.RUN_CONFIG).read_text())["residual"] == "descent-clear"


def test_central_critic_option_builds_central_critics_and_refuses_unknown_agents(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    common = ["--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--guidance", "none", "--her-updates", "0",
              "--eval-episodes", "0", "--eval-every", "0", "--iterations", "1"]
    with pytest.raises(SystemExit):
        train.main(["--name", "bad", "--central-critic", "arm", *common])
    assert "--central-critic takes 'all' or agents" in capsys.readouterr().err
    train.main(["--name", "c", "--central-critic", "manipulator", *common])
    model = DualPPO.load(tmp_path / "runs" / "c" / "model.zip", device="cpu")
    assert model.policy.central_agents == ("manipulator",)
    assert json.loads((tmp_path / "runs" / "c" / train.RUN_CONFIG).read_text())["central_critic"] == "manipulator"


def test_reward_option_sets_reward_config_keys_and_a_resumed_run_keeps_them(tmp_path, monkeypatch, capsys):
    assert train.parse_reward(["k_ori=0.5", "align_signed=true"]) == {"k_ori": 0.5, "align_signed": True}
    for bad, match in ((["k_ori"], "KEY=VALUE"), (["k_ori=1", "k_ori=2"], "each key once"), (["k_collision=1"], "--k-collision"),
                       (["eps_ori=0.2"], "success thresholds"), (["k_nope=1"], "not a reward_config key"),
                       (["k_ori=x"], "takes a number"), (["align_signed=1"], "true or false")):
        with pytest.raises(ValueError, match=match):
            train.parse_reward(bad)
    monkeypatch.chdir(tmp_path)
    common = _quick_run("w")
    seen = spy_env_kwargs(monkeypatch)
    train.main(common + ["--iterations", "1", "--reward", "k_ori=0.5", "--k-team", "0.2"])
    assert seen["reward_config"]["k_ori"] == 0.5 and seen["reward_config"]["k_team"] == 0.2
    assert json.loads((tmp_path / "runs" / "w" / train.RUN_CONFIG).read_text())["reward"] == ["k_ori=0.5"]
    seen.clear()
    train.main(["--name", "w", "--n-envs", "2", "--resume", "--iterations", "2", "--eval-episodes", "0", "--eval-every", "0"])
    assert seen["reward_config"]["k_ori"] == 0.5
    with pytest.raises(SystemExit):
        train.main(["--name", "w", "--n-envs", "2", "--resume", "--iterations", "3", "--reward", "k_ori=1"])
    assert "--reward" in capsys.readouterr().err


def test_demo_episodes_collect_the_experts_successes_and_a_resumed_run_trains_on_the_same_set(tmp_path, monkeypatch, capsys):
    from sb3_dacmp.dual_ppo.demonstrations import digest, load_demonstrations

    monkeypatch.chdir(tmp_path)
    common = ["--name", "d", "--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--expert", "gjm", "--k-g", "1",
              "--her-updates", "0", "--eval-episodes", "0", "--eval-every", "0"]
    with pytest.raises(SystemExit):
        train.main(common + ["--iterations", "1", "--demo-episodes", "6"])
    assert "go together" in capsys.readouterr().err
    train.main(common + ["--iterations", "1", "--demo-episodes", "6", "--demo-coef", "manipulator=0.5", "--demo-decay", "0.9"])
    run = tmp_path / "runs" / "d"
    demos = load_demonstrations(run / "demonstrations.npz")
    kept = len(demos["actions"]["manipulator"])
    assert kept > 0 and kept % 50 == 0 and kept < 6 * 50  # whole successful episodes only (the GJM prior fails some)
    assert len(demos["observations"]["base"]) == kept  # every agent's observation on the same rows
    saved = json.loads((run / train.RUN_CONFIG).read_text())
    assert saved["demo_episodes"] == 6 and saved["demo_coef"] == "manipulator=0.5" and saved["demo_decay"] == 0.9
    assert saved["demo_expert"] == "gjm" and saved["demo_pool"] is None  # defaults: the run's --expert and --target-pool
    model = DualPPO.load(run / "model.zip", device="cpu")
    assert model.demo_coef == {"manipulator": 0.5} and model._demo_digest == digest(demos)
    train.main(["--name", "d", "--n-envs", "2", "--resume", "--iterations", "2", "--eval-episodes", "0", "--eval-every", "0"])
    resumed = DualPPO.load(run / "model.zip", device="cpu")
    assert resumed.n_updates_done == 2 and resumed._demo_digest == digest(demos)


def test_demo_expert_collects_with_another_expert_than_tesgs_prior(tmp_path, monkeypatch, capsys):
    from sb3_dacmp.experts import base

    monkeypatch.chdir(tmp_path)
    made = []
    real = base.make_expert
    monkeypatch.setattr(base, "make_expert", lambda spec, n_envs=1: made.append(spec["class"] if isinstance(spec, dict) else spec) or real(spec, n_envs))
    common = ["--name", "e", "--n-envs", "2", "--n-steps", "50", "--batch-size", "50", "--k-g", "1", "--her-updates", "0",
              "--eval-episodes", "0", "--eval-every", "0", "--iterations", "1"]
    with pytest.raises(SystemExit):
        train.main(common + ["--demo-expert", "gjm"])
    assert "give --demo-episodes" in capsys.readouterr().err
    train.main(common + ["--demo-episodes", "6", "--demo-coef", "0.5", "--demo-expert", "gjm"])
    assert made[0] == "sb3_dacmp.experts.gjm_prior"  # the set's expert, built before the model
    saved = json.loads((tmp_path / "runs" / "e" / train.RUN_CONFIG).read_text())
    assert saved["expert"] == "rrt" and saved["demo_expert"] == "gjm"
    model = DualPPO.load(tmp_path / "runs" / "e" / "model.zip", device="cpu")
    assert model.expert_config["class"] == "sb3_dacmp.experts.paper_prior"  # TESG's prior stays RRT*+PID


def test_randomize_option_builds_a_randomised_env_and_a_resumed_run_keeps_it(tmp_path, monkeypatch, capsys):
    assert train.parse_randomize(["paper"])["target_spin"] == [0.0, 0.2]
    assert train.parse_randomize(["nominal=0.5", "obs_delay=0,0.3"]) == {"nominal": 0.5, "obs_delay": [0.0, 0.3]}
    for bad, match in ((["obs_delay"], "KEY=LOW,HIGH"), (["obs_delay=0.3"], "two numbers"), (["nominal=0.1,0.2"], "one probability"),
                       (["obs_delay=a,b"], "numbers")):
        with pytest.raises(ValueError, match=match):
            train.parse_randomize(bad)
    monkeypatch.chdir(tmp_path)
    common = _quick_run("dr")
    seen = spy_env_kwargs(monkeypatch)
    train.main(common + ["--iterations", "1", "--randomize", "nominal=0.5", "target_spin=0,0.2"])
    assert seen["randomize"] == {"nominal": 0.5, "target_spin": [0.0, 0.2]}
    assert json.loads((tmp_path / "runs" / "dr" / train.RUN_CONFIG).read_text())["randomize"] == ["nominal=0.5", "target_spin=0,0.2"]
    seen.clear()
    train.main(["--name", "dr", "--n-envs", "2", "--resume", "--iterations", "2", "--eval-episodes", "0", "--eval-every", "0"])
    assert seen["randomize"] == {"nominal": 0.5, "target_spin": [0.0, 0.2]}
    with pytest.raises(SystemExit):  # a bad range is the env's error, named, through the parser
        train.main(common + ["--name", "dr2", "--iterations", "1", "--randomize", "wheel_capacity=1,3"])
    assert "wheel_capacity" in capsys.readouterr().err


def test_fine_tuning_runs_at_the_commands_train_precision_not_the_loaded_models(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    venv = SpaceManipulatorVecEnv(2)
    model = DualPPO("DualAgentPolicy", venv, n_steps=8, batch_size=8, n_epochs=1, guidance="none", her_updates=0, seed=0,
                    train_precision="bf16")
    model.save(tmp_path / "m.zip")
    common = ["--n-envs", "2", "--eval-episodes", "0", "--eval-every", "0", "--from-model", str(tmp_path / "m.zip")]
    train.main(["--name", "ft", "--iterations", "1"] + common)
    assert "train_precision='auto'" in capsys.readouterr().out
    train.main(["--name", "ft32", "--iterations", "1", "--train-precision", "fp32"] + common)
    assert "gradient steps in fp32 (train_precision='fp32')" in capsys.readouterr().out
