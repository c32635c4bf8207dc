"""Single-agent views of ``SpaceManipulator-v0`` for the baselines of the paper's Table 2.

* :class:`JointAgentWrapper` — one agent for the whole system (RTPC-9D, single-agent PPO, the
  "w/o dual-agent" ablation): a 9-D action (6 joint velocities, then 3 bus torques) and the union
  of both agents' observations, 50-D: the 41-D manipulator observation followed by the base
  observation's entries that the manipulator's does not already hold (CRR_bus, 6, and the
  previous bus torque, 3). The reward is the env's, r_m + r_b.
* :class:`ManipulatorOnlyWrapper` — the manipulator agent alone (RTPC, TD3 baselines), the bus
  torque chosen by a controller from the step ``info`` (privileged state). Reward: r_m by default.

A bus controller is any object with ``reset(info)`` and ``__call__(info) -> action (3,)`` in the
env's normalised units ([-1, 1] = +-0.1 N m); :class:`ZeroTorque` is the free-floating default.
"""

from __future__ import annotations

import copy
import importlib
from typing import Any, Dict, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvWrapper

_BASE_EXTRA = np.r_[0:6, 12:15]  # base-observation entries not already in the manipulator's


class JointAgentWrapper(gym.Wrapper):
    """One agent, 9-D action, 50-D observation, summed reward."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        got = {a: getattr(env.observation_space[a], "shape", None) for a in ("manipulator", "base")}
        if got != {"manipulator": (41,), "base": (15,)}:
            raise ValueError(f"JointAgentWrapper takes the paper's observations (manipulator 41-D, base 15-D), got {got}: "
                             "build the env without the observation options beyond the paper")
        self.observation_space = spaces.Box(-np.inf, np.inf, (50,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (9,), np.float32)

    @staticmethod
    def flatten_observation(obs: Dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs["manipulator"], obs["base"][_BASE_EXTRA]]).astype(np.float32)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.flatten_observation(obs), info

    def step(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (9,):
            raise ValueError(f"action must have shape (9,) (6 joint velocities, 3 bus torques), got {a.shape}")
        obs, reward, terminated, truncated, info = self.env.step({"manipulator": a[:6], "base": a[6:]})
        return self.flatten_observation(obs), reward, terminated, truncated, info


class ZeroTorque:
    """Bus controller that applies no torque (free-floating bus)."""

    def reset(self, info: Dict[str, Any]) -> None:
        pass

    def __call__(self, info: Dict[str, Any]) -> np.ndarray:
        return np.zeros(3)


class ManipulatorOnlyWrapper(gym.Wrapper):
    """The manipulator agent alone; the bus is held by ``base_controller``.

    :param base_controller: ``reset(info)`` / ``__call__(info) -> (3,)`` in [-1, 1]
        (default :class:`ZeroTorque`; the attitude PID of ``sb3_dacmp.experts`` plugs in here)
    :param reward: ``"manipulator"`` (r_m, default) or ``"sum"`` (r_m + r_b)
    """

    def __init__(self, env: gym.Env, base_controller: Optional[Any] = None, reward: str = "manipulator"):
        super().__init__(env)
        if reward not in ("manipulator", "sum"):
            raise ValueError(f"reward must be 'manipulator' or 'sum', got {reward!r}")
        self.base_controller = base_controller if base_controller is not None else ZeroTorque()
        self.reward_mode = reward
        self.observation_space = env.observation_space["manipulator"]
        self.action_space = env.action_space["manipulator"]
        self._info: Dict[str, Any] = {}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.base_controller.reset(info)
        self._info = info
        return obs["manipulator"], info

    def step(self, action):
        base = np.asarray(self.base_controller(self._info), dtype=float)
        obs, reward, terminated, truncated, info = self.env.step({"manipulator": action, "base": base})
        self._info = info
        if self.reward_mode == "manipulator":
            reward = info["rewards"]["manipulator"]
        return obs["manipulator"], reward, terminated, truncated, info


# --------------------------------------------------------------------------------------------
# Batched views: the same two layouts over a whole vector env, without a Python env per copy
# --------------------------------------------------------------------------------------------

LAYOUTS = {"arm": ("manipulator", 41, 6), "joint": ("joint", 50, 9)}


class ZeroTorqueBatch:
    """Batched bus controller that applies no torque (the free-floating bus)."""

    agents = ("base",)

    def __init__(self, n_envs: int = 1):
        self.n_envs = int(n_envs)

    def reset(self, env_index: int, info: Dict[str, Any]) -> None:
        pass

    def act(self, infos) -> Dict[str, np.ndarray]:
        return {"base": np.zeros((len(infos), 3))}

    def get_state(self) -> Dict[str, Any]:
        return {}

    def set_state(self, state) -> None:
        pass


def _bus_controller(spec, n_envs: int):
    """A batched bus controller: ``reset(i, info)``, ``act(infos) -> {"base": (n, 3)}`` in [-1, 1].

    ``spec``: ``"zero"``, an object with those methods, or ``{"class": path, "kwargs": {...}}`` /
    a class path built with ``n_envs=`` (e.g. ``"sb3_dacmp.experts.PIDExpert"``, the paper's PID:
    resolved by name, so this module does not import the algorithm package)."""
    if spec is None or spec == "zero":
        return ZeroTorqueBatch(n_envs)
    if hasattr(spec, "act") and hasattr(spec, "reset"):
        if getattr(spec, "n_envs", n_envs) != n_envs:
            raise ValueError(f"bus controller is for {spec.n_envs} envs, the vector env has {n_envs}")
        return spec
    if isinstance(spec, str):
        spec = {"class": spec}
    if not isinstance(spec, dict) or "class" not in spec or set(spec) - {"class", "kwargs"}:
        raise ValueError(f"bus must be 'zero', a batched controller object or {{'class': path, 'kwargs': {{...}}}}, got {spec!r}")
    module, _, name = str(spec["class"]).rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"bus controller class {spec['class']!r} cannot be imported: {e}") from None
    ctrl = cls(n_envs=n_envs, **dict(spec.get("kwargs") or {}))
    if not (hasattr(ctrl, "act") and hasattr(ctrl, "reset")):
        raise ValueError(f"bus controller {spec['class']!r} has no reset(i, info) / act(infos)")
    return ctrl


class JointRelabeller:
    """Hindsight relabelling for the joint (9-D) agent: its first 41 observation entries are the
    manipulator observation, relabelled by the env's relabeller; the rest (bus state, previous bus
    torque) does not depend on the goal. Reward: the relabelled r_m plus the recorded r_b."""

    agent = "joint"

    def __init__(self, manipulator_relabeller):
        self.inner = manipulator_relabeller
        self.info_keys = tuple(manipulator_relabeller.info_keys) + ("base_reward",)

    def relabel(self, obs: np.ndarray, infos):
        obs = np.asarray(obs)
        if obs.ndim != 2 or obs.shape[1] != 50:
            raise ValueError(f"obs must have shape (T + 1, 50) (the joint agent's observations), got {obs.shape}")
        out = self.inner.relabel(obs[:, :41], {k: infos[k] for k in self.inner.info_keys})
        if out is None:
            return None
        new41, r_m = out
        new = np.concatenate([new41, obs[:, 41:].astype(new41.dtype)], axis=1)
        return new, (r_m + np.asarray(infos["base_reward"], dtype=np.float32)).astype(np.float32)


class AgentView(VecEnvWrapper):
    """A single-agent view of a ``SpaceManipulator-v0`` vector env, batched (one wrapper over the
    whole batch, so the momentum backend keeps its speed under every baseline).

    :param venv: a vector env of ``SpaceManipulator-v0`` (``SpaceManipulatorVecEnv`` or an SB3
        vector env of ``SpaceManipulatorEnv``)
    :param layout: ``"arm"`` — the manipulator agent alone, 41-D observation, 6-D action, the bus
        torque from ``bus``, reward r_m (RTPC, TD3); ``"joint"`` — one agent named ``joint`` for the
        whole system, 50-D observation (as :class:`JointAgentWrapper`), 9-D action (6 joint
        velocities, then 3 bus torques), reward r_m + r_b (RTPC-9D, single-agent PPO, the
        "w/o dual-agent" ablation)
    :param bus: the bus controller of the ``arm`` layout (see :func:`_bus_controller`; default the
        free-floating ``"zero"``); must be None for ``joint``, whose agent commands the bus
    :param flat: Box spaces and arrays (for SB3's own algorithms: PPO, TD3) instead of a Dict with
        the agent's name (for DualPPO, whose relabelling and metrics then work unchanged)

    ``info["rewards"]`` becomes ``{agent: reward}``; the env's per-agent rewards stay in
    ``info["env_rewards"]``; ``info["base_reward"]`` is r_b (what joint relabelling needs).
    """

    def __init__(self, venv: VecEnv, layout: str = "arm", bus: Any = None, flat: bool = False):
        if layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {sorted(LAYOUTS)}, got {layout!r}")
        if layout == "joint" and bus is not None:
            raise ValueError("bus must be None for layout='joint': the joint agent commands the bus torque itself")
        if not isinstance(flat, bool):
            raise ValueError(f"flat must be True or False, got {flat!r}")
        if not isinstance(venv.observation_space, spaces.Dict) or set(venv.observation_space.spaces) != {"manipulator", "base"}:
            raise ValueError("AgentView wraps a SpaceManipulator-v0 vector env (Dict spaces 'manipulator', 'base')")
        if venv.observation_space["manipulator"].shape != (41,):
            raise ValueError(f"AgentView takes the paper's 41-D manipulator observation, got "
                             f"{venv.observation_space['manipulator'].shape} (build the env without the observation options "
                             f"beyond the paper: goal_joint_obs, bus_obs, coupling_obs, forecast_obs, forecast_grad_obs)")
        if venv.observation_space["base"].shape != (15,):
            raise ValueError(f"AgentView takes the paper's 15-D base observation, got {venv.observation_space['base'].shape} "
                             f"(build the env with base_forecast_obs=False)")
        self.layout, self.flat = layout, flat
        self.agent, obs_dim, act_dim = LAYOUTS[layout]
        self.bus_spec = bus
        self.bus = _bus_controller(bus, venv.num_envs) if layout == "arm" else None
        obs_box = spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        act_box = spaces.Box(-1.0, 1.0, (act_dim,), np.float32)
        if flat:
            obs_space, act_space = obs_box, act_box
        else:
            obs_space, act_space = spaces.Dict({self.agent: obs_box}), spaces.Dict({self.agent: act_box})
        super().__init__(venv, obs_space, act_space)
        self._infos: Optional[list] = None
        self._actions: Optional[np.ndarray] = None

    # -- observations and actions ------------------------------------------------------------
    def _view(self, obs: Dict[str, np.ndarray]):
        if self.layout == "arm":
            x = np.asarray(obs["manipulator"], np.float32)
        else:
            x = np.concatenate([obs["manipulator"], np.asarray(obs["base"])[..., _BASE_EXTRA]], axis=-1).astype(np.float32)
        return x if self.flat else {self.agent: x}

    def _action_array(self, actions) -> np.ndarray:
        n, dim = self.num_envs, self.action_space.shape[0] if self.flat else self.action_space[self.agent].shape[0]
        if isinstance(actions, dict):
            actions = actions.get(self.agent) if set(actions) == {self.agent} else None
        elif not isinstance(actions, np.ndarray) and isinstance(actions, (list, tuple)) and actions and isinstance(actions[0], dict):
            actions = [a.get(self.agent) if set(a) == {self.agent} else None for a in actions]
            if any(a is None for a in actions):
                actions = None
        if actions is None:
            raise ValueError(f"actions must be ({n}, {dim}) numbers, a list of {n} dicts {{'{self.agent}': ...}} or such a dict of arrays")
        arr = np.asarray(actions, dtype=float)
        if arr.shape != (n, dim):
            raise ValueError(f"actions must have shape ({n}, {dim}) for the {self.layout!r} view, got {arr.shape}")
        return arr

    def step_async(self, actions) -> None:
        if self._infos is None:
            raise RuntimeError("call reset() before step()")
        arr = self._action_array(actions)
        if self.layout == "arm":
            base = np.asarray(self.bus.act(self._infos)["base"], dtype=float)
            per_env = [{"manipulator": arr[i], "base": base[i]} for i in range(self.num_envs)]
        else:
            per_env = [{"manipulator": arr[i, :6], "base": arr[i, 6:]} for i in range(self.num_envs)]
        self.venv.step_async(per_env)

    def _retag(self, info: Dict[str, Any]) -> Dict[str, Any]:
        env_rewards = info.get("rewards")
        if env_rewards is None:
            return info
        info["env_rewards"] = env_rewards
        info["base_reward"] = float(env_rewards["base"])
        r = env_rewards["manipulator"] if self.layout == "arm" else env_rewards["manipulator"] + env_rewards["base"]
        info["rewards"] = {self.agent: float(r)}
        term = info.get("terminal_observation")
        if term is not None:
            info["terminal_observation"] = self._view({k: np.asarray(v) for k, v in term.items()})
        return info

    def _rewards(self, infos) -> np.ndarray:
        return np.array([info["rewards"][self.agent] for info in infos], dtype=np.float32)

    def reset(self):
        obs = self.venv.reset()
        self.reset_infos = self.venv.reset_infos
        self._infos = [dict(i) for i in self.reset_infos]
        if self.bus is not None:
            for i in range(self.num_envs):
                self.bus.reset(i, self._infos[i])
        return self._view(obs)

    def step_wait(self):
        obs, _, dones, infos = self.venv.step_wait()
        infos = [self._retag(info) for info in infos]
        self.reset_infos = self.venv.reset_infos
        self._infos = list(infos)
        for i in np.flatnonzero(dones):
            self._infos[i] = self.reset_infos[i]
            if self.bus is not None:
                self.bus.reset(int(i), self.reset_infos[i])
        return self._view(obs), self._rewards(infos), dones, infos

    # -- what DualPPO and checkpoints ask of the env -----------------------------------------
    @property
    def relabeller(self):
        """The hindsight relabeller for this view's agent (None if the env has none)."""
        try:
            inner = self.venv.get_attr("relabeller", indices=[0])[0]
        except AttributeError:
            return None
        if inner is None:
            return None
        return inner if self.layout == "arm" else JointRelabeller(inner)

    def get_attr(self, attr_name: str, indices=None):
        if attr_name == "relabeller":
            return [self.relabeller for _ in (range(self.num_envs) if indices is None else np.atleast_1d(indices))]
        return self.venv.get_attr(attr_name, indices)

    def get_state(self) -> Dict[str, Any]:
        """The wrapped env's state (``SpaceManipulatorVecEnv.get_state``) and the bus controller's."""
        if not hasattr(self.venv, "get_state"):
            raise NotImplementedError(f"{type(self.venv).__name__} cannot save its state")
        bus = self.bus.get_state() if self.bus is not None and hasattr(self.bus, "get_state") else None
        return {"venv": self.venv.get_state(), "bus": bus, "infos": copy.deepcopy(self._infos)}

    def set_state(self, state) -> None:
        if not isinstance(state, dict) or set(state) != {"venv", "bus", "infos"}:
            raise ValueError("state must be a dict returned by AgentView.get_state()")
        self.venv.set_state(state["venv"])
        self.reset_infos = self.venv.reset_infos
        if self.bus is not None and state["bus"] is not None:
            self.bus.set_state(state["bus"])
        self._infos = copy.deepcopy(state["infos"])

    # -- the view as data: saved with a model, rebuilt around its evaluation envs -------------
    def view_spec(self) -> Dict[str, Any]:
        """What rebuilds this view around another vector env: ``AgentView(venv, **spec)``."""
        bus = self.bus_spec
        if bus is not None and not isinstance(bus, (str, dict)):  # an instance: its class and keywords
            bus = {"class": f"{type(bus).__module__}.{type(bus).__qualname__}", "kwargs": dict(getattr(bus, "_kwargs", {}))}
        return {"layout": self.layout, "bus": bus, "flat": self.flat}


def find_view(venv) -> Optional[AgentView]:
    """The :class:`AgentView` layer of a (wrapped) vector env, or None."""
    layer = venv
    while layer is not None:
        if isinstance(layer, AgentView):
            return layer
        layer = getattr(layer, "venv", None)
    return None
