"""``DualAgentPolicy``: one SB3 ``ActorCriticPolicy`` per agent, keyed by agent name.

The agents, and each agent's observation, come from the env's ``Dict`` spaces: every key of
the action space is an agent, observed through the observation entry of the same key (so the
policy is not hard-wired to two agents). Each agent has

* its own actor and critic networks (``net_arch``, or per agent through ``agent_kwargs``; DualPPO
  fills in the sizes registered for the env's id, for the paper's env manipulator (256, 256, 128)
  and base (32, 128, 32), Tanh),
* its own Adam optimiser with two parameter groups, actor and critic, so that they can have
  different learning rates (paper: 2e-4 / 1e-4),
* its own running observation normalisation (mean/variance buffers saved with the weights),
* optionally a tanh-squashed action mean (``squash_mean``), as the predecessor's actor had.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Dict, List, Optional, Sequence, Tuple, Type, Union

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.distributions import DiagGaussianDistribution
from stable_baselines3.common.torch_layers import FlattenExtractor, MlpExtractor
from stable_baselines3.common.type_aliases import Schedule
from torch import nn
from torch.nn import functional as F

DEFAULT_NET_ARCH = [64, 64]  # SB3's ActorCriticPolicy default, for an agent given no sizes


def _layers(modules, z: th.Tensor) -> th.Tensor:
    """``z`` through ``modules`` in turn, bitwise their ``forward``: ``F.linear`` on each
    ``nn.Linear``'s current weight and bias and ``th.tanh`` / ``th.relu`` for those activations
    (exactly what each module's ``forward`` calls, without the module call); any other layer runs
    as itself."""
    for m in modules:
        kind = type(m)
        if kind is nn.Linear:
            z = F.linear(z, m.weight, m.bias)
        elif kind is nn.Tanh:
            z = th.tanh(z)
        elif kind is nn.ReLU and not m.inplace:
            z = th.relu(z)
        else:
            z = m(z)
    return z


class RunningNormalizer(nn.Module):
    """Running mean / variance of observations (parallel Welford update), clipped z-scores."""

    def __init__(self, dim: int, clip: float = 10.0, epsilon: float = 1e-8):
        super().__init__()
        self.register_buffer("mean", th.zeros(dim, dtype=th.float64))
        self.register_buffer("var", th.ones(dim, dtype=th.float64))
        self.register_buffer("count", th.tensor(1e-4, dtype=th.float64))
        self.clip, self.epsilon = clip, epsilon

    @th.no_grad()
    def update(self, x: np.ndarray) -> None:
        x = th.as_tensor(np.asarray(x, dtype=np.float64).reshape(-1, self.mean.shape[0]))
        b_mean, b_var, b_n = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta = b_mean - self.mean
        total = self.count + b_n
        self.mean += delta * b_n / total
        m2 = self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)

    def forward(self, x: th.Tensor) -> th.Tensor:
        mean, std = self._stats(x.dtype)
        return th.clamp((x - mean) / std, -self.clip, self.clip)

    def _stats(self, dtype: th.dtype) -> Tuple[th.Tensor, th.Tensor]:
        """``mean`` and ``sqrt(var + epsilon)`` in ``dtype``, computed as before but once per change of
        the statistics (an evaluation step otherwise spends four tensor operations per agent on them).
        The cache is keyed on the buffers themselves and their version counters, which every in-place
        change (``update``, ``load_state_dict``, a user's ``fill_``) advances."""
        key, versions = (dtype, self.mean, self.var), (self.mean._version, self.var._version)
        cached = getattr(self, "_cached_stats", None)
        if cached is None or cached[1] != versions or any(a is not b for a, b in zip(cached[0], key)):
            cached = self._cached_stats = (key, versions, (self.mean.to(dtype), th.sqrt(self.var.to(dtype) + self.epsilon)))
        return cached[2]


class SquashedMean(nn.Module):
    """The Gaussian's mean squashed into an agent's action bounds: ``c + h * tanh(W x + b)``
    with ``c``, ``h`` the centre and half-width of the Box.

    SB3's own ``squash_output`` squashes the *sampled* action and exists only with gSDE; this
    squashes the mean, as the predecessor's actor did (its mean through tanh, scaled to the velocity
    limit, the sample then clipped; RTPC's public code, Hu et al. 2025). With an unbounded mean PPO can
    push the mean past the bound, where every sample near it is clipped to the same action; a
    squashed mean cannot leave the bounds, so the deterministic action always lies within them.
    """

    def __init__(self, linear: nn.Linear, low: np.ndarray, high: np.ndarray):
        super().__init__()
        self.linear = linear
        self.register_buffer("center", th.as_tensor((np.asarray(high, np.float64) + low) / 2, dtype=th.float32))
        self.register_buffer("half_width", th.as_tensor((np.asarray(high, np.float64) - low) / 2, dtype=th.float32))

    def forward(self, x: th.Tensor) -> th.Tensor:
        return self.center + self.half_width * th.tanh(self.linear(x))


def _agents_named(option: str, value: Any, action_space: spaces.Dict) -> Tuple[str, ...]:
    """The agents a per-agent switch ``option`` names: a bool (all or none) or a list of names."""
    agents = tuple(action_space.spaces)
    if isinstance(value, (bool, np.bool_)):
        return agents if value else ()
    if isinstance(value, (list, tuple)) and all(isinstance(a, str) for a in value):
        unknown = sorted(set(value) - set(agents))
        if unknown:
            raise ValueError(f"{option} names unknown agents {unknown}; agents are {list(agents)}")
        return tuple(a for a in agents if a in value)
    raise ValueError(f"{option} must be True, False or a list of agent names {list(agents)}, got {value!r}")


def _squashed_agents(squash_mean: Any, action_space: spaces.Dict) -> Tuple[str, ...]:
    """The agents whose mean ``squash_mean`` squashes (a bool: all or none; or agent names)."""
    chosen = _agents_named("squash_mean", squash_mean, action_space)
    for a in chosen:
        box = action_space[a]
        if not isinstance(box, spaces.Box) or not (np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high))):
            raise ValueError(f"squash_mean needs a bounded Box action space; agent {a!r} has {box}")
    return chosen


class _SplitMlpExtractor(nn.Module):
    """SB3's ``MlpExtractor`` with an actor that reads one slice of its input: the actor's layers
    take ``features[..., lo:hi]`` (the agent's own observation), the critic's the whole (the joint
    observation of every agent). Parameter names are ``MlpExtractor``'s."""

    def __init__(self, lo: int, hi: int, feature_dim: int, net_arch, activation_fn, device):
        super().__init__()
        actor, critic = MlpExtractor(hi - lo, net_arch, activation_fn, device), MlpExtractor(feature_dim, net_arch, activation_fn, device)
        self.lo, self.hi = lo, hi
        self.policy_net, self.value_net = actor.policy_net, critic.value_net
        self.latent_dim_pi, self.latent_dim_vf = actor.latent_dim_pi, critic.latent_dim_vf

    def forward(self, features: th.Tensor) -> Tuple[th.Tensor, th.Tensor]:
        return self.forward_actor(features), self.forward_critic(features)

    def forward_actor(self, features: th.Tensor) -> th.Tensor:
        return self.policy_net(features[..., self.lo:self.hi])

    def forward_critic(self, features: th.Tensor) -> th.Tensor:
        return self.value_net(features)


class CentralCriticPolicy(ActorCriticPolicy):
    """An ``ActorCriticPolicy`` on the joint observation of all agents whose actor sees only its
    agent's slice ``actor_slice = (lo, hi)`` and whose critic sees it all (MAPPO's centralised
    value function, Yu et al. 2022, "The Surprising Effectiveness of PPO in Cooperative
    Multi-Agent Games"): the actions depend on the agent's own observation alone, as without it."""

    def __init__(self, observation_space, action_space, lr_schedule, actor_slice: Tuple[int, int] = (0, 0), **kwargs):
        lo, hi = (int(v) for v in actor_slice)
        if not 0 <= lo < hi <= int(np.prod(observation_space.shape)):
            raise ValueError(f"actor_slice must be (lo, hi) with 0 <= lo < hi <= {int(np.prod(observation_space.shape))}, got {actor_slice!r}")
        self.actor_slice = (lo, hi)
        kwargs["share_features_extractor"] = False
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)

    def _build_mlp_extractor(self) -> None:
        lo, hi = self.actor_slice
        self.mlp_extractor = _SplitMlpExtractor(lo, hi, self.features_dim, self.net_arch, self.activation_fn, self.device)

    def _get_constructor_parameters(self) -> Dict[str, Any]:
        return {**super()._get_constructor_parameters(), "actor_slice": self.actor_slice}


class DualAgentPolicy(BasePolicy):
    """One actor-critic per agent.

    :param observation_space: ``Dict`` with one entry per agent (at least)
    :param action_space: ``Dict`` with one ``Box`` per agent
    :param lr_schedule: actor learning-rate schedule
    :param critic_lr_schedule: critic learning-rate schedule (default: the actor's)
    :param net_arch: default hidden layers for actor and critic of every agent (list), or
        ``dict(pi=[...], vf=[...])``; default (64, 64), SB3's, for an agent whose ``agent_kwargs``
        give none (DualPPO writes the env's registered sizes there)
    :param activation_fn: default activation (paper: Tanh)
    :param agent_kwargs: per-agent overrides of any ``ActorCriticPolicy`` keyword,
        e.g. ``{"base": {"net_arch": [32, 32]}}``
    :param normalize_observations: keep running per-agent observation statistics
    :param optimizer_class: each agent's optimiser (default Adam, as SB3 and the paper)
    :param optimizer_kwargs: Adam keywords (default ``eps=1e-5``)
    :param squash_mean: squash the action mean into the action bounds (``SquashedMean``): True for
        every agent, or a list of agent names; default False (SB3's unbounded mean)
    :param central_critic: False (default), True for every agent, or a list of agents whose
        critic sees the joint observation of all agents (their normalised observations,
        concatenated in the agents' order) while their actor sees their own
        (:class:`sb3_dacmp.dual_ppo.policies.CentralCriticPolicy`); needs two agents or more with flat (1-D) observations
    :param kwargs: further ``ActorCriticPolicy`` keywords for every agent (``log_std_init``, ...)
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Dict,
        lr_schedule: Schedule,
        critic_lr_schedule: Optional[Schedule] = None,
        net_arch: Optional[Union[List[int], Dict[str, List[int]]]] = None,
        activation_fn: Type[nn.Module] = nn.Tanh,
        agent_kwargs: Optional[Dict[str, Dict[str, Any]]] = None,
        normalize_observations: bool = True,
        optimizer_class: Type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: Optional[Dict[str, Any]] = None,
        squash_mean: Union[bool, Sequence[str]] = False,
        central_critic: Union[bool, Sequence[str]] = False,
        **kwargs: Any,
    ):
        if not isinstance(action_space, spaces.Dict) or not isinstance(observation_space, spaces.Dict):
            raise ValueError("DualAgentPolicy needs Dict observation and action spaces (one entry per agent)")
        missing = [a for a in action_space.spaces if a not in observation_space.spaces]
        if missing:
            raise ValueError(f"agents {missing} have an action but no observation entry of the same name")
        unknown = sorted(set(agent_kwargs or {}) - set(action_space.spaces))
        if unknown:
            raise ValueError(f"agent_kwargs names unknown agents {unknown}; agents are {list(action_space.spaces)}")
        optimizer_kwargs = {"eps": 1e-5} if optimizer_kwargs is None else dict(optimizer_kwargs)
        squashed = _squashed_agents(squash_mean, action_space)
        central = _agents_named("central_critic", central_critic, action_space)
        if central and (len(action_space.spaces) < 2 or any(len(observation_space[a].shape) != 1 for a in action_space.spaces)):
            raise ValueError("central_critic needs two agents or more, each with a flat (1-D) observation; got "
                             f"{ {a: observation_space[a].shape for a in action_space.spaces} }")
        super().__init__(observation_space, action_space, optimizer_class=optimizer_class, optimizer_kwargs=optimizer_kwargs)
        self.agents: Tuple[str, ...] = tuple(action_space.spaces)
        self.net_arch = net_arch
        self.activation_fn = activation_fn
        self.agent_kwargs = copy.deepcopy(agent_kwargs or {})
        self.normalize_observations = normalize_observations
        self.extra_kwargs = kwargs
        self.squash_mean = bool(squash_mean) if isinstance(squash_mean, (bool, np.bool_)) else list(squash_mean)
        self.central_critic = bool(central_critic) if isinstance(central_critic, (bool, np.bool_)) else list(central_critic)
        self.central_agents = central
        # where each agent's observation sits in the joint observation a central critic reads
        offsets = np.cumsum([0] + [int(observation_space[a].shape[0]) if central else 0 for a in self.agents])
        self.joint_slices = {a: (int(offsets[i]), int(offsets[i + 1])) for i, a in enumerate(self.agents)} if central else {}
        self.lr_schedule = lr_schedule
        self.critic_lr_schedule = critic_lr_schedule or lr_schedule

        policies, normalizers = {}, {}
        for agent in self.agents:
            ob, ac = observation_space[agent], action_space[agent]
            arch = net_arch if net_arch is not None else DEFAULT_NET_ARCH
            kw = dict(net_arch=copy.deepcopy(arch), activation_fn=activation_fn, **kwargs)
            kw.update(self.agent_kwargs.get(agent, {}))
            if agent in central:
                joint = spaces.Box(-np.inf, np.inf, (int(offsets[-1]),), np.float32)
                policies[agent] = CentralCriticPolicy(joint, ac, lr_schedule, actor_slice=self.joint_slices[agent], **kw)
            else:
                policies[agent] = ActorCriticPolicy(ob, ac, lr_schedule, **kw)
            if agent in squashed:
                if not isinstance(policies[agent].action_net, nn.Linear):
                    raise ValueError(f"squash_mean needs a Gaussian policy with a linear mean head (no gSDE); agent {agent!r} "
                                     f"has {type(policies[agent].action_net).__name__}")
                policies[agent].action_net = SquashedMean(policies[agent].action_net, ac.low, ac.high)
            normalizers[agent] = RunningNormalizer(int(np.prod(ob.shape)))
        self.policies = nn.ModuleDict(policies)
        self.normalizers = nn.ModuleDict(normalizers)
        for agent in self.agents:
            self._make_optimizer(agent)

    # ------------------------------------------------------------------------------------------
    def _make_optimizer(self, agent: str) -> None:
        """Adam with an actor and a critic parameter group (replacing SB3's single group)."""
        p = self.policies[agent]
        critic = list(p.mlp_extractor.value_net.parameters()) + list(p.value_net.parameters())
        critic_ids = {id(x) for x in critic}
        actor = [x for x in p.parameters() if id(x) not in critic_ids]
        p.optimizer = self.optimizer_class(
            [{"params": actor, "lr": self.lr_schedule(1), "name": "actor"}, {"params": critic, "lr": self.critic_lr_schedule(1), "name": "critic"}],
            **self.optimizer_kwargs,
        )

    def optimizers(self) -> Dict[str, th.optim.Optimizer]:
        return {a: self.policies[a].optimizer for a in self.agents}

    def _get_constructor_parameters(self) -> Dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            lr_schedule=self.lr_schedule,
            critic_lr_schedule=self.critic_lr_schedule,
            net_arch=self.net_arch,
            activation_fn=self.activation_fn,
            agent_kwargs=self.agent_kwargs,
            normalize_observations=self.normalize_observations,
            squash_mean=self.squash_mean,
            **({"central_critic": self.central_critic} if self.central_agents else {}),
            **self.extra_kwargs,
        )
        return data

    # ------------------------------------------------------------------------------------------
    def normalize(self, agent: str, obs: th.Tensor) -> th.Tensor:
        return self.normalizers[agent](obs) if self.normalize_observations else obs

    def update_normalizers(self, obs: Dict[str, np.ndarray]) -> None:
        if self.normalize_observations:
            for agent in self.agents:
                self.normalizers[agent].update(obs[agent])

    def input_space(self, agent: str) -> spaces.Space:
        """The space of what ``agent``'s networks read (and its rollout buffer stores): its own
        observation, or for a central critic the joint observation of all agents."""
        return self.policies[agent].observation_space if agent in self.central_agents else self.observation_space[agent]

    def agent_obs(self, obs: Dict[str, np.ndarray]) -> Dict[str, th.Tensor]:
        """Each agent's network input from raw observations (numpy or tensors): its normalised
        observation, or for a central-critic agent all agents' normalised observations
        concatenated (then every agent's observation must be given)."""
        own = {}
        for agent in (a for a in self.agents if a in obs):  # any subset of the agents
            x = th.as_tensor(np.asarray(obs[agent]) if not isinstance(obs[agent], th.Tensor) else obs[agent], device=self.device).float()
            own[agent] = self.normalize(agent, x)
        return self._inputs(own)

    def _inputs(self, own: Dict[str, th.Tensor]) -> Dict[str, th.Tensor]:
        """Network inputs from normalised per-agent observations."""
        if not self.central_agents:
            return own
        wanted = [a for a in self.central_agents if a in own]
        if wanted and any(a not in own for a in self.agents):
            raise ValueError(f"agents {wanted} have a central critic: give the observations of every agent {list(self.agents)}, "
                             f"got {sorted(own)}")
        joint = th.cat([own[a] for a in self.agents], dim=-1) if wanted else None
        return {a: joint if a in self.central_agents else x for a, x in own.items()}

    def forward(self, obs: Dict[str, th.Tensor], deterministic: bool = False):
        """Per agent: actions, values (B, 1), log-probabilities, from *normalised* observations:
        SB3's ``ActorCriticPolicy.forward``, written out where the agent's policy
        is a flat MLP with a diagonal Gaussian (``_flat_forward``: the same numbers to the bit, and the same draws)."""
        actions, values, log_probs = {}, {}, {}
        for agent in self.agents:
            out = self._flat_forward(agent, obs[agent], deterministic)
            actions[agent], values[agent], log_probs[agent] = out if out is not None else self.policies[agent](obs[agent], deterministic)
        return actions, values, log_probs

    def _flat_forward(self, agent: str, x: th.Tensor, deterministic: bool = False):
        """SB3's ``ActorCriticPolicy.forward`` (actions, values, log-probabilities) for a flat MLP
        policy with a diagonal Gaussian, written out without the module calls and the
        ``torch.distributions.Normal`` objects (1.1-1.4x on the forward at batch 64 here,
        ``python -m benchmarks.inference``, docs/speed.md): the same operations in the same order on the same
        tensors — ``F.linear`` per layer, ``mean + eps * std`` with ``eps`` from ``normal_()`` as
        ``Normal.rsample`` draws it, ``Normal.log_prob``'s expression summed over the action —
        so the results and the random stream are SB3's to the bit (``tests/test_dual_ppo.py``).
        ``None`` where the policy is anything else (then SB3's own path runs)."""
        p = self.policies[agent]
        mlp = p.mlp_extractor
        split = type(mlp) is _SplitMlpExtractor
        if (type(p.action_dist) is not DiagGaussianDistribution or x.ndim != 2 or (type(mlp) is not MlpExtractor and not split)
                or type(p.pi_features_extractor) is not FlattenExtractor or type(p.vf_features_extractor) is not FlattenExtractor):
            return None
        z = x.float()  # SB3's preprocessing of a Box observation; the flatten is the identity on (B, d)
        latent_pi = _layers(mlp.policy_net, z[..., mlp.lo:mlp.hi] if split else z)
        values = _layers((*mlp.value_net, p.value_net), z)
        mean = _layers((p.action_net,), latent_pi)
        if th.isnan(mean).any():  # what Normal's argument check would refuse
            raise ValueError(f"agent {agent!r}: the policy's action mean is NaN (diverged weights or a NaN observation)")
        std = th.ones_like(mean) * p.log_std.exp()
        actions = mean if deterministic else mean + th.empty(mean.shape, dtype=mean.dtype, device=mean.device).normal_() * std
        log_prob = -((actions - mean) ** 2) / (2 * std**2) - std.log() - math.log(math.sqrt(2 * math.pi))
        log_prob = log_prob.sum(dim=1) if log_prob.ndim > 1 else log_prob.sum()
        return actions.reshape((-1, *p.action_space.shape)), values, log_prob

    def _predict(self, observation: Dict[str, th.Tensor], deterministic: bool = False) -> Dict[str, th.Tensor]:
        out = {}
        inputs = self._inputs({a: self.normalize(a, observation[a]) for a in self.agents})
        for a in self.agents:
            p, x = self.policies[a], inputs[a]
            if deterministic and type(p.action_dist) is DiagGaussianDistribution:
                # the Gaussian's mode is its mean, the action head's output: the same tensor SB3's
                # path returns, without building the distribution (a third of predict's time)
                mean = self._actor_mean(a, x)
                if mean is None:
                    mean = p.action_net(p.mlp_extractor.forward_actor(BasePolicy.extract_features(p, x, p.pi_features_extractor)))
                out[a] = mean
            else:
                out[a] = p._predict(x, deterministic)
        return out

    def _actor_mean(self, agent: str, x: th.Tensor) -> Optional[th.Tensor]:
        """The agent's actor mean from a normalised observation, bitwise SB3's
        ``action_net(mlp_extractor.forward_actor(extract_features(x)))``, without the module calls
        (half of a batch-1 evaluation's inference): ``F.linear`` on each ``nn.Linear``'s current weight
        and bias and ``th.tanh`` / ``th.relu`` for those activations, which is exactly what each
        module's ``forward`` calls; any other layer runs as itself. ``None`` where the policy is not
        SB3's flat MLP on a 1-D observation (a custom extractor), which then takes SB3's own path."""
        p = self.policies[agent]
        mlp = p.mlp_extractor
        if type(mlp) is not MlpExtractor or type(p.pi_features_extractor) is not FlattenExtractor or x.ndim != 2:
            return None
        return _layers((*mlp.policy_net, p.action_net), x.float())  # SB3's preprocessing of a Box observation

    def predict(
        self,
        observation: Dict[str, np.ndarray],
        state: Optional[Tuple[np.ndarray, ...]] = None,
        episode_start: Optional[np.ndarray] = None,
        deterministic: bool = False,
    ):
        """One action dict for one observation, a list of dicts for a batch (the form SB3
        vector envs take), each clipped to its agent's action bounds."""
        if not isinstance(observation, dict) or any(a not in observation for a in self.agents):
            raise ValueError(f"observation must be a dict with keys {list(self.agents)}")
        first = np.asarray(observation[self.agents[0]])
        batched = first.ndim == len(self.observation_space[self.agents[0]].shape) + 1
        if self.training or any(p.training for p in self.policies.values()):  # the walk over every module costs ~1 ms
            self.set_training_mode(False)
        device = self.device  # SB3's property walks the parameters: once per call, not per agent
        with th.no_grad():
            obs = {}
            for a in self.agents:
                x = np.asarray(observation[a], dtype=np.float32)
                obs[a] = th.as_tensor(x if batched else x[None], device=device)
            acts = self._predict(obs, deterministic)
        out = {}
        for a in self.agents:
            space = self.action_space[a]
            out[a] = np.clip(acts[a].cpu().numpy().reshape((-1,) + space.shape), space.low, space.high)
        if not batched:
            return {a: v[0] for a, v in out.items()}, state
        n = len(out[self.agents[0]])
        return [{a: out[a][i] for a in self.agents} for i in range(n)], state

    def evaluate_actions(self, agent: str, obs: th.Tensor, actions: th.Tensor):
        """Values, log-probabilities and entropy of ``actions`` for one agent (normalised obs)."""
        return self.policies[agent].evaluate_actions(obs, actions)

    def predict_values(self, agent: str, obs: th.Tensor) -> th.Tensor:
        return self.policies[agent].predict_values(obs)

    def set_training_mode(self, mode: bool) -> None:
        for p in self.policies.values():
            p.set_training_mode(mode)
        self.training = mode
