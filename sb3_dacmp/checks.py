"""Argument checks shared by the package: each returns the value in its plain Python type or
raises a ``ValueError`` that names the argument, what it accepts and what it got.

``True`` is an ``int`` to Python; here it is never a count or a number. NumPy integers and floats
count as integers and numbers. (Imports only NumPy: the algorithm's modules use it too.)
"""

from __future__ import annotations

from typing import Optional

import numpy as np


def _bounds(minimum, maximum) -> str:
    if minimum is not None and maximum is not None:
        return f" in [{minimum}, {maximum}]"
    if minimum is not None:
        return f" >= {minimum}"
    return f" <= {maximum}" if maximum is not None else ""


def check_int(name: str, value, minimum: Optional[int] = None, maximum: Optional[int] = None, note: str = "") -> int:
    """``value`` as an ``int`` within ``[minimum, maximum]`` (either may be None); ``note`` is said in
    brackets after the accepted range (what the value means, e.g. ``"0 disables relabelling"``)."""
    ok = (not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))
          and (minimum is None or value >= minimum) and (maximum is None or value <= maximum))
    if not ok:
        raise ValueError(f"{name} must be an integer{_bounds(minimum, maximum)}{f' ({note})' if note else ''}, got {value!r}")
    return int(value)


def check_positive(name: str, value, note: str = "") -> float:
    """``value`` as a finite ``float`` > 0."""
    ok = (not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, float, np.integer, np.floating))
          and bool(np.isfinite(value)) and value > 0)
    if not ok:
        raise ValueError(f"{name} must be a finite number > 0{f' ({note})' if note else ''}, got {value!r}")
    return float(value)


def goal_choice_arg(text: str) -> str:
    """argparse type of the commands' ``--goal-choice``: the env's ``goal_choice`` values
    (``envs.space_manipulator.momentum.goal_rule``), refused with the env's own message."""
    import argparse

    from envs.space_manipulator.momentum import check_goal_choice  # the commands' side; the algorithm never calls this

    try:
        return check_goal_choice(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
