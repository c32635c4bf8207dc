"""The teacher–student distillation command: labels, fitting, rounds, resume, bad flags."""

import json

import numpy as np
import pytest
import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import distill
from sb3_dacmp.evaluation import ModelActor, load_model, model_env_kwargs


def _env(teacher, n=4, steps=10, seed=3):
    venv = SpaceManipulatorVecEnv(n, **model_env_kwargs(teacher, {"backend": "momentum", "episode_steps": steps}))
    venv.seed(seed)
    return venv


def test_the_labels_are_the_teachers_actions_with_its_prior_where_the_teacher_runs():
    teacher = load_model("reference")
    data, metrics = distill.collect(ModelActor(teacher, 4), _env(teacher), episodes=4)
    assert len(metrics) == 4 and all(m["teacher"] for m in metrics)
    assert data["act_manipulator"].shape == (40, 6) and data["obs_base"].shape[0] == 40
    # an independent replay: the same env and seed, the teacher's own actor, step by step
    venv, actor = _env(teacher), ModelActor(teacher, 4)
    obs = venv.reset()
    actor.start(venv)
    for t in range(10):
        acts = actor(obs)
        for a in distill.AGENTS:
            np.testing.assert_array_equal(data[f"obs_{a}"][4 * t:4 * t + 4], obs[a].astype(np.float32))
            np.testing.assert_array_equal(data[f"act_{a}"][4 * t:4 * t + 4], np.stack([x[a] for x in acts]).astype(np.float32))
        obs, _, dones, infos = venv.step({a: np.stack([x[a] for x in acts]) for a in distill.AGENTS})
        actor.observe(venv, dones, infos)
    # the prior is in the labels: they are not the residual policy's corrections alone
    corrections = teacher.policy.predict({a: data[f"obs_{a}"] for a in distill.AGENTS}, deterministic=True)[0]
    assert not np.allclose(np.stack([c["manipulator"] for c in corrections]), data["act_manipulator"], atol=0.05)


def test_fitting_moves_the_students_actor_toward_the_labels_and_leaves_its_critic():
    teacher = load_model("reference")
    venv = _env(teacher)
    data, _ = distill.collect(ModelActor(teacher, 4), venv, episodes=8)
    student = distill.student_for(teacher, venv, seed=0)

    def mse(agent):
        x = student.policy.agent_obs({a: data[f"obs_{a}"] for a in distill.AGENTS})[agent]
        with th.no_grad():
            mean = student.policy.policies[agent].get_distribution(x).distribution.mean
        return float(((mean - th.as_tensor(data[f"act_{agent}"])) ** 2).sum(-1).mean())

    student.policy.update_normalizers({a: data[f"obs_{a}"] for a in distill.AGENTS})
    before = {a: mse(a) for a in distill.AGENTS}
    critic = {k: v.clone() for k, v in student.policy.state_dict().items() if "value_net" in k}
    distill.fit(student, data, epochs=40, batch=32, lr=1e-3, seed=0)
    after = {a: mse(a) for a in distill.AGENTS}
    assert all(after[a] < 0.5 * before[a] for a in distill.AGENTS), (before, after)
    for k, v in critic.items():
        assert th.equal(student.policy.state_dict()[k], v), k


def test_the_student_acts_alone_and_a_run_continues_from_its_last_round(tmp_path, capsys):
    out = tmp_path / "run"
    common = ["--out", str(out), "--episodes", "4", "--round-episodes", "4", "--n-envs", "4", "--epochs", "2",
              "--batch", "16", "--episode-steps", "10"]
    assert distill.main(common + ["--rounds", "0"]) == 0
    first = json.loads((out / "round_0.json").read_text())
    assert first["samples"] == 40 and first["collection_success"] == first["collection_success"]  # a number
    assert distill.main(common + ["--rounds", "1"]) == 0  # round 1 only: round 0 is kept
    assert json.loads((out / "round_0.json").read_text()) == first
    second = json.loads((out / "round_1.json").read_text())
    assert second["samples"] > first["samples"] and second["beta"] == 0.5
    from sb3_dacmp import DualPPO

    student = DualPPO.load(out / "student.zip")
    assert student.residual_config is None and student.guidance_mode == "none"
    obs = SpaceManipulatorVecEnv(1, **model_env_kwargs(student, {"backend": "momentum"})).reset()
    act = student.predict({a: v[0] for a, v in obs.items()}, deterministic=True)[0]  # no prior needed
    assert set(act) == set(distill.AGENTS)


@pytest.mark.parametrize("flag, value, match", [("--beta", "2", "--beta must lie in"), ("--epochs", "0", "--epochs"),
                                                 ("--lr", "0", "--lr")])
def test_bad_flags_are_refused_with_the_flag_named(tmp_path, capsys, flag, value, match):
    with pytest.raises(SystemExit):
        distill.main(["--out", str(tmp_path), flag, value])
    assert match in capsys.readouterr().err
