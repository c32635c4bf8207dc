"""The paper's learning baselines where Stable-Baselines3 lacks a piece (Table 2, Appendix A).

* RTPC, RTPC-9D and the single-agent PPO of Srivastava et al. are :class:`~sb3_dacmp.DualPPO`
  with one agent, on a batched single-agent view of the env (``envs.wrappers.AgentView``):
  ``gradient_steps`` gives their K = 45, ``her_updates`` their HER epochs, the ``rtpc`` reward
  preset the predecessor's reward (``zoo_configs/rtpc.yml`` and siblings hold the values).
* :class:`SplitTD3` is SB3's TD3 with the paper's separate actor and critic learning rates.
"""

from .td3 import SplitTD3

__all__ = ["SplitTD3"]
