"""The module path of ``DualAgentPolicy`` before 0.2 (now :mod:`sb3_dacmp.dual_ppo.policies`).

Models saved before the algorithm moved into its folder name their policy class by this path
(``sb3_dacmp.policies.DualAgentPolicy``, pickled in the saved ``data``); this module lets them load.
It is the same class, so nothing about a loaded model changes. New code imports from
``sb3_dacmp`` or ``sb3_dacmp.dual_ppo``.
"""

from .dual_ppo.policies import DualAgentPolicy, RunningNormalizer, SquashedMean  # noqa: F401
