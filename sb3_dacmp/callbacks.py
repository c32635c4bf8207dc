"""``PaperMetricsCallback``: periodic evaluation with the paper's metrics, logged to TensorBoard.

SB3's ``EvalCallback`` reports the mean reward and ``is_success``; this callback evaluates the
deterministic policy every ``eval_every`` updates over ``episodes`` fresh episodes (a batched
momentum env of its own, fixed seed, so the points of one run are comparable) and records
``eval/ASR``, ``eval/SSR`` (safe success: no contact), ``eval/APE``, ``eval/AOE``, ``eval/ABAE``
and ``eval/collision_rate``. Usable from
rl-zoo3 configs::

    callback:
      - sb3_dacmp.callbacks.PaperMetricsCallback:
          eval_every: 5
          episodes: 256
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional

from stable_baselines3.common.callbacks import BaseCallback

from .evaluate import METRICS, evaluate_model

KEYS = tuple(METRICS)


class PaperMetricsCallback(BaseCallback):
    """:param eval_every: evaluate after every this many updates; :param episodes: episodes per
    evaluation; :param seed: seed of the evaluation envs; :param env_kwargs: their keywords
    (default: the momentum backend); :param best_model_path: save the model with the best ASR here"""

    def __init__(self, eval_every: int = 5, episodes: int = 256, seed: int = 777,
                 env_kwargs: Optional[Dict[str, Any]] = None, best_model_path: Optional[str] = None, verbose: int = 0):
        super().__init__(verbose)
        for name, v in (("eval_every", eval_every), ("episodes", episodes)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        self.eval_every, self.episodes, self.seed = eval_every, episodes, seed
        self.env_kwargs = dict(env_kwargs or {"backend": "momentum"})
        self.best_model_path = best_model_path
        self.best_asr = -1.0
        self.history: List[Dict[str, float]] = []
        self._last = 0

    def _init_callback(self) -> None:
        if not hasattr(self.model, "n_updates_done"):  # it counts updates; others would never evaluate
            raise ValueError(f"PaperMetricsCallback evaluates every eval_every DualPPO updates; {type(self.model).__name__} "
                             "has no updates to count: evaluate it with sb3_dacmp.evaluate or the experiment runner's curve")

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:  # the previous update has just finished
        self._maybe_evaluate()

    def _on_training_end(self) -> None:
        self._maybe_evaluate()

    def _maybe_evaluate(self) -> None:
        k = getattr(self.model, "n_updates_done", 0)
        if k == self._last or k % self.eval_every:
            return
        self._last = k
        n_envs = min(64, self.episodes) if self.env_kwargs.get("backend") == "momentum" else 1
        res = evaluate_model(self.model, self.episodes, seed=self.seed, n_envs=n_envs, env_kwargs=self.env_kwargs)
        row = {"update": k, "timesteps": self.model.num_timesteps, **{key: res[key] for key in KEYS}}
        self.history.append(row)
        for key in KEYS:
            self.logger.record(f"eval/{key}", res[key])
        if self.verbose:
            print(f"eval after update {k}: " + ", ".join(f"{key} {res[key]:.4f}" for key in KEYS))
        if self.best_model_path is not None and res["ASR"] > self.best_asr:
            self.best_asr = res["ASR"]
            self.model.save(self.best_model_path)
