"""``PaperMetricsCallback``: periodic evaluation with the paper's metrics, logged to TensorBoard.

The algorithm's :class:`sb3_dacmp.dual_ppo.callbacks.PeriodicEvalCallback` with the task's
evaluation: the deterministic policy every ``eval_every`` updates over ``episodes`` fresh episodes
(a batched momentum env of its own, fixed seed, so the points of one run are comparable),
recording ``eval/ASR``, ``eval/SSR`` (safe success: no contact), ``eval/ABAE``, ``eval/APE``,
``eval/AOE`` and ``eval/collision_rate``. Usable from rl-zoo3 configs::

    callback:
      - sb3_dacmp.callbacks.PaperMetricsCallback:
          eval_every: 5
          episodes: 256
"""

from __future__ import annotations

from typing import Any, Dict, Optional

from .checks import check_int
from .dual_ppo.callbacks import PeriodicEvalCallback
from .evaluation import METRICS, evaluate_model

KEYS = tuple(METRICS)
CURVE_SEED = 777  # the periodic evaluations' seed (every training command's curve uses it)
CURVE_EPISODES = 256


def curve_evaluation(model, episodes: int = CURVE_EPISODES, seed: int = CURVE_SEED,
                     env_kwargs: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """One periodic evaluation: ``evaluate_model`` over ``episodes`` episodes of the momentum backend
    (batched, up to 64 envs) unless ``env_kwargs`` says otherwise; the full result dict."""
    env_kwargs = dict(env_kwargs or {"backend": "momentum"})
    n_envs = min(64, episodes) if env_kwargs.get("backend") == "momentum" else 1
    return evaluate_model(model, episodes, seed=seed, n_envs=n_envs, env_kwargs=env_kwargs)


class PaperMetricsCallback(PeriodicEvalCallback):
    """The paper's metrics every ``eval_every`` updates.

    :param eval_every: evaluate after every this many updates
    :param episodes: episodes per evaluation
    :param seed: seed of the evaluation envs
    :param env_kwargs: their keywords (default: the momentum backend)
    :param best_model_path: save the model with the best ASR here
    """

    def __init__(self, eval_every: int = 5, episodes: int = CURVE_EPISODES, seed: int = CURVE_SEED,
                 env_kwargs: Optional[Dict[str, Any]] = None, best_model_path: Optional[str] = None, verbose: int = 0):
        self.episodes, self.seed = check_int("episodes", episodes, minimum=1), seed
        self.env_kwargs = dict(env_kwargs or {"backend": "momentum"})
        super().__init__(self._evaluate, eval_every=eval_every, best_model_path=best_model_path, best_key="ASR", verbose=verbose)

    def _evaluate(self, model) -> Dict[str, float]:
        res = curve_evaluation(model, self.episodes, self.seed, self.env_kwargs)
        return {key: res[key] for key in KEYS}

    @property
    def best_asr(self) -> float:
        return self.best_value
