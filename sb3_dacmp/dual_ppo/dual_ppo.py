"""``DualPPO``: one PPO learner per agent sharing one environment, with prior-policy guidance.

The paper's method (sections 3.1–3.3, Appendix B): fill a buffer of C = ``n_steps * n_envs``
transitions, with TESG choosing per env and timestep whether the agents' or the expert's
actions are executed; then for each agent run ``n_epochs`` passes of ``C / batch_size``
minibatch updates of the clipped objective (paper: 9 x 10 = 90 gradient steps, minibatch
8 000, C = 80 000); flush. Each agent has its own critic, its own GAE (gamma, lambda) on its
own reward (``info["rewards"][agent]``), and bootstraps timeouts with its own critic.

This file is the N-agent PPO loop: rollout, GAE, update, save / load / resume. Guidance (TESG,
linear blending), the residual prior, the shield, hindsight relabelling, imitation terms, cost
constraints, reward scaling and σ schedules are plug-ins (:mod:`.plugins`, one module each), built
from the keywords in :meth:`DualPPO._setup_model` and called at fixed points of the loop.
"""

from __future__ import annotations

import contextlib
import io
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple, Type, Union

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.type_aliases import GymEnv, RolloutBufferSamples, Schedule
from stable_baselines3.common.utils import FloatSchedule, explained_variance
from stable_baselines3.common.vec_env import VecEnv, VecMonitor, is_vecenv_wrapped
from torch.nn import functional as F

from ..checks import check_int
from ..experts.base import ExpertPolicy
from . import env_interface as envio
from . import persistence
from .costs import CostConstraints, setup_multipliers, store_costs
from .guidance import ExpertGuidance, Guidance, GuidanceSchedule, build_expert, check_guidance_mode, store_guidance
from .imitation import BehaviourCloning, DemonstrationTerm, store_imitation, wants_demos
from .options import (PAPER_UPDATES, bf16_is_fast, check_ppo_numbers, check_update_args, old_log_prob,  # noqa: F401
                      resolve_train_precision, set_precision, view_spec_of)
from .plugins import AgentBatch, Rollout, hooked
from .policies import DualAgentPolicy
from .relabelling import Relabelling, make_relabeller, store_relabelling
from .residual import Residual, residual_actions, store_residual
from .scaling import RewardScaling, reward_scale, store_scaling
from .shielding import Shield, store_shield
from .sigma import SigmaSchedule, model_sigma_at, set_sigma, store_sigma

#: the plug-ins in the order the loop calls them (each module's ``build(model)`` returns one or None)
PLUGINS = (SigmaSchedule, ExpertGuidance, Shield, Residual, Relabelling, BehaviourCloning, CostConstraints, RewardScaling,
           DemonstrationTerm)


class DualPPO(OnPolicyAlgorithm):
    """Dual-agent PPO with TESG prior guidance (see module docstring).

    The paper's hyperparameters (Appendix A, Table A.1) first, then guidance and relabelling, then
    the options beyond the paper, each documented in its plug-in's module.

    :param policy: ``"DualAgentPolicy"`` or the class
    :param env: a vector env or env (id) with Dict observation and action spaces, one entry per agent
    :param learning_rate: actor learning rate (schedule allowed); paper 2e-4
    :param critic_learning_rate: critic learning rate (schedule allowed); paper 1e-4
    :param n_steps: steps per env per rollout; default ``buffer_size / n_envs`` (rounded up)
    :param batch_size: minibatch size N; default C / 10 (the paper's N = 8 000 for C = 80 000)
    :param buffer_size: the rollout buffer C = n_steps * n_envs when ``n_steps`` is not given (paper 80 000)
    :param n_epochs: passes over the buffer per update; default 9 (9 x 10 = the paper's 90 gradient steps)
    :param gamma: discount factor (paper 0.96)
    :param gae_lambda: GAE lambda (paper 0.95)
    :param clip_range: PPO clip epsilon (schedule allowed; paper 0.1)
    :param normalize_advantage: normalise each minibatch's advantages (SB3's True)
    :param ent_coef: entropy coefficient (paper 0)
    :param vf_coef: value-loss coefficient (SB3's 0.5)
    :param max_grad_norm: gradient-norm clip (SB3's 0.5; see ``grad_clip``)
    :param guidance: ``"tesg"``, ``"linear"`` or ``"none"`` (:mod:`sb3_dacmp.dual_ppo.guidance`); default
        None: TESG when an expert is given or the env declares one, else none with a warning
    :param expert: an ExpertPolicy, its config ``{"class": ..., "kwargs": ...}`` or class path, or
        None: the expert the env declares (the paper's RRT*+PID)
    :param k_g: guidance updates (paper 15)
    :param guidance_p0: TESG's p(k) = p0 + span k / k_g at update 0 (paper 0.3)
    :param guidance_span: its rise over the ``k_g`` updates (paper 0.5)
    :param guidance_agents: the agents the guidance may replace (default: the expert's)
    :param her_updates: hindsight relabelling in the first ``her_updates`` updates (paper 70; 0 disables)
    :param relabeller: ``"auto"`` (the env's), None or a relabeller (:mod:`sb3_dacmp.dual_ppo.relabelling`)
    :param her_minibatches: ``"fixed"`` or ``"extra"``: how relabelled samples enter the epochs
    :param grad_clip: ``"joint"`` (SB3: one norm clip over actor and critic) or ``"separate"``
    :param gradient_steps: None or the minibatch steps per update (RTPC's K = 45); not with ``n_epochs``
    :param shield: an action filter on the executed actions (:mod:`sb3_dacmp.dual_ppo.shielding`)
    :param sigma_schedule: the agents' σ set by a schedule, not learned (:mod:`sb3_dacmp.dual_ppo.sigma`)
    :param reward_scaling: rewards divided by the running std of the return (:mod:`sb3_dacmp.dual_ppo.scaling`)
    :param train_precision: ``"auto"`` (bf16 where the device runs it natively, else fp32), ``"fp32"``
        or ``"bf16"`` (gradient steps under bf16 autocast; master weights, Adam's state, losses,
        ratios, advantages, targets fp32; rollout inference fp32; a model saved before: fp32)
    :param cost_constraints: PPO-Lagrangian constraints (:mod:`sb3_dacmp.dual_ppo.costs`)
    :param cost_info_key: the info entry holding the per-step costs
    :param bc_coef: behaviour cloning on TESG's expert steps (:mod:`sb3_dacmp.dual_ppo.imitation`)
    :param demonstrations: a demonstration set or its ``.npz`` for DAPG's term
    :param demo_coef: DAPG's demonstration weight
    :param demo_decay: its factor per update, in (0, 1]
    :param residual: a prior the agents learn a correction of (:mod:`sb3_dacmp.dual_ppo.residual`)
    :param stats_window_size: episodes over which the rollout/ statistics are averaged (SB3)
    :param tensorboard_log: TensorBoard log folder, or None (SB3)
    :param policy_kwargs: keywords of :class:`sb3_dacmp.DualAgentPolicy` (``agent_kwargs``: per agent)
    :param verbose: 0 quiet, 1 SB3's rollout and train tables (SB3)
    :param seed: seed of every random stream of the run: torch, NumPy, the env, the guidance
    :param device: torch device (default ``"cpu"``: these networks are small)
    """

    policy_aliases = {"DualAgentPolicy": DualAgentPolicy}
    policy: DualAgentPolicy

    def __init__(
        self,
        policy: Union[str, Type[DualAgentPolicy]],
        env: Union[GymEnv, str, None],
        # the paper's PPO (Table A.1)
        learning_rate: Union[float, Schedule] = 2e-4,
        critic_learning_rate: Union[float, Schedule] = 1e-4,
        n_steps: Optional[int] = None,
        batch_size: Optional[int] = None,
        buffer_size: int = 80_000,
        n_epochs: Optional[int] = None,
        gamma: float = 0.96,
        gae_lambda: float = 0.95,
        clip_range: Union[float, Schedule] = 0.1,
        normalize_advantage: bool = True,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        # the paper's guidance and relabelling
        guidance: Optional[str] = None,
        expert: Union[ExpertPolicy, Dict[str, Any], str, None] = None,
        k_g: int = 15,
        guidance_p0: float = 0.3,
        guidance_span: float = 0.5,
        guidance_agents: Optional[Sequence[str]] = None,
        her_updates: int = 70,
        relabeller: Any = "auto",
        her_minibatches: str = "fixed",
        # beyond the paper
        grad_clip: str = "joint",
        gradient_steps: Optional[int] = None,
        shield: Any = None,
        sigma_schedule: Optional[Dict[str, Any]] = None,
        reward_scaling: bool = False,
        train_precision: str = "auto",
        cost_constraints: Optional[Dict[str, Dict[str, Any]]] = None,
        cost_info_key: str = "costs",
        bc_coef: Union[float, Dict[str, float]] = 0.0,
        demonstrations: Any = None,
        demo_coef: Union[float, Dict[str, float]] = 0.0,
        demo_decay: float = 1.0,
        residual: Union[ExpertPolicy, Dict[str, Any], str, None] = None,
        # SB3's
        stats_window_size: int = 100,
        tensorboard_log: Optional[str] = None,
        policy_kwargs: Optional[Dict[str, Any]] = None,
        verbose: int = 0,
        seed: Optional[int] = None,
        device: Union[th.device, str] = "cpu",
        _init_setup_model: bool = True,
    ):
        check_guidance_mode(guidance)
        check_int("buffer_size", buffer_size, minimum=1, note="the rollout buffer C")
        if isinstance(env, VecEnv):
            envio.check_env(env)
        if env is not None and isinstance(env, VecEnv) and not is_vecenv_wrapped(env, VecMonitor):
            env = VecMonitor(env)
        super().__init__(policy, env, learning_rate=learning_rate, n_steps=1 if n_steps is None else n_steps, gamma=gamma,
                         gae_lambda=gae_lambda, ent_coef=ent_coef, vf_coef=vf_coef, max_grad_norm=max_grad_norm, use_sde=False,
                         sde_sample_freq=-1, stats_window_size=stats_window_size, tensorboard_log=tensorboard_log,
                         policy_kwargs=policy_kwargs, verbose=verbose, device=device, seed=seed, _init_setup_model=False,
                         supported_action_spaces=(spaces.Dict,))
        check_ppo_numbers(gamma, gae_lambda, clip_range)
        self.critic_learning_rate = critic_learning_rate
        self.buffer_size = int(buffer_size)
        if n_steps is None and self.env is not None:
            self.n_steps = -(-self.buffer_size // self.n_envs)  # paper C whatever the env count
        if batch_size is None and self.env is not None:
            batch_size = max(1, (self.n_steps * self.n_envs) // 10)  # 10 minibatches per epoch
        self.batch_size = batch_size
        self.n_epochs, self.gradient_steps, self.grad_clip, self.train_precision = check_update_args(
            n_epochs, gradient_steps, grad_clip, train_precision)
        self.clip_range, self.normalize_advantage = clip_range, normalize_advantage
        # each feature's keywords, checked as far as they can be before the agents are known
        store_relabelling(self, her_updates, relabeller, her_minibatches)
        guidance = store_residual(self, residual, guidance, shield)
        store_guidance(self, guidance, expert, k_g, guidance_p0, guidance_span, guidance_agents)
        store_shield(self, shield)
        store_sigma(self, sigma_schedule, policy_kwargs)
        store_scaling(self, reward_scaling)
        store_costs(self, cost_constraints, cost_info_key)
        store_imitation(self, bc_coef, demonstrations, demo_coef, demo_decay)
        self.n_updates_done = 0  # k of Eq. (24): completed updates
        self.view_spec = view_spec_of(self.env)  # a single-agent view (baselines): evaluation rebuilds it
        self.env_options = envio.read_env_options(self.env)  # what the model depends on beyond its spaces: evaluation's defaults
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        sizes = (("n_steps", self.n_steps), ("batch_size", self.batch_size))
        sizes += (("n_epochs", self.n_epochs),) if self.gradient_steps is None else ()
        for name, v in sizes:
            check_int(name, v, minimum=1)
        if self.env is not None and self.batch_size > self.n_steps * self.n_envs:
            raise ValueError(f"batch_size ({self.batch_size}) must not exceed the buffer n_steps * n_envs ({self.n_steps * self.n_envs})")
        self._setup_lr_schedule()
        self.critic_lr_schedule = FloatSchedule(self.critic_learning_rate)
        self.clip_range_schedule = FloatSchedule(self.clip_range)
        self.set_random_seed(self.seed)
        envio.fill_net_arch(self)
        self.policy = self.policy_class(self.observation_space, self.action_space, self.lr_schedule,
                                        critic_lr_schedule=self.critic_lr_schedule, **self.policy_kwargs).to(self.device)
        self.agents = self.policy.agents
        setup_multipliers(self)
        self.rollout_buffer = {
            a: RolloutBuffer(  # what the agent's networks read: its observation, or the joint one for a central critic
                self.n_steps, self.policy.input_space(a) if hasattr(self.policy, "input_space") else self.observation_space[a],
                self.action_space[a], device=self.device, gamma=self.gamma, gae_lambda=self.gae_lambda, n_envs=self.n_envs)
            for a in self.agents
        }
        self.guidance = Guidance(self.guidance_mode, GuidanceSchedule(self.k_g, self.guidance_p0, self.guidance_span), self.guidance_agents)
        build_expert(self)
        if getattr(self, "_guidance_rng", None) is None:  # load() brings the saved generator
            self._guidance_rng = np.random.default_rng(self.seed)
        self._expert_infos: Optional[List[Dict[str, Any]]] = None  # what each env's last step (or reset) said
        # envs whose running episode began without an expert reset (guidance: a guided rollout resets them first)
        self._expert_stale: Optional[np.ndarray] = None
        self._expert_steps: Optional[np.ndarray] = None  # (n_steps, n_envs): the rollout's expert-executed steps (bc_coef)
        self.plugins = [p for p in (cls.build(self) for cls in PLUGINS) if p is not None]
        self._set_precision()

    def _hook(self, name: str, *args) -> None:  # call the plug-ins' hook ``name`` in their order
        for p in hooked(self.plugins, name):
            getattr(p, name)(self, *args)

    def _set_precision(self) -> None:  # (again after train_precision is changed, e.g. for fine-tuning)
        self._train_dtype = set_precision(self.train_precision, self.device, self.verbose)

    def _autocast(self):
        """The context of a gradient step's forward pass: bf16 autocast, or nothing (fp32)."""
        if self._train_dtype is None:
            return contextlib.nullcontext()
        return th.autocast(device_type=self.device.type, dtype=self._train_dtype)

    # the plug-ins' public methods (each function's own docstring says what it does)
    _old_log_prob = old_log_prob
    reward_scale = reward_scale
    sigma_at = model_sigma_at
    set_sigma = set_sigma
    residual_actions = residual_actions

    def set_env(self, env, force_reset: bool = True) -> None:
        envio.check_env(env)
        if isinstance(env, VecEnv) and not is_vecenv_wrapped(env, VecMonitor):
            env = VecMonitor(env)  # as __init__ does: rollout/ep_* need episode infos
        spec = view_spec_of(env)
        if spec != getattr(self, "view_spec", None):
            raise ValueError(f"the env's view {spec} differs from the one this model was trained on ({getattr(self, 'view_spec', None)})")
        super().set_env(env, force_reset)
        self.relabeller = make_relabeller(self)

    def _base_env(self) -> VecEnv:  # the task's own vector env, below generic wrappers
        return envio.base_env(self.env)

    # --- the rollout ---------------------------------------------------------------------
    def collect_rollouts(self, env: VecEnv, callback: BaseCallback, rollout_buffer, n_rollout_steps: int) -> bool:
        assert self._last_obs is not None, "No previous observation was provided"
        ro = Rollout(k=self.n_updates_done, n_steps=n_rollout_steps, n_envs=self.n_envs, timer=dict.fromkeys(("inference", "expert", "env"), 0.0))
        if self._expert_infos is None:  # first rollout after reset(): episodes just started
            self._expert_infos = [dict(i) for i in self._base_env().reset_infos]
            ro.fresh = True
        self._hook("rollout_start", ro)
        self.policy.set_training_mode(False)
        for buf in rollout_buffer.values():
            buf.reset()
        callback.on_rollout_start()
        episodes, terms = [], {}
        # timeout bootstraps, in the critic's units: added to the rewards once they are scaled
        boot = {a: np.zeros((n_rollout_steps, self.n_envs), np.float32) for a in self.agents}
        # the task's env may take the batch of actions as arrays (the wrappers between pass them on)
        action_batch = getattr(self._base_env(), "accepts_action_batch", False) is True
        while ro.t < n_rollout_steps:
            obs_t, actions, values, log_probs, env_actions = self._act(ro, action_batch)
            executed = ro.executed
            t2 = time.perf_counter()
            new_obs, env_rewards, dones, infos = env.step(env_actions)
            ro.timer["env"] += time.perf_counter() - t2
            if not getattr(self, "_reward_checked", False):
                self._reward_checked = True
                envio.check_scalar_reward(env_rewards, infos)
            raw = ro.raw
            ro.infos, ro.dones = infos, dones
            self._hook("stepped", ro)
            self.num_timesteps += self.n_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            ro.rewards = {a: np.array([info["rewards"][a] for info in infos], dtype=np.float32) for a in self.agents}
            self._hook("rewards", ro)
            done_idx = np.flatnonzero(dones)
            self._step_records(infos, done_idx, terms, episodes, boot, ro.t)
            # TESG trains on the executed action (the agent's or the expert's, Eq. 23); linear
            # blending (Eq. 22) executes the blend but trains the agent on its own output a_theta.
            stored = actions if ro.store_own else executed
            for a in self.agents:
                rollout_buffer[a].add(obs_t[a].cpu().numpy(), stored[a], ro.rewards[a], self._last_episode_starts, values[a], log_probs[a])
            self._last_obs = new_obs
            self._last_episode_starts = dones
            self._expert_infos = list(infos)  # what the next step's experts and filters read
            if len(done_idx):  # new episodes start from their reset info
                resets = self._base_env().reset_infos
                for i in done_idx:
                    self._expert_infos[i] = resets[i]
                self._hook("episodes_began", ro, done_idx, resets)
            ro.t += 1
        self._finish_rollout(ro, rollout_buffer, boot, new_obs, dones, episodes, terms)
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _act(self, ro: Rollout, action_batch: bool):
        """The agents' actions; the plug-ins' choice of what is executed (its log-probabilities
        recomputed where it is trained on) and of what the env receives, in the env's form."""
        t0 = time.perf_counter()
        ro.raw = raw = self._last_obs
        self.policy.update_normalizers(raw)
        with th.inference_mode():
            obs_t = self.policy.agent_obs(raw)
            actions_t, values, log_probs = self.policy(obs_t)
        actions = {a: v.cpu().numpy() for a, v in actions_t.items()}
        ro.obs_t, ro.actions, ro.executed, ro.share = obs_t, actions, actions, np.zeros(self.n_envs)
        ro.timer["inference"] += time.perf_counter() - t0
        self._hook("choose", ro)
        if not ro.store_own:  # the executed action is trained on: its log-probability under the current policy
            with th.inference_mode():
                for a, act in ro.executed.items():
                    if act is not actions[a]:
                        _, log_probs[a], _ = self.policy.evaluate_actions(a, obs_t[a], th.as_tensor(act, device=self.device).float())
        ro.shares.append(ro.share.mean())
        self._hook("executed", ro)
        ro.sent = ro.executed
        self._hook("send", ro)
        low, high = {a: self.action_space[a].low for a in self.agents}, {a: self.action_space[a].high for a in self.agents}
        if action_batch:  # the env takes the arrays themselves
            env_actions = {a: np.clip(ro.sent[a], low[a], high[a]) for a in self.agents}
        else:  # SB3's form: one action dict per env
            env_actions = [{a: np.clip(ro.sent[a][i], low[a], high[a]) for a in self.agents} for i in range(self.n_envs)]
        return obs_t, actions, values, log_probs, env_actions

    def _step_records(self, infos, done_idx, terms, episodes, boot, t: int) -> None:
        """The step's reward terms, finished episodes' metrics and timeout bootstraps γ V(s_T)."""
        for info in infos:
            for a, tt in info.get("reward_terms", {}).items():
                for name, v in tt.items():
                    terms.setdefault(f"{a}/{name}", []).append(v)
        for i in done_idx:
            info = infos[i]
            if "episode_metrics" in info:
                episodes.append(info["episode_metrics"])
            if info.get("terminal_observation") is not None and info.get("TimeLimit.truncated", False):
                term = self.policy.agent_obs({a: np.asarray(info["terminal_observation"][a])[None] for a in self.agents})
                with th.inference_mode():
                    for a in self.agents:
                        boot[a][t, i] += self.gamma * float(self.policy.predict_values(a, term[a])[0, 0])

    def _finish_rollout(self, ro, rollout_buffer, boot, new_obs, dones, episodes, terms) -> None:
        """Scale the rewards, add the bootstraps, GAE per agent; the plug-ins' end; the statistics."""
        ro.scales = {a: self.reward_scale(a) for a in self.agents}  # one per rollout (1.0 without scaling)
        for a in self.agents:  # in float32, as adding the bootstrap at each step was
            buf = rollout_buffer[a]
            buf.rewards[:] = (buf.rewards / np.float32(ro.scales[a]) + boot[a]).astype(np.float32)
        with th.inference_mode():
            last = self.policy.agent_obs(new_obs)
            for a in self.agents:
                rollout_buffer[a].compute_returns_and_advantage(last_values=self.policy.predict_values(a, last[a]), dones=dones)
        self._hook("rollout_end", ro)
        # the latest rollout's guidance and episode statistics, also after the logger has dumped them
        self.rollout_stats = {"update": ro.k, "p": self.guidance.schedule(ro.k) if self.guidance_mode != "none" else 1.0,
                              "expert_fraction": float(np.mean(ro.shares)), "episodes": len(episodes), "her_episodes": 0}
        episode_stats = {}
        if episodes:  # the env's own aggregate of its episodes (the paper's metrics, for the spacecraft)
            episode_stats = {k: v for k, v in envio.aggregate_episodes(self.env)(episodes).items() if k != "episodes"}
        self.rollout_stats.update(episode_stats)
        self.rollout_stats.update(ro.stats)
        self.logger.record("guidance/p", self.rollout_stats["p"])
        self.logger.record("guidance/expert_fraction", self.rollout_stats["expert_fraction"])
        self.timings = {f"rollout_{k}_s": v for k, v in ro.timer.items()}
        for name, v in ro.timer.items():
            self.logger.record(f"time/{name}_s", v)
        for key, value in episode_stats.items():
            self.logger.record(f"rollout/{key}", value)
        for name, vals in terms.items():
            self.logger.record(f"reward/{name}", float(np.mean(vals)))

    # --- the update ----------------------------------------------------------------------
    def train(self) -> None:
        t0 = time.perf_counter()
        self.timings = dict(getattr(self, "timings", {}))
        self.policy.set_training_mode(True)
        self._update_learning_rate(list(self.policy.optimizers().values()))
        clip_range = self.clip_range_schedule(self._current_progress_remaining)
        if not clip_range > 0:
            raise ValueError(f"the clip_range schedule gave {clip_range!r} at progress {self._current_progress_remaining:.3f}; "
                             "PPO's clip epsilon must be > 0")
        for agent in self.agents:
            self._train_agent(agent, clip_range)
        self.n_updates_done += 1
        self._n_updates += self.gradient_steps or self.n_epochs
        self.logger.record("train/n_updates", self.n_updates_done, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        self.timings = dict(getattr(self, "timings", {}), update_s=time.perf_counter() - t0)
        self.logger.record("time/update_s", self.timings["update_s"])

    def _update_learning_rate(self, optimizers) -> None:
        actor, critic = self.lr_schedule(self._current_progress_remaining), self.critic_lr_schedule(self._current_progress_remaining)
        self.logger.record("train/learning_rate", actor)
        self.logger.record("train/critic_lr", critic)
        for opt in optimizers:
            for group in opt.param_groups:
                group["lr"] = critic if group.get("name") == "critic" else actor

    def _agent_batch(self, agent: str) -> AgentBatch:
        """Agent ``agent``'s data for the update: its buffer, flattened and shuffled, as the plug-ins leave it."""
        buf: RolloutBuffer = self.rollout_buffer[agent]
        self._hook("before_buffer", agent)
        data = next(buf.get(None))._asdict()  # the whole buffer, flattened and shuffled
        batch = AgentBatch(data=data, real=len(data["actions"]), size=self.batch_size)
        self._hook("agent_batch", agent, batch)
        if self._train_dtype is not None:
            batch.data["old_log_prob"] = self._old_log_prob(agent, batch.data["observations"], batch.data["actions"], batch.size)
        return batch

    def _train_agent(self, agent: str, clip_range: float) -> None:
        opt = self.policy.policies[agent].optimizer
        params = list(self.policy.policies[agent].parameters())
        # "separate": each parameter group (actor, critic) clipped on its own
        clip_sets = [g["params"] for g in opt.param_groups] if self.grad_clip == "separate" else [params]
        log = {k: [] for k in ("policy_loss", "value_loss", "entropy_loss", "clip_frac", "approx_kl")}
        grad_norms = {g.get("name", str(k)): [] for k, g in enumerate(opt.param_groups)}  # before clipping
        batch = self._agent_batch(agent)
        losses = hooked(self.plugins, "loss")
        n = len(batch.data["actions"])
        first_ratio_dev = None
        steps_left = self.gradient_steps or self.n_epochs * -(-n // batch.size)
        self.timings[f"gradient_steps_{agent}"] = steps_left  # with relabelled data: more than K
        self.timings[f"minibatch_{agent}"] = batch.size  # with relabelled data and "fixed": above batch_size
        while steps_left > 0:
            perm = th.as_tensor(np.random.permutation(n), device=self.device)
            for start in range(0, n, batch.size):
                if steps_left == 0:
                    break
                steps_left -= 1
                idx = perm[start : start + batch.size]
                data = RolloutBufferSamples(**{key: v[idx] for key, v in batch.data.items()})
                loss, ratio, log_prob = self._ppo_loss(agent, data, clip_range, log)
                if first_ratio_dev is None:  # parameters still the rollout's: ratio 1 up to rounding
                    first_ratio_dev = float(th.max(th.abs(ratio.detach() - 1)))
                for p in losses:
                    term = p.loss(self, agent, batch, idx, data)
                    if term is not None:
                        loss = loss + term
                opt.zero_grad()
                loss.backward()
                for k, g in enumerate(opt.param_groups):
                    grads = [q.grad for q in g["params"] if q.grad is not None]
                    if grads:
                        grad_norms[g.get("name", str(k))].append(th.nn.utils.get_total_norm(grads).item())
                for group in clip_sets:
                    th.nn.utils.clip_grad_norm_(group, self.max_grad_norm)
                opt.step()
                with th.no_grad():
                    log_ratio = log_prob - data.old_log_prob
                    log["approx_kl"].append(th.mean((th.exp(log_ratio) - 1) - log_ratio).item())
                log["clip_frac"].append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
        self._log_agent(agent, log, grad_norms, first_ratio_dev)

    def _ppo_loss(self, agent: str, data, clip_range: float, log: Dict[str, list]):
        """The clipped surrogate, the value loss and the entropy term of one minibatch (in fp32)."""
        with self._autocast():
            values, log_prob, entropy = self.policy.evaluate_actions(agent, data.observations, data.actions)
        # the loss and everything PPO's clip reads in fp32 (casts are no-ops without autocast)
        values, log_prob = values.float().flatten(), log_prob.float()
        entropy = entropy.float() if entropy is not None else None
        adv = data.advantages
        if self.normalize_advantage and len(adv) > 1:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        ratio = th.exp(log_prob - data.old_log_prob)
        policy_loss = -th.min(adv * ratio, adv * th.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()
        value_loss = F.mse_loss(data.returns, values)
        entropy_loss = -th.mean(entropy) if entropy is not None else -th.mean(-log_prob)
        log["policy_loss"].append(policy_loss.item())
        log["value_loss"].append(value_loss.item())
        log["entropy_loss"].append(entropy_loss.item())
        return policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss, ratio, log_prob

    def _log_agent(self, agent: str, log: Dict[str, list], grad_norms: Dict[str, list], first_ratio_dev) -> None:
        buf = self.rollout_buffer[agent]
        p = f"train/{agent}"
        self.timings[f"first_ratio_dev_{agent}"] = first_ratio_dev
        self.logger.record(f"{p}/first_ratio_dev", first_ratio_dev)
        self.logger.record(f"{p}/policy_loss", float(np.mean(log["policy_loss"])))
        self.logger.record(f"{p}/value_loss", float(np.mean(log["value_loss"])))
        self.logger.record(f"{p}/entropy", float(-np.mean(log["entropy_loss"])))
        self.logger.record(f"{p}/approx_kl", float(np.mean(log["approx_kl"])))
        self.logger.record(f"{p}/clip_frac", float(np.mean(log["clip_frac"])))
        self.logger.record(f"{p}/explained_var", float(explained_variance(buf.values.flatten(), buf.returns.flatten())))
        self._hook("agent_end", agent, p)
        self.logger.record(f"{p}/gradient_steps", self.timings[f"gradient_steps_{agent}"])
        self.logger.record(f"{p}/minibatch", self.timings[f"minibatch_{agent}"])
        self.logger.record(f"{p}/std", float(th.exp(self.policy.policies[agent].log_std).mean().item()))
        for name, vals in grad_norms.items():  # e.g. train/base/actor_grad_norm: what the max_grad_norm clip acts on
            if vals:
                self.logger.record(f"{p}/{name}_grad_norm", float(np.mean(vals)))

    # --- save, load, exact resume, predict, learn ----------------------------------------
    def save(self, path, exclude=None, include=None) -> None:
        """SB3's ``save``, with the in-flight state of the run added
        (``persistence.in_flight_state``) so that ``DualPPO.load(path, env, resume=True)``
        continues it exactly; every member deflated."""
        self._resume_state = persistence.in_flight_state(self)
        try:
            raw = io.BytesIO()
            super().save(raw, exclude=exclude, include=include)
        finally:
            del self._resume_state
        persistence.write_deflated(raw, path)

    def _excluded_save_params(self) -> List[str]:
        # saved besides SB3's: _guidance_rng, _relabeller_arg (a custom relabeller is pickled), _resume_state
        return super()._excluded_save_params() + [
            "expert", "_expert_instance", "guidance", "_expert_infos", "_expert_stale", "timings", "_reward_checked", "relabeller",
            "_her_data", "_lenient_expert", "rollout_stats", "_train_dtype", "_legacy_options", "_sigma_plan", "_bc", "_expert_steps",
            "demonstrations", "_demos", "residual_expert", "_residual_instance", "plugins"]

    def _get_torch_save_params(self) -> Tuple[List[str], List[str]]:
        return ["policy"] + [f"policy.policies.{a}.optimizer" for a in self.policy.agents], []

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """One action dict for one observation; a list of dicts for a batch. A residual model
        refuses: its actions need the prior, which needs the env's infos —
        ``sb3_dacmp.evaluation.ModelActor`` (what ``evaluate_model`` and the replay use) or
        :meth:`residual_actions` add it; ``model.policy.predict`` gives the corrections alone."""
        if getattr(self, "residual_config", None) is not None:
            raise ValueError("this is a residual model: predict() would return its corrections without the prior they "
                             "correct; use sb3_dacmp.evaluation.ModelActor(model, n_envs) with the env's infos (as "
                             "evaluate_model does), model.residual_actions(actions, infos), or model.policy.predict for "
                             "the corrections alone (SB3's EvalCallback: pass --eval-freq -1 to the zoo; the config's "
                             "PaperMetricsCallback evaluates with the prior)")
        return self.policy.predict(observation, state, episode_start, deterministic)

    @classmethod
    def load(cls, path, env=None, device="auto", custom_objects=None, print_system_info=False, force_reset=True,
             expert: Optional[ExpertPolicy] = None, resume: bool = False, residual: Optional[ExpertPolicy] = None, **kwargs):
        """SB3's ``load``; ``expert=`` (``residual=``) supplies the expert (the residual prior), an
        ExpertPolicy, instead of rebuilding the saved one from its class path; an expert that
        cannot be rebuilt only warns (prediction and evaluation do not need it).

        ``resume=True`` continues the saved run exactly: the env (built with the same arguments)
        is put back in the saved state, with its episodes in flight, and so are the expert's
        plans and the random streams; then ``model.learn(remaining, reset_num_timesteps=False)``
        goes on as if the run had never stopped. Without it the env is reset on the next ``learn``."""
        if not isinstance(resume, bool):
            raise ValueError(f"resume must be True or False, got {resume!r}")
        saved = persistence.saved_keys(path)
        kwargs = persistence.load_kwargs(cls, path, saved, kwargs, expert=expert, residual=residual)
        model = super().load(path, env=env, device=device, custom_objects=custom_objects,
                             print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        if env is not None and view_spec_of(model.env) != getattr(model, "view_spec", None):
            raise ValueError(f"the env's view {view_spec_of(model.env)} differs from the one this model was trained on "
                             f"({getattr(model, 'view_spec', None)}); wrap the env in envs.wrappers.AgentView(venv, **model.view_spec)")
        if "env_options" not in saved:  # saved before DualPPO recorded them: unknown, not the env passed here
            model.env_options = None
        if resume:
            persistence.resume(model)
        else:
            model.__dict__.pop("_resume_state", None)
        return model

    def learn(self, total_timesteps: Optional[int] = None, callback=None, log_interval: int = 1, tb_log_name: str = "DualPPO",
              reset_num_timesteps: bool = True, progress_bar: bool = False):
        """SB3's ``learn``; ``total_timesteps`` defaults to the paper's budget, ``PAPER_UPDATES`` (150)
        updates of this model's buffer C = ``n_steps * n_envs`` (12 M steps for C = 80 000: the
        paper's M T = 2.4e5 episodes x 50 steps)."""
        if total_timesteps is None:
            total_timesteps = PAPER_UPDATES * self.n_steps * self.n_envs
        if wants_demos(self) and getattr(self, "_demos", None) is None:
            raise ValueError("this model trains with a demonstration term (demo_coef > 0) and was loaded without its "
                             "demonstrations: DualPPO.load(path, env=..., demonstrations=SET or its .npz path)")
        persistence.warn_legacy_options(self)
        if reset_num_timesteps or self._last_obs is None:  # the env is reset: episodes start anew
            self._expert_infos = None
            self._expert_stale = None
        super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)
        if log_interval is not None and self.logger.name_to_value:  # SB3 dumps before train(): flush the last update's train/*
            self.logger.dump(step=self.num_timesteps)
        return self
