"""The documentation: it builds with no warning, its links resolve, the quickstart runs, and no
file of the repository points outside it."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)|!\[[^\]]*\]\(([^)\s]+)\)")


def _tracked(*patterns: str):
    out = subprocess.run(["git", "ls-files", *patterns], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [ROOT / p for p in out.splitlines()]


def test_docs_build_with_warnings_as_errors_and_nitpicky(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "sphinx", "-b", "html", "-E", "-n", "-W", "--keep-going", "-q", str(DOCS), str(tmp_path / "html")],
        cwd=ROOT, capture_output=True, text=True,
    )
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-8000:]
    html = (tmp_path / "html" / "guide" / "dual_ppo.html").read_text()
    # autodoc really ran: DualPPO's parameters are on its page, the layout tables on the env's
    assert "train_precision" in html and "critic_learning_rate" in html
    env = (tmp_path / "html" / "guide" / "environment.html").read_text()
    assert "goal_joints" in env and "torque_prev" in env


def _markdown_files():
    return [p for p in _tracked("*.md") if p.exists()]


@pytest.mark.parametrize("path", _markdown_files(), ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_in_markdown_resolve(path):
    text = path.read_text()
    text = re.sub(r"```.*?```", "", text, flags=re.S)  # code blocks hold commands, not links
    missing = []
    for m in LINK.finditer(text):
        target = (m.group(1) or m.group(2)).split("#", 1)[0]
        if not target or re.match(r"^[a-z]+:", target):  # an anchor, or http(s)/mailto
            continue
        if not (path.parent / target).exists():
            missing.append(target)
    assert not missing, f"{path.relative_to(ROOT)} links to files that do not exist: {missing}"


def test_the_links_check_can_fail(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("see [x](nowhere.md) and ![y](img.png) and [ok](page.md)\n")
    found = [(m.group(1) or m.group(2)) for m in LINK.finditer(page.read_text())]
    assert found == ["nowhere.md", "img.png", "page.md"]


def test_quickstart_code_blocks_run(tmp_path):
    text = (DOCS / "quickstart.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert len(blocks) >= 3
    script = tmp_path / "quickstart.py"
    script.write_text("\n\n".join(blocks))
    proc = subprocess.run([sys.executable, str(script)], cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]


OUTSIDE = re.compile(r"\.\./shared|shared/(DESIGN\.md|notes/|paper/)")


def test_no_file_points_outside_the_repository():
    offenders = []
    for path in _tracked():
        if not path.is_file() or path.suffix in {".zip", ".png", ".gif", ".pkl"} or path.stat().st_size > 2_000_000:
            continue
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        if path == Path(__file__).resolve():
            text = text.replace(OUTSIDE.pattern, "")
        for i, line in enumerate(text.splitlines(), 1):
            if OUTSIDE.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{i}")
    assert not offenders, offenders


def test_readme_is_a_front_door():
    text = (ROOT / "README.md").read_text()
    assert len(text.encode()) <= 12_000
    first_block = re.search(r"```bash\n(.*?)```", text, flags=re.S).group(1)
    first, second = first_block.splitlines()[:2]
    assert first.startswith("make run") and second.startswith("make test")  # the two set-up commands first
    assert "make test" in (ROOT / ".ci" / "run").read_text()


def test_every_argument_of_the_public_api_is_documented_one_per_param_line():
    import inspect

    from envs.space_manipulator.env import SpaceManipulatorEnv
    from envs.space_manipulator.layout import ObservationLayout
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualAgentPolicy, DualPPO
    from sb3_dacmp.dual_ppo import bf16_is_fast, resolve_train_precision
    from sb3_dacmp.evaluate import evaluate_model
    from sb3_dacmp.experts.trajopt import TrajectoryOptimizer, TrajOptExpert
    from sb3_dacmp.pettingzoo import ParallelEnvAdapter
    from sb3_dacmp.reference import load_reference
    from sb3_dacmp.shield import ClearanceShield

    missing, crowded = [], []
    for obj in (DualPPO, DualAgentPolicy, SpaceManipulatorEnv, SpaceManipulatorVecEnv, ClearanceShield, evaluate_model,
                load_reference, ObservationLayout, resolve_train_precision, bf16_is_fast, TrajOptExpert, TrajectoryOptimizer,
                ParallelEnvAdapter):
        func = obj.__init__ if inspect.isclass(obj) else obj
        doc = (obj.__doc__ or "") + ((func.__doc__ or "") if inspect.isclass(obj) else "")
        documented = set(re.findall(r"^\s*:param (\w+):", doc, flags=re.M))  # at the start of a line: Sphinx reads it
        crowded += [f"{obj.__name__}: {line.strip()[:60]}" for line in doc.splitlines() if line.count(":param ") > 1]
        for name, p in inspect.signature(func).parameters.items():
            if name != "self" and not name.startswith("_") and p.kind is not p.VAR_KEYWORD and name not in documented:
                missing.append(f"{obj.__name__}({name})")
    assert not missing and not crowded, (missing, crowded)
