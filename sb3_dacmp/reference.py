"""The reference policy shipped with the package: a trained DACMP model and its card.

``sb3_dacmp/models/reference.zip`` is a saved :class:`~sb3_dacmp.DualPPO` model;
``sb3_dacmp/models/reference.json`` (the card) says how it was trained (command, configuration,
seed, updates), what it scored over 1000 PyBullet episodes and with which command, and where its
per-episode results are committed. Use it without training::

    python -m sb3_dacmp.evaluate --model reference --episodes 1000 --n-envs 2
    python -m sb3_dacmp.enjoy --model reference --gif reference.gif

or from Python: ``model = load_reference()``; ``reference_card()`` returns the card.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Dict

MODELS_DIR = Path(__file__).resolve().parent / "models"
REFERENCE_NAME = "reference"


def reference_model_path() -> Path:
    """Path of the shipped reference model (a DualPPO ``.zip``)."""
    path = MODELS_DIR / f"{REFERENCE_NAME}.zip"
    if not path.exists():
        raise FileNotFoundError(f"the reference model {path} is missing from this installation "
                                "(it ships in the repository and the package data)")
    return path


def reference_card() -> Dict[str, Any]:
    """The reference model's card: training command and configuration, evaluation command and results."""
    return json.loads((MODELS_DIR / f"{REFERENCE_NAME}.json").read_text())


def load_reference(**kwargs):
    """The reference model loaded as :class:`~sb3_dacmp.DualPPO` (``kwargs`` go to ``DualPPO.load``)."""
    from . import DualPPO

    kwargs.setdefault("device", "cpu")
    return DualPPO.load(reference_model_path(), **kwargs)


def resolve_model_argument(value) -> Path:
    """``--model`` of the command-line tools: the word ``reference`` names the shipped model
    (unless a file of that name exists here); anything else is a path."""
    path = Path(value)
    if str(value) == REFERENCE_NAME and not path.exists():
        return reference_model_path()
    return path
