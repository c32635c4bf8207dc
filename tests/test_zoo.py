"""The rl-zoo3 entry point, the zoo config and the replay command."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from sb3_dacmp import DualPPO
from sb3_dacmp.evaluate import find_zoo_model
from sb3_dacmp.enjoy import main as enjoy_main

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["dualppo.yml", "dualppo_paper.yml"])
def test_zoo_configs_hold_the_paper_hyperparameters(name):
    cfg = yaml.safe_load((ROOT / "zoo_configs" / name).read_text())["SpaceManipulator-v0"]
    assert cfg["n_envs"] * cfg["n_steps"] == 80_000  # C
    assert cfg["batch_size"] == 8000 and cfg["n_epochs"] * cfg["n_envs"] * cfg["n_steps"] // cfg["batch_size"] == 90
    assert (cfg["gamma"], cfg["gae_lambda"], cfg["clip_range"]) == (0.96, 0.95, 0.1)
    assert (cfg["learning_rate"], cfg["critic_learning_rate"]) == (2e-4, 1e-4)


def test_the_paper_config_has_the_papers_budget_guidance_and_relabelling():
    cfg = yaml.safe_load((ROOT / "zoo_configs" / "dualppo_paper.yml").read_text())["SpaceManipulator-v0"]
    assert cfg["n_timesteps"] == 2.4e5 * 50 and cfg["guidance"] == "tesg" and cfg["k_g"] == 15 and cfg["her_updates"] == 70


def test_default_zoo_config_departs_from_the_paper_in_the_residual_prior_and_the_coordination_options():
    default, paper = (yaml.safe_load((ROOT / "zoo_configs" / n).read_text())["SpaceManipulator-v0"]
                      for n in ("dualppo.yml", "dualppo_paper.yml"))
    assert default.pop("env_kwargs") == {**paper.pop("env_kwargs"), "observation": ["goal_joints", "bus", "forecast"],
                                         "goal_choice": "attitude:0.06",
                                         "reward_config": {"k_arm_attitude": 0.5, "k_collision": 0.5, "k_team": 0.2, "k_forecast": 20.0}}
    assert default.pop("residual") == {"class": "sb3_dacmp.experts.descent_prior", "kwargs": {"bend": 1.0, "clearance": 0.015}}
    assert (default.pop("guidance"), default.pop("her_updates"), default.pop("n_timesteps")) == ("none", 0, 50 * 80_000)
    assert default.pop("sigma_schedule") == {a: {"start": 0.1, "end": 0.03, "updates": 50} for a in ("manipulator", "base")}
    for key in ("guidance", "her_updates", "n_timesteps", "k_g", "expert"):
        paper.pop(key)
    assert (default.pop("policy_kwargs"), paper.pop("policy_kwargs")) == ("dict(central_critic=True)", "dict()")
    assert default.pop("train_precision") == "auto" and paper.pop("train_precision", "auto") == "auto"  # DualPPO's default
    assert default == paper


def test_zoo_train_entry_point_trains_and_saves(tmp_path):
    cmd = [
        sys.executable, "-m", "sb3_dacmp.zoo", "--algo", "dualppo", "--env", "SpaceManipulator-v0",
        "-conf", str(ROOT / "zoo_configs" / "dualppo.yml"), "-n", "400", "--seed", "3", "--eval-freq", "-1",
        "-f", str(tmp_path / "logs"), "-tb", str(tmp_path / "tb"),
        "-params", "n_envs:4", "n_steps:50", "batch_size:100", "n_epochs:1",
        "policy_kwargs:\"dict(net_arch=[16], central_critic=True)\"",
    ]
    out = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    path = find_zoo_model(tmp_path / "logs", "dualppo", "SpaceManipulator-v0")
    model = DualPPO.load(path)
    assert model.num_timesteps == 400 and model.n_updates_done == 2 and model.guidance_mode == "none"
    assert model.n_envs == 4 and model.n_steps == 50
    assert model.observation_space["manipulator"].shape == (57,)  # the config's goal, bus and forecast observations reached the env
    assert model.policy.central_agents == ("base", "manipulator")
    assert model.residual_config["class"] == "sb3_dacmp.experts.descent_prior"  # the prior, saved with the model
    # so evaluate --folder walks to the same goals with the same observation
    assert model.env_options == {"goal_choice": "attitude:0.06", "observation": ["goal_joints", "bus", "forecast"]}
    assert list((tmp_path / "tb").rglob("events.out.tfevents*"))

    gif = tmp_path / "replay.gif"
    assert enjoy_main(["--folder", str(tmp_path / "logs"), "--gif", str(gif), "--steps", "5"]) == 0
    assert gif.stat().st_size > 0


def test_find_zoo_model_explains_what_is_missing(tmp_path):
    with pytest.raises(ValueError, match="no experiment of dualppo"):
        find_zoo_model(tmp_path, "dualppo", "SpaceManipulator-v0")
    (tmp_path / "dualppo" / "SpaceManipulator-v0_2").mkdir(parents=True)
    with pytest.raises(ValueError, match="does not exist"):
        find_zoo_model(tmp_path, "dualppo", "SpaceManipulator-v0")
    with pytest.raises(ValueError, match="no experiment 5"):
        find_zoo_model(tmp_path, "dualppo", "SpaceManipulator-v0", exp_id=5)


def test_zoo_trains_a_baseline_and_tunes_dualppo_with_optuna(tmp_path):
    """`--algo rtpc` trains through the zoo on its view (and evaluates), and `-optimize` runs two
    tiny Optuna trials of DualPPO into a shared storage with the package's sampler."""
    import optuna

    base = [sys.executable, "-m", "sb3_dacmp.zoo", "--env", "SpaceManipulator-v0", "-f", str(tmp_path / "logs"),
            "--eval-freq", "-1", "-n", "400"]
    small = ["n_envs:4", "n_steps:50", "batch_size:100", "callback:None"]
    subprocess.run(base + ["--algo", "rtpc", "-conf", str(ROOT / "zoo_configs/rtpc.yml"), "-params", *small, "gradient_steps:2"],
                   check=True, cwd=ROOT, capture_output=True)
    model = DualPPO.load(find_zoo_model(tmp_path / "logs", "rtpc", "SpaceManipulator-v0"))
    assert model.agents == ("manipulator",) and model.view_spec["layout"] == "arm" and model.gradient_steps == 2
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    subprocess.run(base + ["--algo", "dualppo", "-conf", str(ROOT / "zoo_configs/dualppo_cc.yml"), "-optimize", "--n-trials", "2",
                           "--n-evaluations", "1", "--eval-episodes", "2", "--storage", storage, "--study-name", "t",
                           "--n-jobs", "1", "-params", *small],
                   check=True, cwd=ROOT, capture_output=True)
    study = optuna.load_study(study_name="t", storage=storage)
    assert len(study.trials) == 2 and {"learning_rate", "critic_learning_rate", "log_std_init", "k_g"} <= set(study.trials[0].params)
