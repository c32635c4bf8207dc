"""Each example runs, at a tiny budget, as a user would run it."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ["--timesteps", "80", "--n-envs", "4", "--n-steps", "10", "--batch-size", "20"]


def run(script, *args, cwd):
    out = subprocess.run([sys.executable, str(ROOT / "examples" / script), *args], cwd=cwd,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_quickstart_then_evaluate_and_render(tmp_path):
    out = run("quickstart.py", *TINY, "--eval-episodes", "2", "--save", "m.zip", cwd=tmp_path)
    assert "success rate" in out.lower() or "ASR" in out
    assert (tmp_path / "m.zip").exists() and list((tmp_path / "runs" / "quickstart").rglob("events.out.tfevents*"))
    out = run("evaluate_and_render.py", "m.zip", "--episodes", "2", "--n-envs", "1", "--gif", "e.gif", cwd=tmp_path)
    assert "rendered 50 steps to e.gif" in out and (tmp_path / "e.gif").stat().st_size > 0


def test_custom_expert_guides_learning_and_survives_save_load(tmp_path):
    out = run("custom_expert.py", *TINY, "--save", "c.zip", cwd=tmp_path)
    share = float(out.split("expert-executed share of the last rollout:")[1].split()[0])
    assert 0.0 < share < 1.0  # TESG mixed the user's expert with the agents
    assert "continued to 120 steps, 3 updates" in out
