"""Optional dependencies: each belongs to an extra of the package, and a command that needs one
that is not installed says which extra to install instead of failing deep inside an import."""

from __future__ import annotations

import importlib
from types import ModuleType

#: the extras of ``setup.cfg`` and what each brings
EXTRAS = {
    "experiments": ("ray", "matplotlib", "pandas"),
    "zoo": ("rl_zoo3", "optuna"),
    "plots": ("matplotlib",),
    "docs": ("sphinx", "myst_parser", "sphinx_rtd_theme"),
    "trajopt": ("casadi",),
}


def require(module: str, extra: str) -> ModuleType:
    """Import ``module``, or raise an ``ImportError`` that names the extra which installs it.

    :param module: the module's import name (e.g. ``"ray"``)
    :param extra: the package extra that brings it (a key of :data:`EXTRAS`)
    """
    if extra not in EXTRAS or module.split(".")[0] not in EXTRAS[extra]:
        raise ValueError(f"{module!r} is not a dependency of the extra {extra!r}; extras are {EXTRAS}")
    try:
        return importlib.import_module(module)
    except ImportError as e:
        raise ImportError(f"{module} is needed here and is not installed: pip install 'sb3_dacmp[{extra}]' "
                          f"(or `make test`, which installs every extra)") from e
