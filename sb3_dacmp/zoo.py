"""rl-zoo3 integration: ``python -m sb3_dacmp.train`` / ``python -m sb3_dacmp.enjoy``.

rl-zoo3 rejects an unknown ``--algo`` before it imports any ``--gym-packages``, so the package
adds its algorithm to the zoo's table itself and then hands over to the zoo's own entry point
(the pattern the zoo documents for SBX) — the zoo is used, not forked. Registering also makes
``SpaceManipulator-v0`` known (importing ``envs``) and lets the zoo build the batched
:class:`~envs.space_manipulator.vec_env.SpaceManipulatorVecEnv` in place of ``n_envs`` copies of
the single env (``DummyVecEnv``), which is what makes zoo training fast.
"""

from __future__ import annotations

import envs  # noqa: F401  (registers SpaceManipulator-v0)
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

from .dual_ppo import DualPPO

ALGO_NAME = "dualppo"


def register() -> None:
    """Add ``dualppo`` to rl-zoo3 and make the zoo batch ``SpaceManipulator-v0`` envs."""
    import rl_zoo3
    from rl_zoo3.exp_manager import ExperimentManager

    rl_zoo3.ALGOS[ALGO_NAME] = DualPPO  # the same dict as rl_zoo3.utils.ALGOS, read by train/enjoy
    # The zoo builds envs with make_vec_env(..., vec_env_cls=...); this class keeps DummyVecEnv
    # for every other env id.
    ExperimentManager.default_vec_env_cls = SpaceManipulatorVecEnv.from_env_fns
