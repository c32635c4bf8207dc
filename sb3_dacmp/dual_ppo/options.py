"""DualPPO's checks and constants that no single feature owns: the single-agent view, the
training precision, PPO's numbers, the episode statistics, and what DualPPO did before each
later option existed (so that an older model loads as it was trained)."""

from __future__ import annotations

import importlib
import logging
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np
import torch as th


def _defines(layer, name: str) -> bool:
    """Whether ``layer``'s own class (not a layer below it: SB3's VecEnvWrapper forwards unknown
    attributes down the stack) defines ``name``."""
    return any(name in vars(c) for c in type(layer).__mro__)


def view_spec_of(env) -> Optional[Dict[str, Any]]:
    """The spec of the single-agent view inside ``env`` (a layer whose class defines
    ``view_spec()``, as ``envs.wrappers.AgentView`` does); None: the env's own agents."""
    layer = env
    while layer is not None:
        if _defines(layer, "view_spec"):
            return layer.view_spec()
        layer = getattr(layer, "venv", None)
    return None


TRAIN_PRECISIONS = ("fp32", "bf16", "auto")
PAPER_UPDATES = 150  # the paper's budget: 12 M steps of C = 80 000 transitions per update


def bf16_is_fast(device: Union[th.device, str]) -> bool:
    """Whether ``device`` runs bfloat16 matrix products natively (so mixed precision pays off):
    a CUDA device that torch reports bf16 support for, or a CPU whose flags (Linux
    ``/proc/cpuinfo``) include AVX-512 BF16 or AMX-BF16, which oneDNN uses for bf16 matmuls.
    Elsewhere bf16 is emulated and slower than fp32.

    :param device: a torch device or its name
    """
    device = th.device(device)
    if device.type == "cuda":
        return bool(th.cuda.is_available() and th.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def check_ppo_numbers(gamma: Any, gae_lambda: Any, clip_range: Any) -> None:
    """PPO's discount, GAE lambda and clip epsilon: each a number in its range (a schedule for
    ``clip_range`` is checked where it is called); refused with the argument named."""
    def number(name, v):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        return float(v)

    if not 0 <= number("gamma", gamma) <= 1:
        raise ValueError(f"gamma must lie in [0, 1] (the discount factor; paper 0.96), got {gamma!r}")
    if not 0 <= number("gae_lambda", gae_lambda) <= 1:
        raise ValueError(f"gae_lambda must lie in [0, 1] (paper 0.95), got {gae_lambda!r}")
    if not callable(clip_range) and not number("clip_range", clip_range) > 0:
        raise ValueError(f"clip_range must be > 0 (PPO's clip epsilon; paper 0.1) or a schedule, got {clip_range!r}")


def resolve_train_precision(train_precision: str, device: Union[th.device, str]) -> str:
    """``"fp32"`` or ``"bf16"`` for ``train_precision`` on ``device`` (``"auto"``: bf16 where
    :func:`bf16_is_fast`, else fp32).

    :param train_precision: ``"fp32"``, ``"bf16"`` or ``"auto"``
    :param device: the device the gradient steps run on
    """
    if train_precision not in TRAIN_PRECISIONS:
        raise ValueError(f"train_precision must be one of {TRAIN_PRECISIONS}, got {train_precision!r}")
    if train_precision == "auto":
        return "bf16" if bf16_is_fast(device) else "fp32"
    return train_precision


def mean_episode_fields(episodes: Sequence[Dict[str, float]]) -> Dict[str, float]:
    """The mean over episodes of every number the env reports in ``info["episode_metrics"]``,
    under the field's own name: the rollout statistics of an env without ``aggregate_metrics``."""
    fields = [k for k in episodes[0] if all(isinstance(e.get(k), (int, float, np.number)) and not isinstance(e.get(k), bool)
                                            for e in episodes)]
    out = {}
    for key in fields:
        values = np.array([e[key] for e in episodes], dtype=float)
        out[key] = float(np.nanmean(values)) if np.any(~np.isnan(values)) else float("nan")
    return out


def import_path(path: str, what: str):
    module, _, name = path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"{what} class {path!r} cannot be imported: {e}") from None


# What DualPPO did before each of these options existed: a model saved then loads with that value,
# so it goes on training as it was trained (never silently with today's default)
BEFORE_THE_OPTION = {"her_minibatches": "extra", "grad_clip": "joint", "gradient_steps": None, "sigma_schedule": None,
                     "reward_scaling": False, "train_precision": "fp32", "shield": None, "cost_constraints": None,
                     "cost_info_key": "costs", "demo_coef": 0.0, "demo_decay": 1.0, "residual": None}


def set_precision(train_precision: str, device, verbose: int = 0):
    """The dtype of the gradient steps' autocast for ``train_precision`` on ``device`` (None:
    fp32), said once (``logging`` name ``sb3_dacmp``; printed with ``verbose >= 1``)."""
    chosen = resolve_train_precision(train_precision, device)
    if train_precision != "auto":
        why = "as asked"
    else:
        why = "auto: this device runs bf16 matrix products natively" if chosen == "bf16" else "auto: no native bf16 on this device"
    message = (f"DualPPO gradient steps in {chosen} ({why})"
               + ("; master weights, optimiser state, losses, ratios, advantages and targets in fp32" if chosen == "bf16" else ""))
    logging.getLogger("sb3_dacmp").info(message)
    if verbose >= 1:
        print(message)
    return th.bfloat16 if chosen == "bf16" else None


@th.no_grad()
def old_log_prob(model, agent: str, observations: th.Tensor, actions: th.Tensor, chunk: int) -> th.Tensor:
    """π_old's log-probabilities of ``actions`` computed as a gradient step computes them. With
    bf16 the stored rollout log-probabilities (fp32 inference) differ from the training
    precision's by more than PPO's clip cares to see, so the first ratio would not be 1;
    recomputing them in the training precision from the same parameters is the same π_old, in
    the same numerics."""
    out = []
    for start in range(0, len(actions), chunk):
        with model._autocast():
            _, log_prob, _ = model.policy.evaluate_actions(agent, observations[start:start + chunk], actions[start:start + chunk])
        out.append(log_prob.float())
    return th.cat(out)


def check_update_args(n_epochs, gradient_steps, grad_clip, train_precision):
    """``(n_epochs, gradient_steps, grad_clip, train_precision)`` of an update, checked: n_epochs
    defaults to the paper's 9 unless gradient_steps replaces its whole passes."""
    from ..checks import check_int

    if gradient_steps is not None and n_epochs is not None:
        raise ValueError(f"give n_epochs ({n_epochs!r}) or gradient_steps ({gradient_steps!r}), not both: "
                         "gradient_steps replaces the whole passes of n_epochs")
    n_epochs = 9 if n_epochs is None and gradient_steps is None else n_epochs
    if gradient_steps is not None:
        gradient_steps = check_int("gradient_steps", gradient_steps, minimum=1, note="or None: n_epochs passes")
    if grad_clip not in ("joint", "separate"):
        raise ValueError(f"grad_clip must be 'joint' or 'separate', got {grad_clip!r}")
    if train_precision not in TRAIN_PRECISIONS:
        raise ValueError(f"train_precision must be one of {TRAIN_PRECISIONS}, got {train_precision!r}")
    return n_epochs, gradient_steps, grad_clip, train_precision
