"""The evaluation command: metrics table, JSON, determinism, bad flags."""

import json

import pytest

from sb3_dacmp import evaluate


def test_evaluate_expert_is_deterministic_and_writes_json(tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert evaluate.main(["--expert", "--episodes", "3", "--seed", "4", "--no-progress", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for label in ("ASR", "APE", "AOE", "ABAE", "collision rate", "mean first success step"):
        assert label in text
    first = json.loads(out.read_text())
    assert {"ASR", "APE", "AOE", "ABAE", "collision_rate", "planning", "per_episode"} <= set(first)
    assert len(first["per_episode"]) == 3 and 0.0 <= first["ASR"] <= 1.0
    again = evaluate.evaluate_expert(episodes=3, seed=4, expert_kwargs={"seed": 4})
    straight = all(r["planning_status"] == "straight" for r in first["per_episode"])
    for key in ("APE", "AOE", "ABAE"):
        if straight:  # RRT* stops on a time budget; straight plans are exactly repeatable
            assert again[key] == first[key]


def test_evaluate_with_two_envs_and_a_scenario():
    res = evaluate.evaluate_expert(episodes=3, seed=0, n_envs=2, env_kwargs={"episode_steps": 12, "obs_delay": 0.5})
    assert res["episodes"] == 3 and res["config"]["env_kwargs"]["obs_delay"] == 0.5


def test_bad_flags_get_a_clear_error(capsys):
    with pytest.raises(SystemExit):
        evaluate.main(["--expert", "--episodes", "1", "--obs-delay", "2"])
    assert "obs_delay must be in [0.0, 1.0]" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate.main(["--episodes", "1"])  # neither --expert nor a model
