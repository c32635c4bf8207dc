"""The shipped reference policy: its card is complete, it loads through the command-line name
``reference``, and it replays the first episodes of its committed 1000-episode PyBullet
evaluation exactly (so the README's numbers come from this file)."""

import json
from pathlib import Path

import numpy as np
import pytest

from sb3_dacmp import DualPPO
from sb3_dacmp.evaluate import evaluate_model, load_model
from sb3_dacmp.reference import load_reference, reference_card, reference_model_path, resolve_model_argument

ROOT = Path(__file__).resolve().parents[1]


def test_card_says_how_it_was_trained_and_evaluated():
    card = reference_card()
    assert card["algorithm"] == "DualPPO" and card["updates"] > 0
    assert card["train_command"].startswith("python -m ")
    ev = card["evaluation"]
    assert ev["config"]["episodes"] == 1000 and ev["config"]["env_kwargs"]["backend"] == "pybullet"
    committed = json.loads((ROOT / ev["per_episode_file"]).read_text())
    assert len(committed["per_episode"]) == 1000
    for k, v in ev["results"].items():  # the card's summary is the committed file's
        assert committed[k] == pytest.approx(v, rel=1e-12)
    assert load_reference().n_updates_done == card["updates"]


def test_reference_replays_its_committed_episodes():
    card = reference_card()
    cfg = card["evaluation"]["config"]
    committed = json.loads((ROOT / card["evaluation"]["per_episode_file"]).read_text())["per_episode"]
    model = load_model("reference")
    assert isinstance(model, DualPPO) and resolve_model_argument("reference") == reference_model_path()
    n = cfg["n_envs"]
    head = 2  # the first episodes of every env
    share = cfg["episodes"] // n  # episodes % n == 0 for the committed run
    assert cfg["episodes"] % n == 0
    res = evaluate_model(model, head * n, seed=cfg["seed"], n_envs=n, env_kwargs=cfg["env_kwargs"])
    expected = [committed[i * share + j] for i in range(n) for j in range(head)]
    for got, want in zip(res["per_episode"], expected):
        for key in ("success", "collision", "safe_success", "length"):
            assert got[key] == want[key], key
        for key in ("ape", "aoe", "abae"):
            np.testing.assert_allclose(got[key], want[key], rtol=1e-6, atol=1e-9, err_msg=key)


def test_a_missing_reference_gets_a_clear_error(monkeypatch, tmp_path):
    import sb3_dacmp.reference as ref

    monkeypatch.setattr(ref, "MODELS_DIR", tmp_path)
    with pytest.raises(ValueError, match="--model reference: the reference model .* is missing"):
        load_model("reference")
