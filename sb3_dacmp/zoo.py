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
# The paper's learning baselines (Table 2), each with its YAML in zoo_configs/: RTPC, RTPC-9D and
# the single-agent PPO are DualPPO with one agent on a single-agent view of the env; TD3 is SB3's
# with the paper's separate critic learning rate.
BASELINE_ALGOS = {"rtpc": "DualPPO", "rtpc9d": "DualPPO", "sappo": "DualPPO", "td3split": "SplitTD3"}


def register() -> None:
    """Add ``dualppo`` to rl-zoo3 and make the zoo batch ``SpaceManipulator-v0`` envs."""
    import rl_zoo3
    from rl_zoo3.exp_manager import ExperimentManager

    from .baselines import SplitTD3

    rl_zoo3.ALGOS[ALGO_NAME] = DualPPO  # the same dict as rl_zoo3.utils.ALGOS, read by train/enjoy
    for name, cls in BASELINE_ALGOS.items():
        rl_zoo3.ALGOS[name] = {"DualPPO": DualPPO, "SplitTD3": SplitTD3}[cls]
    # The zoo builds envs with make_vec_env(..., vec_env_cls=...); this class keeps DummyVecEnv
    # for every other env id.
    ExperimentManager.default_vec_env_cls = SpaceManipulatorVecEnv.from_env_fns
