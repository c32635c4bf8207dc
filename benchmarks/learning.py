"""The project's own name for the training command: ``python -m benchmarks.learning ARGS`` is
``python -m sb3_dacmp.train --results-dir benchmarks/results ARGS``.

Every learning result committed under ``benchmarks/results/`` was produced by a command of this
form (the results pages and the research log quote them); this entry point keeps them reproducible
as written. The command itself lives in the package (:mod:`sb3_dacmp.train`).
"""

from __future__ import annotations

from pathlib import Path

from sb3_dacmp.train import main as _train

RESULTS = Path("benchmarks/results")


def main(argv=None) -> int:
    return _train(argv, results_dir=RESULTS)


if __name__ == "__main__":
    raise SystemExit(main())
