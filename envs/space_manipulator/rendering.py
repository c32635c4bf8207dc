"""Writing rendered episodes to GIF files (Pillow; no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import numpy as np


def save_gif(frames: Sequence[np.ndarray], path: Union[str, Path], fps: float = 10.0) -> Path:
    """Write RGB frames (H, W, 3, uint8) to an animated GIF and return its path."""
    from PIL import Image

    if len(frames) == 0:
        raise ValueError("save_gif needs at least one frame")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
    return path


def record_episode(env, policy: Callable, path: Union[str, Path], seed: Optional[int] = None, options=None):
    """Run one episode of ``env`` (``render_mode="rgb_array"``) under ``policy(obs, info) -> action``,
    write its frames to ``path`` and return the list of per-step infos."""
    obs, info = env.reset(seed=seed, options=options)
    frames, infos = [env.render()], [info]
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy(obs, info))
        frames.append(env.render())
        infos.append(info)
        done = terminated or truncated
    save_gif(frames, path, fps=env.metadata.get("render_fps", 10))
    return infos
