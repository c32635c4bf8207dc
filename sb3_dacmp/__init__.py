"""sb3_dacmp: dual-agent coordinated manipulation planning for a spacecraft–manipulator system,
as a Stable-Baselines3 extension (algorithm side; the environment lives in ``envs``)."""

from .dual_ppo import DualAgentPolicy, DualPPO

__version__ = "0.1.0"
__all__ = ["DualPPO", "DualAgentPolicy", "__version__"]
