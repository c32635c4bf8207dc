"""Gymnasium environments of sb3_dacmp. Importing this package registers their ids.

Gymnasium 1.x no longer loads plugins from entry points, so registration happens on import:
``gymnasium.make("envs:SpaceManipulator-v0")`` imports this package and finds the id.
"""

from gymnasium.envs.registration import register, registry

ENV_ID = "SpaceManipulator-v0"

if ENV_ID not in registry:
    # No max_episode_steps: the env truncates by itself (``episode_steps``, default 50), so a
    # longer evaluation episode is a keyword away and a batched backend can share the logic.
    register(id=ENV_ID, entry_point="envs.space_manipulator.env:SpaceManipulatorEnv")

__all__ = ["ENV_ID"]
