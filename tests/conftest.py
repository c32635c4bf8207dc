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


@pytest.fixture
def fallback_episode():
    """Runs one episode of ``env`` through an ``OptimiserFallback`` over a constant model action
    (arm -0.25, bus 0.125): ``run(fb, env, seed=4)`` -> (handed over at reset, the first arm
    command sent at each step)."""

    def run(fb, env, seed=4):
        obs, info = env.reset(seed=seed)
        handed = fb.reset(0, info)
        model = {"manipulator": np.full((1, 6), -0.25), "base": np.full((1, 3), 0.125)}
        sent = []
        for _ in range(env.episode_steps):
            act = fb.override(model, [info])
            sent.append(act["manipulator"][0, 0])
            obs, _, terminated, truncated, info = env.step({a: v[0] for a, v in act.items()})
            if terminated or truncated:
                break
        return handed, sent

    return run
