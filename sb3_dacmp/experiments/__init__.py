"""Experiments: grids of methods x seeds on Ray (``runner``), one trial (``trial``), reports
(``report``). Command line: ``python -m sb3_dacmp.experiments {run,report} ...``."""

from .report import write_report
from .runner import load_grid, run_grid
from .trial import run_trial

__all__ = ["load_grid", "run_grid", "run_trial", "write_report"]
