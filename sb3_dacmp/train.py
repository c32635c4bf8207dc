"""Train through rl-zoo3: ``python -m sb3_dacmp.train --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo.yml``.

Every rl-zoo3 ``train`` flag works (``-n`` budget, ``--seed``, ``-tb`` TensorBoard folder,
``--eval-freq``, ``--save-freq``, ``-i`` to continue from a model, ``-P`` progress bar, ``-f`` log
folder, ``-params`` overrides, ``--env-kwargs``); see ``python -m sb3_dacmp.train --help``.
"""

from __future__ import annotations

import sys

from .zoo import register


def main() -> None:
    register()
    from rl_zoo3.train import train

    train()


if __name__ == "__main__":
    sys.exit(main())
