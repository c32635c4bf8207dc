"""``PeriodicEvalCallback``: evaluate a DualPPO model every ``eval_every`` updates with a function
the caller supplies, and log what it returns.

SB3's ``EvalCallback`` counts environment steps and reports the mean reward; an on-policy
algorithm's natural clock is the update, and a task's own metrics are not its reward. This
callback calls ``evaluate(model) -> {name: number}`` once after every ``eval_every``-th update (and
at the end of training, if that update was not yet evaluated), records each value as
``eval/<name>`` and keeps the rows in ``history``. It knows no env: the task's metrics come in
through ``evaluate`` (:class:`sb3_dacmp.callbacks.PaperMetricsCallback` is the paper's).
"""

from __future__ import annotations

from typing import Any, Callable, Dict, List, Mapping, Optional

from stable_baselines3.common.callbacks import BaseCallback

from ..checks import check_int

Evaluate = Callable[[Any], Mapping[str, float]]


class PeriodicEvalCallback(BaseCallback):
    """Evaluate every ``eval_every`` updates with a function of the model.

    :param evaluate: ``evaluate(model) -> {metric: value}``
    :param eval_every: evaluate after every this many updates (an integer >= 1)
    :param best_model_path: save the model whenever ``best_key`` reaches a new maximum here
    :param best_key: the metric that picks the best model (default ``"ASR"``)
    """

    def __init__(self, evaluate: Evaluate, eval_every: int = 5, best_model_path: Optional[str] = None,
                 best_key: str = "ASR", verbose: int = 0):
        super().__init__(verbose)
        if not callable(evaluate):
            raise ValueError(f"evaluate must be a function model -> {{metric: value}}, got {evaluate!r}")
        self.evaluate, self.eval_every = evaluate, check_int("eval_every", eval_every, minimum=1)
        self.best_model_path, self.best_key = best_model_path, best_key
        self.best_value = float("-inf")
        self.history: List[Dict[str, float]] = []
        self._last = 0

    def _init_callback(self) -> None:
        if not hasattr(self.model, "n_updates_done"):  # it counts updates; others would never evaluate
            raise ValueError(f"{type(self).__name__} evaluates every eval_every DualPPO updates; {type(self.model).__name__} "
                             "has no updates to count: evaluate it after training")

    def _on_step(self) -> bool:
        return True

    def _on_rollout_start(self) -> None:  # the previous update has just finished
        self._maybe_evaluate()

    def _on_training_end(self) -> None:
        self._maybe_evaluate()

    def _maybe_evaluate(self) -> None:
        k = self.model.n_updates_done
        if k == self._last or k % self.eval_every:
            return
        self._last = k
        metrics = dict(self.evaluate(self.model))
        row = {"update": k, "timesteps": self.model.num_timesteps, **metrics}
        self.history.append(row)
        for key, value in metrics.items():
            self.logger.record(f"eval/{key}", value)
        if self.verbose:
            print(f"eval after update {k}: " + ", ".join(f"{key} {value:.4f}" for key, value in metrics.items()))
        if self.best_model_path is not None:
            if self.best_key not in metrics:
                raise ValueError(f"best_key {self.best_key!r} is not among the evaluated metrics {sorted(metrics)}")
            if metrics[self.best_key] > self.best_value:
                self.best_value = metrics[self.best_key]
                self.model.save(self.best_model_path)
