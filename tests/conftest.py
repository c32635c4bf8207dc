import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv

# Random +-2 rad/s command sequences (seeded) that stay collision-free from the home
# configuration at the default physics step; the physics tests assert that they do.
COLLISION_FREE_SEEDS = (1, 2, 3)


def random_commands(seed: int, steps: int = 50) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(steps, 6))


@pytest.fixture
def env():
    e = SpaceManipulatorEnv()
    yield e
    e.close()
