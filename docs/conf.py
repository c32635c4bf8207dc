"""Sphinx configuration of the sb3_dacmp documentation (Sphinx + myst-parser + Read the Docs theme,
the toolchain of the SB3 ecosystem). ``make docs`` builds it with warnings as errors."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
sys.path.insert(0, str(ROOT))

import sb3_dacmp  # noqa: E402

project = "sb3_dacmp"
author = "the sb3_dacmp developers"
copyright = "2026, the sb3_dacmp developers"
release = version = sb3_dacmp.__version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "sphinx.ext.napoleon", "sphinx.ext.mathjax"]
source_suffix = {".md": "markdown"}
myst_enable_extensions = ["dollarmath", "colon_fence"]
myst_heading_anchors = 3
exclude_patterns = ["_build", "_generated"]  # _generated: included into pages, not pages
html_theme = "sphinx_rtd_theme"
html_static_path = ["_static"]
html_css_files = ["tables.css"]  # results tables wrap their cells (the theme keeps them on one line)
html_title = f"sb3_dacmp {release}"

# autodoc: the parameters are documented in the docstrings (``:param name:``); type hints stay out
# of the signatures, so every cross-reference the pages make is one Sphinx can check (nitpicky)
autodoc_typehints = "none"
autodoc_member_order = "bysource"
autodoc_inherit_docstrings = False  # Gymnasium's and SB3's own docstrings are theirs to document
autodoc_default_options = {"members": True, "show-inheritance": False}
nitpicky = True
# names from torch, NumPy, Gymnasium and SB3 that docstrings mention: documented elsewhere, and
# the build runs offline (no intersphinx inventories)
nitpick_ignore_regex = [(r"py:.*", r"(th|torch|np|numpy|gym|gymnasium|stable_baselines3|spaces)\..*")]


def _generate_tables() -> None:
    """Tables generated from the code itself (so they cannot drift from it): each agent's
    observation layout, the action scaling, the reward configuration's defaults."""
    from envs.space_manipulator import model, task
    from envs.space_manipulator.core import ACTION_DIMS
    from envs.space_manipulator.layout import BASE, BUS_STATE, COUPLING, FORECAST, GOAL_JOINTS, MANIPULATOR

    out = DOCS / "_generated"
    out.mkdir(exist_ok=True)
    start = MANIPULATOR.dim
    goal = "\n".join(
        line.replace(f"| 0 | `goal_joints`", f"| {start}–{start + GOAL_JOINTS.dim - 1} | `goal_joints`")
        for line in GOAL_JOINTS.markdown_table().splitlines()
    )
    (out / "observations.md").write_text(
        f"**Manipulator** ({MANIPULATOR.dim}-D; `envs.space_manipulator.layout.MANIPULATOR`):\n\n{MANIPULATOR.markdown_table()}\n\n"
        f"With `goal_joint_obs=True` (beyond the paper; {MANIPULATOR.dim + GOAL_JOINTS.dim}-D) one more field:\n\n{goal}\n\n"
        f"With `bus_obs=True` (beyond the paper; {BUS_STATE.dim} more entries, after those above):\n\n{BUS_STATE.markdown_table()}\n\n"
        f"With `coupling_obs=True` (beyond the paper; {COUPLING.dim} more entries, after those above):\n\n{COUPLING.markdown_table()}\n\n"
        f"With `forecast_obs=True` (beyond the paper; {FORECAST.dim} more entries, last):\n\n{FORECAST.markdown_table()}\n\n"
        f"**Base** ({BASE.dim}-D; `envs.space_manipulator.layout.BASE`):\n\n{BASE.markdown_table()}\n\n"
        f"With `base_forecast_obs=True` (beyond the paper; {FORECAST.dim} more entries): the same forecast as the arm's above.\n"
    )
    (out / "actions.md").write_text(
        "| agent | size | range in the space | physical command |\n|---|---|---|---|\n"
        f"| `manipulator` | {ACTION_DIMS['manipulator']} | [−1, 1] | joint velocities, × {model.JOINT_VELOCITY_LIMIT} rad/s |\n"
        f"| `base` | {ACTION_DIMS['base']} | [−1, 1] | bus torque in the bus frame, × {model.BUS_TORQUE_LIMIT} N·m |\n"
    )
    rows = ["| field | default | meaning |", "|---|---|---|"]
    comments = _field_comments(Path(task.__file__), "RewardConfig")
    for f in dataclasses.fields(task.RewardConfig):
        rows.append(f"| `{f.name}` | {f.default!r} | {comments.get(f.name, '')} |")
    (out / "rewards.md").write_text("\n".join(rows) + "\n")


def _field_comments(path: Path, cls: str) -> dict:
    """The trailing ``# comment`` of each field line of dataclass ``cls`` in ``path``."""
    out, inside = {}, False
    for line in path.read_text().splitlines():
        if line.startswith(f"class {cls}"):
            inside = True
            continue
        if inside and line and not line.startswith((" ", "\t")):
            break
        stripped = line.strip()
        if inside and ":" in stripped and "=" in stripped and not stripped.startswith(("#", "def", '"')):
            name = stripped.split(":", 1)[0]
            if "#" in stripped and name.isidentifier():
                out[name] = stripped.split("#", 1)[1].strip().replace("|", "/")
    return out


_generate_tables()
