"""rl-zoo3 integration: ``python -m sb3_dacmp.zoo`` (the zoo's ``train`` with every one of its flags)
and ``python -m sb3_dacmp.enjoy``.

``python -m sb3_dacmp.zoo --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo.yml``
trains from a YAML file: ``-n`` budget, ``--seed``, ``-tb`` TensorBoard folder, ``--eval-freq``,
``--save-freq``, ``-i`` to continue from a model, ``-P`` progress bar, ``-f`` log folder,
``-params`` overrides, ``--env-kwargs``; see ``python -m sb3_dacmp.zoo --help``. The project's own
training command, with its run folders, exact resume and evaluations, is ``python -m sb3_dacmp.train``.

rl-zoo3 rejects an unknown ``--algo`` before it imports any ``--gym-packages``, so the package
adds its algorithm to the zoo's table itself and then hands over to the zoo's own entry point
(the pattern the zoo documents for SBX) — the zoo is used, not forked. Registering also makes
``SpaceManipulator-v0`` known (importing ``envs``) and lets the zoo build the batched
:class:`~envs.space_manipulator.vec_env.SpaceManipulatorVecEnv` in place of ``n_envs`` copies of
the single env (``DummyVecEnv``), which is what makes zoo training fast.
"""

from __future__ import annotations

import sys

import envs  # noqa: F401  (registers SpaceManipulator-v0)
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

from .dual_ppo import DualPPO
from .optional import require

ALGO_NAME = "dualppo"
# The paper's learning baselines (Table 2), each with its YAML in zoo_configs/: RTPC, RTPC-9D and
# the single-agent PPO are DualPPO with one agent on a single-agent view of the env; TD3 is SB3's
# with the paper's separate critic learning rate.
BASELINE_ALGOS = {"rtpc": "DualPPO", "rtpc9d": "DualPPO", "sappo": "DualPPO", "td3split": "SplitTD3"}


def register() -> None:
    """Add ``dualppo`` to rl-zoo3 and make the zoo batch ``SpaceManipulator-v0`` envs."""
    rl_zoo3 = require("rl_zoo3", "zoo")
    from rl_zoo3.exp_manager import ExperimentManager

    from .baselines import SplitTD3

    rl_zoo3.ALGOS[ALGO_NAME] = DualPPO  # the same dict as rl_zoo3.utils.ALGOS, read by train/enjoy
    for name, cls in BASELINE_ALGOS.items():
        rl_zoo3.ALGOS[name] = {"DualPPO": DualPPO, "SplitTD3": SplitTD3}[cls]
    # Tuning (`-optimize`): a sampler per algorithm name, as the zoo has for its own
    from rl_zoo3 import hyperparams_opt

    hyperparams_opt.HYPERPARAMS_SAMPLER[ALGO_NAME] = sample_dualppo_params
    for name, cls in BASELINE_ALGOS.items():
        hyperparams_opt.HYPERPARAMS_SAMPLER[name] = sample_dualppo_params if cls == "DualPPO" else hyperparams_opt.sample_td3_params
    # The zoo builds envs with make_vec_env(..., vec_env_cls=...); this class keeps DummyVecEnv
    # for every other env id.
    ExperimentManager.default_vec_env_cls = SpaceManipulatorVecEnv.from_env_fns
    _eval_env_as_training_env(ExperimentManager)


def _eval_env_as_training_env(manager_cls) -> None:
    """Build the zoo's evaluation envs (``--eval-freq``, ``-optimize``) with the training env's
    keywords when ``--eval-env-kwargs`` is not given — the zoo's stated default (rl-baselines3-zoo
    PR #406), which its code applies only to ``--env-kwargs`` from the command line, not to
    ``env_kwargs`` from the YAML: a config with ``goal_joint_obs: true`` got 41-D evaluation envs
    for its 47-D policy."""
    if getattr(manager_cls, "_sb3_dacmp_eval_kwargs", False):
        return
    original = manager_cls._preprocess_hyperparams

    def _preprocess_hyperparams(self, hyperparams):
        out = original(self, hyperparams)  # moves the YAML's env_kwargs into self.env_kwargs
        if self._eval_env_kwargs_args is None:
            self.eval_env_kwargs = dict(self.env_kwargs)
        return out

    manager_cls._preprocess_hyperparams = _preprocess_hyperparams
    manager_cls._sb3_dacmp_eval_kwargs = True


def sample_dualppo_params(trial, n_actions: int, n_envs: int, additional_args: dict) -> dict:
    """rl-zoo3 ``-optimize`` sampler for DualPPO (and the baselines built on it): the learner's
    own knobs around the paper's values — actor and critic learning rates, PPO clip, epochs,
    gamma, lambda, the initial exploration sigma and, where guided, the guidance span k_g. The
    buffer (n_steps x n_envs) and minibatch size stay the config's, so C and N remain the paper's."""
    lr = trial.suggest_float("learning_rate", 3e-5, 1e-3, log=True)
    critic_lr = trial.suggest_float("critic_learning_rate", 3e-5, 1e-3, log=True)
    one_minus_gamma = trial.suggest_float("one_minus_gamma", 0.01, 0.1, log=True)
    one_minus_lambda = trial.suggest_float("one_minus_gae_lambda", 0.01, 0.2, log=True)
    clip_range = trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3])
    n_epochs = trial.suggest_categorical("n_epochs", [3, 5, 9, 15])
    log_std_init = trial.suggest_float("log_std_init", -2.0, 0.0)
    k_g = trial.suggest_categorical("k_g", [5, 10, 15, 30])
    trial.set_user_attr("gamma", 1 - one_minus_gamma)
    trial.set_user_attr("gae_lambda", 1 - one_minus_lambda)
    return {"learning_rate": lr, "critic_learning_rate": critic_lr, "gamma": 1 - one_minus_gamma,
            "gae_lambda": 1 - one_minus_lambda, "clip_range": clip_range, "n_epochs": n_epochs, "k_g": k_g,
            "policy_kwargs": {"log_std_init": log_std_init}}


def main() -> None:
    """rl-zoo3's ``train`` with this package's algorithms registered."""
    register()
    from rl_zoo3.train import train

    train()


if __name__ == "__main__":
    sys.exit(main())
