"""DualPPO, the algorithm: PPO for the agents of a ``Dict`` action space, each with its own
actor-critic (:mod:`.policies`); its features beyond the PPO loop as plug-ins (:mod:`.plugins`:
guidance, relabelling with the recorder of :mod:`.buffers`, residual, shield, σ schedules, costs,
reward scaling, imitation), one module each.

Nothing in this folder imports an environment: the agents come from the env's spaces, and what is
particular to an env (its prior, its action filter, its networks' sizes, its relabeller) enters
through an interface: the env's ``metadata["sb3_dacmp"]`` defaults, or for an env that declares
none the registry by env id (:mod:`sb3_dacmp.experts.registry`).
"""

from .dual_ppo import DualPPO, bf16_is_fast, resolve_train_precision, view_spec_of
from .guidance import Guidance, GuidanceSchedule
from .policies import DualAgentPolicy, RunningNormalizer, SquashedMean

__all__ = ["DualPPO", "DualAgentPolicy", "Guidance", "GuidanceSchedule", "RunningNormalizer", "SquashedMean",
           "bf16_is_fast", "resolve_train_precision", "view_spec_of"]
