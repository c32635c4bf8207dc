"""``SpaceManipulatorVecEnv``: the environment as a native Stable-Baselines3 ``VecEnv``.

The batch *is* the vector env: one :class:`~envs.space_manipulator.core.SpaceManipulatorCore`
of ``num_envs`` environments on one backend (no Python env object per environment). Spaces,
rewards, info keys, scenarios and metrics are those of ``SpaceManipulator-v0`` (same code).
With ``backend="momentum"`` (default) the physics is the batched momentum model; with
``backend="pybullet"`` it is one PyBullet client per env, stepped in this process.

SB3 conventions: actions are a list with one action dict per env (a dict of (num_envs, dim)
arrays is accepted too); finished episodes reset automatically, their last observation in
``info["terminal_observation"]`` and ``info["TimeLimit.truncated"] = True``; the new episode's
reset info is in ``reset_infos``. Env i is seeded with ``seed + i`` at the next ``reset()``, with
the same generator construction as Gymnasium, so env i of a seeded vector env replays
``SpaceManipulatorEnv().reset(seed=seed + i)`` on the same backend.
"""

from __future__ import annotations

import copy
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from . import task
from .core import ACTION_DIMS, AGENTS, SpaceManipulatorCore
from .env import ALGORITHM_DEFAULTS, check_scenario_kwargs, make_backend, make_spaces
from .layout import resolve_observation
from .robot import DEFAULT_PHYSICS_DT


class SpaceManipulatorVecEnv(VecEnv):
    """Batched ``SpaceManipulator-v0`` (see module docstring).

    :param num_envs: number of environments in the batch
    :param backend: ``"momentum"`` (default, fast) or ``"pybullet"``
    :param episode_steps: control steps per episode (50, 0.1 s each)
    :param physics_dt: physics step of the PyBullet backend, s (the momentum backend integrates
        each control step exactly in RK4 segments)
    :param actuation: ``"kinematic"`` (commanded joint velocities are realised) or ``"ur5"`` (the
        UR5's joint torque limits)
    :param workspace: (inner, outer) radius of the target hemisphere about the arm mount, m
    :param initial_joint_angles: the arm's joint angles at reset (default: the paper's)
    :param reward_config: a :class:`~envs.space_manipulator.task.RewardConfig`, its keywords, or
        ``"rtpc"`` (the predecessor's reward)
    :param max_target_tries: draws per reset to find a target with a collision-free IK solution
    :param observation: the groups appended to the paper's states (``layout.ObservationConfig``;
        see ``SpaceManipulatorEnv``); the six boolean keywords below are its legacy form
    :param goal_joint_obs: append q_goal − q to the manipulator's observation (beyond the paper)
    :param bus_obs: append the bus state to the manipulator's observation (beyond the paper)
    :param goal_choice: ``"nearest"``, ``"attitude"``, ``"attitude:T"`` or ``"attitude:T:R"``: how the goal configuration is picked (beyond
        the paper), as for :class:`~envs.space_manipulator.env.SpaceManipulatorEnv`
    :param target_pool: beyond the paper, off by default: draw targets from this pool, as for
        :class:`~envs.space_manipulator.env.SpaceManipulatorEnv`
    :param target_pool_episodes: the pool's episodes per env (None: all), as there
    :param coupling_obs: append the coupling term -I⁻¹H to the manipulator's observation (beyond the paper)
    :param forecast_obs: append the attitude forecast to the manipulator's observation (beyond the
        paper), as for :class:`~envs.space_manipulator.env.SpaceManipulatorEnv`
    :param base_forecast_obs: append it to the base agent's observation (beyond the paper), as there
    :param forecast_grad_obs: append the forecast's slope along each joint to the manipulator's
        observation (beyond the paper; needs ``goal_joint_obs`` and ``forecast_obs``), as there
    :param scenario_kwargs: the robustness scenario keywords (all off by default), as for
        :class:`~envs.space_manipulator.env.SpaceManipulatorEnv`
    """

    env_id = "SpaceManipulator-v0"  # the Gymnasium id these envs replay (default expert lookup)
    #: ``step`` also takes one dict of ``(num_envs, dim)`` arrays per agent instead of a list of
    #: per-env dicts (a learner that has the batch as arrays then skips building the list)
    accepts_action_batch = True

    def __init__(
        self,
        num_envs: int = 16,
        backend: str = "momentum",
        episode_steps: int = 50,
        physics_dt: float = DEFAULT_PHYSICS_DT,
        actuation: str = "kinematic",
        workspace=(0.25, 0.65),
        initial_joint_angles=None,
        reward_config=None,
        max_target_tries: int = 200,
        goal_joint_obs: bool = False,
        bus_obs: bool = False,
        goal_choice: str = "nearest",
        target_pool=None,
        target_pool_episodes: Optional[int] = None,
        coupling_obs: bool = False,
        forecast_obs: bool = False,
        base_forecast_obs: bool = False,
        forecast_grad_obs: bool = False,
        observation=None,
        **scenario_kwargs: Any,
    ):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        scenario = check_scenario_kwargs(scenario_kwargs, "SpaceManipulatorVecEnv")
        self.backend_name = backend
        self._backend = make_backend(backend, int(num_envs), physics_dt, actuation)
        obs = resolve_observation(observation, goal_joint_obs=goal_joint_obs, bus_obs=bus_obs, coupling_obs=coupling_obs,
                                  forecast_obs=forecast_obs, base_forecast_obs=base_forecast_obs,
                                  forecast_grad_obs=forecast_grad_obs).flags()
        goal_joint_obs, bus_obs, coupling_obs = obs["goal_joint_obs"], obs["bus_obs"], obs["coupling_obs"]
        forecast_obs, base_forecast_obs, forecast_grad_obs = obs["forecast_obs"], obs["base_forecast_obs"], obs["forecast_grad_obs"]
        self.core = SpaceManipulatorCore(
            self._backend, episode_steps, workspace, initial_joint_angles, reward_config, max_target_tries, scenario,
            goal_joint_obs, bus_obs, goal_choice, target_pool, target_pool_episodes, coupling_obs, forecast_obs,
            base_forecast_obs, forecast_grad_obs,
        )
        obs_space, act_space = make_spaces(goal_joint_obs, bus_obs, coupling_obs, forecast_obs, base_forecast_obs, forecast_grad_obs)
        self.render_mode = None  # no renderer here: render with the PyBullet env
        super().__init__(int(num_envs), obs_space, act_space)
        self.metadata = {**self.metadata, "sb3_dacmp": ALGORITHM_DEFAULTS}  # DualPPO's defaults for this env
        self._actions: Optional[Dict[str, np.ndarray]] = None
        self._started = False

    @property
    def model_options(self) -> dict:
        """What a model trained here depends on beyond its spaces (``SpaceManipulatorCore.model_options``)."""
        return self.core.model_options()

    @classmethod
    def from_env_fns(cls, env_fns, **vec_env_kwargs):
        """A ``vec_env_cls`` for SB3's ``make_vec_env`` (and rl-zoo3): one batched env in place of
        ``len(env_fns)`` copies of ``SpaceManipulator-v0``, built with the keywords the first
        env was made with (``env.spec.kwargs``). Anything else — another env, or one wrapped by
        more than a ``Monitor`` — goes to ``DummyVecEnv(env_fns)`` unchanged."""
        from gymnasium.wrappers import PassiveEnvChecker, OrderEnforcing
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv

        from .env import SpaceManipulatorEnv

        probe = env_fns[0]()
        layer = probe
        while not isinstance(layer, SpaceManipulatorEnv) and isinstance(layer, (Monitor, PassiveEnvChecker, OrderEnforcing)):
            layer = layer.env
        ours = isinstance(layer, SpaceManipulatorEnv) and layer.spec is not None
        kwargs = dict(layer.spec.kwargs) if ours else {}
        probe.close()
        if not ours:
            return DummyVecEnv(env_fns, **vec_env_kwargs)
        kwargs.pop("render_mode", None)
        kwargs.pop("render_size", None)
        kwargs.setdefault("backend", "momentum")
        return cls(len(env_fns), **kwargs)

    # ------------------------------------------------------------------------------------------
    def _rng(self, i: int) -> np.random.Generator:
        seed = self._seeds[i]
        if seed is None and self._started:
            return self.core.rngs[i]  # continue the env's own stream
        rng, _ = seeding.np_random(seed)
        return rng

    def set_episode_seeds(self, seed: Optional[int], first: int = 0) -> None:
        """Seed the episodes one by one (see ``SpaceManipulatorEnv.set_episode_seeds``): env i runs
        episodes ``first + i``, ``first + i + num_envs``, ... of ``seed``; None: SB3's scheme."""
        for i in range(self.num_envs):
            self.core.set_episode_seeds(i, seed, first + i, self.num_envs)

    def reset(self):
        idx = np.arange(self.num_envs)
        self.core.reset_envs(idx, [self._rng(i) for i in idx], [self._options[i] or None for i in idx])
        self._started = True
        self.core.refresh(idx)
        self.reset_infos = self.core.infos()
        self._reset_seeds()
        self._reset_options()
        return self._obs()

    def _obs(self) -> Dict[str, np.ndarray]:
        return {k: self.core.obs[k].copy() for k in AGENTS}

    def step_async(self, actions) -> None:
        self._actions = self._stack_actions(actions)

    def step_wait(self):
        if not self._started:
            raise RuntimeError("call reset() before step()")
        rewards, dones, infos = self.core.step(self._actions)
        obs = self._obs()
        done_idx = np.flatnonzero(dones)
        for i in done_idx:
            infos[i]["terminal_observation"] = {k: v[i].copy() for k, v in obs.items()}
            infos[i]["TimeLimit.truncated"] = True
        if len(done_idx):
            self.core.reset_envs(done_idx, [self._rng(i) for i in done_idx], [self._options[i] or None for i in done_idx])
            self.core.refresh(done_idx)
            fresh = self.core.infos()
            for i in done_idx:
                self.reset_infos[i] = fresh[i]
            obs = self._obs()
        return obs, rewards.astype(np.float32), dones.copy(), infos

    def _stack_actions(self, actions) -> Dict[str, np.ndarray]:
        """(num_envs, dim) arrays per agent from a list of dicts (or a dict of arrays), validated."""
        n = self.num_envs
        if isinstance(actions, Mapping):
            per_agent = {k: actions.get(k) for k in AGENTS}
            if set(actions) != set(AGENTS):
                raise ValueError(f"actions must be a list of {n} dicts with keys {list(AGENTS)}, or such a dict of arrays")
        else:
            if len(actions) != n or not all(isinstance(a, Mapping) and set(a) == set(AGENTS) for a in actions):
                raise ValueError(f"actions must be a list of {n} dicts with keys {list(AGENTS)} (one per env)")
            per_agent = {k: [a[k] for a in actions] for k in AGENTS}
        out = {}
        for k in AGENTS:
            try:
                arr = np.asarray(per_agent[k], dtype=float)
            except (TypeError, ValueError):
                raise ValueError(f"actions['{k}'] must be numbers in [-1, 1]") from None
            if arr.shape != (n, ACTION_DIMS[k]):
                raise ValueError(f"actions['{k}'] must have shape ({n}, {ACTION_DIMS[k]}), got {arr.shape}")
            bad = ~np.isfinite(arr).all(1) | (np.abs(arr) > 1.0 + 1e-6).any(1)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(f"action['{k}'] of env {i} must be finite and lie in [-1, 1], got {arr[i].tolist()}")
            out[k] = np.clip(arr, -1.0, 1.0)
        return out

    # ------------------------------------------------------------------------------------------
    _VEC_STATE = ("_seeds", "_options", "_started", "reset_infos", "_actions")

    def get_state(self) -> Dict[str, Any]:
        """Everything in flight (task state of every env, their generators, the physics), as
        plain picklable data: ``set_state`` on an env built with the same arguments continues
        exactly where this one is (the checkpoint of a resumable training run). The momentum
        backend only: PyBullet's solver state cannot be written out and read back exactly."""
        if not hasattr(self._backend, "get_state"):
            raise NotImplementedError(
                f"the {self.backend_name!r} backend's state cannot be saved; use backend='momentum' for resumable runs")
        core = {k: copy.deepcopy(v) for k, v in self.core.__dict__.items() if k != "backend"}
        vec = {k: copy.deepcopy(getattr(self, k, None)) for k in self._VEC_STATE}
        return {"num_envs": self.num_envs, "backend_name": self.backend_name, "core": core,
                "backend": self._backend.get_state(), "vec": vec}

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Restore a ``get_state`` dict (same number of envs and backend)."""
        if not hasattr(self._backend, "set_state"):
            raise NotImplementedError(f"the {self.backend_name!r} backend's state cannot be restored")
        if not isinstance(state, Mapping) or set(state) != {"num_envs", "backend_name", "core", "backend", "vec"}:
            raise ValueError("state must be a dict returned by SpaceManipulatorVecEnv.get_state()")
        if state["num_envs"] != self.num_envs or state["backend_name"] != self.backend_name:
            raise ValueError(f"state is of {state['num_envs']} {state['backend_name']!r} envs; "
                             f"this env has {self.num_envs} {self.backend_name!r} envs")
        history = dict(self.core.history)
        self.core.__dict__.update(copy.deepcopy(dict(state["core"])))
        for k, v in history.items():  # a checkpoint older than a diagnostic history (joint_stop): fresh zeros
            if k not in self.core.history:
                self.core.history[k] = np.zeros_like(v)
        self._backend.set_state(state["backend"])
        for k, v in state["vec"].items():
            setattr(self, k, copy.deepcopy(v))

    def close(self) -> None:
        self._backend.close()

    def get_images(self) -> Sequence[Optional[np.ndarray]]:
        return [None] * self.num_envs

    @staticmethod
    def aggregate_metrics(episodes):
        """The paper's metrics over episodes' ``info["episode_metrics"]`` records
        (``task.aggregate_metrics``): what DualPPO reports as its rollouts' ``rollout/<metric>``."""
        return task.aggregate_metrics(episodes)

    @property
    def relabeller(self):
        """Hindsight relabeller for these envs' manipulator episodes (``relabel.HindsightRelabeller``)."""
        return self.core.make_relabeller()

    def _indices(self, indices) -> List[int]:
        if indices is None:
            return list(range(self.num_envs))
        if isinstance(indices, int):
            return [indices]
        return list(indices)

    def get_attr(self, attr_name: str, indices=None) -> List[Any]:
        value = getattr(self.core, attr_name) if hasattr(self.core, attr_name) else getattr(self, attr_name)
        return [value for _ in self._indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        raise AttributeError(f"SpaceManipulatorVecEnv does not set per-env attributes ({attr_name!r}); build a new one")

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> List[Any]:
        raise AttributeError(f"SpaceManipulatorVecEnv has no per-env objects to call {method_name!r} on")

    def env_is_wrapped(self, wrapper_class, indices=None) -> List[bool]:
        return [False for _ in self._indices(indices)]
