"""The task logic of ``SpaceManipulator-v0`` for a batch of environments, on any physics backend.

One :class:`SpaceManipulatorCore` holds the per-env task state as arrays (targets, previous
errors and commands, success runs, histories, scenario state) and turns backend states into
observations, rewards and infos. The Gymnasium env is a core of one env; the SB3 vector env
(``vec_env.py``) a core of many. A backend (``robot.PyBulletBackend``,
``momentum.MomentumBackend``) provides, batched:

* ``num_envs``, ``n_substeps``, ``control_dt``, ``vectorized`` (whether batched queries are cheap);
* ``reset(i, q0)`` (bus at rest at the origin, arm at rest at q0) and ``set_bus_mass_scale(i, s)``;
* ``in_collision(env_indices (K,), q (K, 6)) -> bool (K,)`` for arm configurations of those envs
  with the bus at its reset pose;
* ``step(qdot (B, 6), torques (B, 3) | (B, n_substeps, 3)) -> joint torques (B, 6)``;
* ``state() -> dict`` of arrays ``q, qdot, bus_pos, bus_quat, bus_ang_vel, ee_pos, ee_rot``;
* ``contacts() -> list`` (per env) of contact pairs after the last step.
"""

from __future__ import annotations

import dataclasses
import hashlib
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

from . import model, task
from .kinematics import analytic_ik, ik_candidates_batch, matrix_to_quat, quat_to_matrix, rot6, rotation_angle, rotation_log
from .infos import InfoBatch
from .layout import GOAL_JOINTS, ObservationConfig, layouts
from .momentum import check_goal_choice, pick_goal
from .relabel import HindsightRelabeller
from .scenario import MOVING_TARGET, Scenario, ScenarioState

AGENTS = ("manipulator", "base")
ACTION_DIMS = {"manipulator": 6, "base": 3}
OBS_DIMS = {a: lay.dim for a, lay in layouts().items()}  # the paper's states: 41 and 15
RESET_OPTIONS = ("target_pos", "target_quat", "joint_angles")
GOAL_JOINT_DIM = GOAL_JOINTS.dim  # the manipulator observation's extra entries with goal_joint_obs=True


# info entries that are measurements (delayed with the observation under ``obs_delay``)
MEASURED_TARGET_KEYS = ("observed_target_pos", "observed_target_quat", "observed_target_pos_base", "observed_target_quat_base")
MEASURED_KEYS = ("joint_angles", "joint_velocities", "base_pos", "base_quat", "base_euler", "base_ang_vel", "ee_pos",
                 "ee_quat") + MEASURED_TARGET_KEYS


def _side_stream(rng: np.random.Generator, salt: str = "") -> np.random.Generator:
    """A generator determined by ``rng``'s current state that leaves ``rng`` where it is (its
    state is read, not drawn from): the same episode gives the same side stream, and the main
    stream goes on as if the side stream did not exist. Streams of different ``salt`` are
    independent of each other (the delays' has none, domain randomisation's ``"randomize"``)."""
    digest = hashlib.sha256((repr(rng.bit_generator.state) + salt).encode()).digest()
    return np.random.default_rng(np.frombuffer(digest, dtype=np.uint32))


def obs_dims(goal_joint_obs: bool = False, bus_obs: bool = False, coupling_obs: bool = False,
             forecast_obs: bool = False, base_forecast_obs: bool = False, forecast_grad_obs: bool = False) -> Dict[str, int]:
    """Each agent's observation length (the manipulator's 41, + 6 with ``goal_joint_obs``, + 7 with
    ``bus_obs``, + 18 with ``coupling_obs``, + 3 with ``forecast_obs``, + 6 with
    ``forecast_grad_obs``; the base's 15, + 3 with ``base_forecast_obs``)."""
    return {a: lay.dim for a, lay in layouts(goal_joint_obs, bus_obs, coupling_obs, forecast_obs, base_forecast_obs,
                                             forecast_grad_obs).items()}


def check_vector(value, n: int, name: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of {n} finite numbers, got {value!r}") from None
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be an array of {n} finite numbers, got {value!r}")
    return arr


def check_joint_angles(value, name: str) -> np.ndarray:
    q = check_vector(value, 6, name)
    if np.any(np.abs(q) > model.JOINT_LIMITS):
        raise ValueError(
            f"{name} must lie within the joint ranges +-{np.round(model.JOINT_LIMITS, 4).tolist()} rad, got {q.tolist()}"
        )
    return q


def check_action(action, name: str = "action") -> Dict[str, np.ndarray]:
    """One env's action dict, validated (never clipped beyond float round-off)."""
    if not isinstance(action, Mapping) or set(action) != set(AGENTS):
        got = sorted(action) if isinstance(action, Mapping) else type(action).__name__
        raise ValueError(f"{name} must be a dict with keys {list(AGENTS)} (one entry per agent), got {got}")
    out = {}
    for k in AGENTS:
        try:
            a = np.asarray(action[k], dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{name}['{k}'] must be an array of {ACTION_DIMS[k]} numbers in [-1, 1]") from None
        if a.shape != (ACTION_DIMS[k],):
            raise ValueError(f"{name}['{k}'] must have shape ({ACTION_DIMS[k]},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}['{k}'] must be finite, got {a.tolist()}")
        if np.any(np.abs(a) > 1.0 + 1e-6):
            raise ValueError(f"{name}['{k}'] must lie in [-1, 1] (normalised units), got {a.tolist()}")
        out[k] = np.clip(a, -1.0, 1.0)  # only float round-off beyond +-1 reaches here
    return out


class SpaceManipulatorCore:
    """Batched task state and logic (see module docstring)."""

    def __init__(
        self,
        backend,
        episode_steps: int = 50,
        workspace: Tuple[float, float] = (0.25, 0.65),
        initial_joint_angles: Optional[np.ndarray] = None,
        reward_config: Optional[task.RewardConfig] = None,
        max_target_tries: int = 200,
        scenario: Optional[Scenario] = None,
        goal_joint_obs: bool = False,
        bus_obs: bool = False,
        goal_choice: str = "nearest",
        target_pool=None,
        target_pool_episodes: Optional[int] = None,
        coupling_obs: bool = False,
        forecast_obs: bool = False,
        base_forecast_obs: bool = False,
        forecast_grad_obs: bool = False,
    ):
        if isinstance(episode_steps, bool) or not isinstance(episode_steps, (int, np.integer)) or episode_steps < 1:
            raise ValueError(f"episode_steps must be an integer >= 1, got {episode_steps!r}")
        if not (len(workspace) == 2 and 0 <= workspace[0] < workspace[1]):
            raise ValueError(f"workspace must be (inner, outer) radii with 0 <= inner < outer, got {workspace!r}")
        self.backend = backend
        self.num_envs = n = backend.num_envs
        self.control_dt = backend.control_dt
        self.episode_steps = int(episode_steps)
        self.workspace = (float(workspace[0]), float(workspace[1]))
        if isinstance(reward_config, str):  # a named preset
            if reward_config not in task.REWARD_PRESETS:
                raise ValueError(f"reward_config {reward_config!r} is not a preset; presets are {sorted(task.REWARD_PRESETS)}")
            reward_config = task.REWARD_PRESETS[reward_config]
        if isinstance(reward_config, Mapping):  # e.g. from a YAML file; "preset" names the base values
            fields_ = task.RewardConfig.__dataclass_fields__
            unknown = sorted(set(reward_config) - set(fields_) - {"preset"})
            if unknown:
                raise ValueError(f"reward_config has unknown key(s) {unknown}; accepted keys are {sorted(fields_)} and 'preset'")
            values = dict(reward_config)
            preset = values.pop("preset", "paper")
            if preset not in task.REWARD_PRESETS:
                raise ValueError(f"reward_config['preset'] must be one of {sorted(task.REWARD_PRESETS)}, got {preset!r}")
            for k, v in values.items():
                if fields_[k].type in (bool, "bool"):
                    if not isinstance(v, bool):
                        raise ValueError(f"reward_config[{k!r}] must be true or false, got {v!r}")
                else:
                    values[k] = float(v)
            reward_config = dataclasses.replace(task.REWARD_PRESETS[preset], **values)
        self.reward_config = reward_config or task.DEFAULT_REWARD
        self.max_target_tries = int(max_target_tries)
        q0 = model.HOME_JOINT_ANGLES if initial_joint_angles is None else initial_joint_angles
        self.initial_joint_angles = check_joint_angles(q0, "initial_joint_angles")
        self.scenario = scenario or Scenario()
        options = {"goal_joint_obs": goal_joint_obs, "bus_obs": bus_obs, "coupling_obs": coupling_obs,
                   "forecast_obs": forecast_obs, "base_forecast_obs": base_forecast_obs, "forecast_grad_obs": forecast_grad_obs}
        for name, value in options.items():  # the observation options
            if not isinstance(value, bool):
                raise ValueError(f"{name} must be True or False, got {value!r}")
            setattr(self, name, value)
        # Under a spinning target or target observation errors the target the arm perceives moves,
        # so its goal configuration is tracked step by step (see _track_goal); otherwise it is the
        # one solved at reset.
        self.goal_moves = (goal_joint_obs or forecast_obs or base_forecast_obs) and self.scenario.may_use(*MOVING_TARGET)
        self.goal_choice = check_goal_choice(goal_choice)
        self.obs_dims = obs_dims(goal_joint_obs, bus_obs, coupling_obs, forecast_obs, base_forecast_obs, forecast_grad_obs)
        self.observation_config = ObservationConfig.from_flags(**options)
        self.sc = ScenarioState(self.scenario, n, self.control_dt, backend.n_substeps)
        self.origin = np.array(model.MOUNT_POS)  # arm mount at reset, in the inertial frame
        self.rngs: List[np.random.Generator] = [np.random.default_rng() for _ in range(n)]
        # the delays' per-step draws come from a side stream of each episode's generator, so the
        # episode's own stream (targets, scenario draws) is the nominal one: a delay sweep's points
        # run the same targets as its nominal point (see _side_stream)
        self.delay_rngs: List[np.random.Generator] = [np.random.default_rng() for _ in range(n)]
        # per env (seed, next episode index, stride) under the per-episode seeding scheme, else None
        self.episode_seeds: List[Optional[Tuple[int, int, int]]] = [None] * n

        self.episodes = np.zeros(n, int)  # episodes started per env (the target pool counts them)
        self._load_target_pool(target_pool, target_pool_episodes)
        self.t = np.zeros(n, int)
        self.target_pos0 = np.zeros((n, 3))
        self.target_rot0 = np.tile(np.eye(3), (n, 1, 1))
        self.goal = np.full((n, 6), np.nan)  # the true target's goal configuration, solved at reset
        self.obs_goal = np.full((n, 6), np.nan)  # the perceived target's (the observation's), see _track_goal
        self.qdot_cmd = np.zeros((n, 6))
        self.action = np.zeros((n, 9))  # executed (after an action delay)
        self.prev_sent_action = np.zeros((n, 9))  # the action the agents sent at the preceding step
        self.bus_torque_cmd = np.zeros((n, 3))  # commanded bus torque (N m), the base agent's history input
        self.fresh_obs = {k: np.zeros((n, self.obs_dims[k]), np.float32) for k in AGENTS}  # undelayed, this step
        # Under an observation delay the measurements that info publishes (what the priors and any
        # controller read: joint angles and rates, bus and end-effector pose, the observed target)
        # are delayed with the observation: on a delayed step, the preceding step's own values.
        self.delay_measurements = self.scenario.may_use("obs_delay")
        self.fresh_meas: Dict[str, np.ndarray] = {}  # this step's undelayed measurements
        self.seen_meas: Dict[str, np.ndarray] = {}  # what info publishes
        self.bus_torque = np.zeros((n, 3))
        self.success_run = np.zeros(n, int)
        self.joint_limited = np.zeros((n, 6), bool)
        self.joint_stop_cut = np.zeros(n)
        self.joint_torques = np.zeros((n, 6))
        self.collision_pairs: List[list] = [[] for _ in range(n)]
        self.history = {k: np.zeros((n, self.episode_steps)) for k in ("e_pos", "e_ori", "e_att", "collision", "joint_stop")}
        self.prev: Dict[str, np.ndarray] = {}
        self.obs = {k: np.zeros((n, self.obs_dims[k]), np.float32) for k in AGENTS}
        self.state: Dict[str, np.ndarray] = {}
        self.started = np.zeros(n, bool)
        self.seen_target = (self.target_pos0.copy(), self.target_rot0.copy())  # perceived target, see _observe

    # =========================================================================================
    # reset
    # =========================================================================================

    def model_options(self) -> dict:
        """The options a model trained on this env depends on that its observation and action
        spaces do not show: ``{"goal_choice": ...}`` (which goal configuration the arm observes
        and a prior walks to), and the observation config the spaces were built from
        (``"observation"``: its groups, ``layout.ObservationConfig``). ``DualPPO`` saves them with
        the model and evaluation takes them as its defaults (``sb3_dacmp.evaluation.model_env_kwargs``)."""
        return {"goal_choice": self.goal_choice, "observation": self.observation_config.to_list()}
    def _check_target(self, pos, quat, pos_name: str, quat_name: str) -> Tuple[np.ndarray, np.ndarray]:
        """A given target (position, unit quaternion x, y, z, w) checked against the workspace, as
        (position, rotation matrix)."""
        pos = check_vector(pos, 3, pos_name)
        quat = check_vector(quat, 4, quat_name)
        if abs(np.linalg.norm(quat) - 1.0) > 1e-3:
            raise ValueError(f"{quat_name} must be a unit quaternion (x, y, z, w), got {quat.tolist()}")
        rel = pos - self.origin
        dist = float(np.linalg.norm(rel))
        lo, hi = self.workspace
        if not (lo - 1e-9 <= dist <= hi + 1e-9 and rel[2] >= -1e-9):
            raise ValueError(
                f"{pos_name} {np.round(pos, 4).tolist()} lies outside the workspace: targets must be "
                f"{lo}-{hi} m from the arm mount {self.origin.tolist()} (it is {dist:.3f} m) and not below it "
                f"(z >= {self.origin[2]}); build the env with another workspace=(inner, outer) to widen it")
        return pos, quat_to_matrix(quat)

    def _load_target_pool(self, pool, episodes) -> None:
        """``target_pool`` / ``target_pool_episodes`` (see the env's docstring): the pool's targets
        as ``(P, 3)`` positions and ``(P, 3, 3)`` rotations, each checked like a reset option."""
        self.target_pool: Optional[Tuple[np.ndarray, np.ndarray]] = None
        self.target_pool_episodes: Optional[int] = None
        if pool is None:
            if episodes is not None:
                raise ValueError(f"target_pool_episodes={episodes!r} needs a target_pool")
            return
        if episodes is not None and (isinstance(episodes, bool) or not isinstance(episodes, (int, np.integer)) or episodes < 1):
            raise ValueError(f"target_pool_episodes must be None (every episode) or an integer >= 1, got {episodes!r}")
        source = pool
        if isinstance(pool, (str, bytes)) or hasattr(pool, "__fspath__"):
            try:
                with np.load(pool) as data:
                    pool = {k: data[k] for k in ("target_pos", "target_quat") if k in data.files}
            except (OSError, ValueError) as e:
                raise ValueError(f"target_pool {str(source)!r} is not a readable .npz file ({e})") from None
        if not isinstance(pool, Mapping) or not {"target_pos", "target_quat"} <= set(pool):
            raise ValueError(f"target_pool must be a path to an .npz file or a mapping with arrays 'target_pos' (P, 3) and "
                             f"'target_quat' (P, 4); got {type(source).__name__}"
                             + (f" with keys {sorted(pool)}" if isinstance(pool, Mapping) else ""))
        pos, quat = np.asarray(pool["target_pos"], float), np.asarray(pool["target_quat"], float)
        if pos.ndim != 2 or pos.shape[1:] != (3,) or len(pos) < 1 or quat.shape != (len(pos), 4):
            raise ValueError(f"target_pool needs target_pos of shape (P, 3) and target_quat (P, 4) with P >= 1, got "
                             f"{pos.shape} and {quat.shape}")
        checked = [self._check_target(p, q, f"target_pool target_pos[{j}]", f"target_pool target_quat[{j}]")
                   for j, (p, q) in enumerate(zip(pos, quat))]
        self.target_pool = (np.stack([c[0] for c in checked]), np.stack([c[1] for c in checked]))
        self.target_pool_episodes = None if episodes is None else int(episodes)

    def _pool_draw(self, i: int) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """Env ``i``'s next target from the pool (one draw from its episode generator), or None
        when there is no pool or its first ``target_pool_episodes`` episodes are over."""
        if self.target_pool is None or (self.target_pool_episodes is not None and self.episodes[i] >= self.target_pool_episodes):
            return None
        j = int(self.rngs[i].integers(len(self.target_pool[0])))
        return self.target_pool[0][j].copy(), self.target_pool[1][j].copy()

    def set_episode_seeds(self, i: int, seed: Optional[int], first: int = 0, stride: int = 1) -> None:
        """Seed env ``i``'s episodes one by one: its next episode is episode ``first`` of
        ``seed``, then ``first + stride``, ... — episode k's generator is
        ``default_rng(SeedSequence([seed, k]))``, whatever env or batch runs it; ``seed=None``
        returns to the env's own stream (SB3's scheme: one generator per env)."""
        if seed is None:
            self.episode_seeds[i] = None
            return
        for name, v, low in (("seed", seed, 0), ("first", first, 0), ("stride", stride, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        self.episode_seeds[i] = (int(seed), int(first), int(stride))

    def _episode_rng(self, i: int, rng: np.random.Generator) -> np.random.Generator:
        spec = self.episode_seeds[i]
        if spec is None:
            return rng
        seed, k, stride = spec
        self.episode_seeds[i] = (seed, k + stride, stride)
        return np.random.default_rng(np.random.SeedSequence([seed, k]))

    def reset_env(self, i: int, rng: np.random.Generator, options: Optional[Mapping[str, Any]] = None) -> None:
        """Start a new episode in env ``i`` with generator ``rng`` (kept for the episode)."""
        self.reset_envs([i], [rng], [options])

    def reset_envs(self, idx, rngs, options_list) -> None:
        """Start new episodes in envs ``idx``, each with its generator and reset options.

        Each env draws from its own generator in a fixed order (scenario draws, then one target
        per try), so an episode depends only on its env's seed; the inverse kinematics of all
        envs' targets is solved in one batch.
        """
        idx = list(idx)
        q0s, fixed = {}, {}
        for i, rng, options in zip(idx, rngs, options_list):
            options = dict(options or {})
            unknown = sorted(set(options) - set(RESET_OPTIONS))
            if unknown:
                raise ValueError(f"unknown reset option(s) {unknown}; accepted options are {list(RESET_OPTIONS)}")
            if ("target_pos" in options) != ("target_quat" in options):
                raise ValueError("reset options 'target_pos' and 'target_quat' must be given together")
            q0 = self.initial_joint_angles
            if "joint_angles" in options:
                q0 = check_joint_angles(options["joint_angles"], "options['joint_angles']")
            if "target_pos" in options:
                fixed[i] = self._check_target(options["target_pos"], options["target_quat"], "options['target_pos']",
                                              "options['target_quat']")
            self.rngs[i] = rng = self._episode_rng(i, rng)
            if self.scenario.may_use("obs_delay", "action_delay"):
                self.delay_rngs[i] = _side_stream(rng)
            self.sc.draw(i, rng, _side_stream(rng, "randomize") if self.scenario.randomize is not None else None)
            self.backend.set_bus_mass_scale(i, 1.0 + self.sc.values["base_mass_variation"][i])
            self.backend.reset(i, q0)
            q0s[i] = q0
        hit = self.backend.in_collision(np.array(idx), np.stack([q0s[i] for i in idx]))
        if hit.any():
            q0 = q0s[idx[int(np.flatnonzero(hit)[0])]]
            raise ValueError(f"the initial joint angles {np.round(q0, 4).tolist()} put the arm in collision")

        targets: Dict[int, tuple] = {}
        goals: Dict[int, Optional[np.ndarray]] = {}
        for i in idx:  # a target pool's episodes: their target drawn from the pool (kept as a given one)
            if i not in fixed:
                drawn = self._pool_draw(i)
                if drawn is not None:
                    fixed[i] = drawn
        if fixed:  # given targets: solved once, kept whether reachable or not
            keys = list(fixed)
            draws = {i: fixed[i] for i in keys}
            goals.update(self._reachable(draws, q0s))
            targets.update({i: fixed[i] for i in keys})
        pending = [i for i in idx if i not in fixed]
        for _ in range(self.max_target_tries):
            if not pending:
                break
            draws = {}
            for i in pending:
                draws[i] = task.sample_target(self.rngs[i], self.origin, *self.workspace)
            found = self._reachable(draws, q0s)
            for i in pending:
                if found[i] is not None:
                    targets[i], goals[i] = draws[i], found[i]
            pending = [i for i in pending if found[i] is None]
        if pending:
            raise RuntimeError(f"no reachable target found in {self.max_target_tries} draws")

        for i in idx:
            self.target_pos0[i], self.target_rot0[i] = targets[i]
            self.goal[i] = np.nan if goals[i] is None else goals[i]
            self.t[i] = 0
            self.qdot_cmd[i] = 0.0
            self.action[i] = self.prev_sent_action[i] = 0.0
            self.bus_torque[i] = self.bus_torque_cmd[i] = 0.0
            self.success_run[i] = 0
            self.joint_limited[i] = False
            self.joint_stop_cut[i] = 0.0
            self.joint_torques[i] = 0.0
            self.collision_pairs[i] = []
            for h in self.history.values():
                h[i] = 0.0
            self.started[i] = True
            self.episodes[i] += 1
        moving = self.sc.moving() if self.goal_moves else np.zeros(self.num_envs, bool)
        still = [i for i in idx if not moving[i]]
        self.obs_goal[still] = self.goal[still]
        if moving[idx].any():  # the goal configuration of the target as perceived at step 0
            tpos, trot = self.sc.perceived_target(self.t, self.target_pos0, self.sc.target_rotation(self.t, self.target_rot0))
            seen = self._reachable({i: (tpos[i], trot[i]) for i in idx if moving[i]}, q0s)
            for i in seen:
                self.obs_goal[i] = np.nan if seen[i] is None else seen[i]

    def _reachable(self, draws: Dict[int, tuple], q0s: Dict[int, np.ndarray]) -> Dict[int, Optional[np.ndarray]]:
        """Per env: the goal configuration of its drawn target, or None — of its collision-free
        fixed-base IK solutions the nearest (by the largest joint displacement), or with
        ``goal_choice="attitude"`` the one whose straight joint path turns the bus least
        (``momentum.pick_goal``).

        At reset the bus frame is the inertial frame, so the arm base frame is the inertial
        frame shifted by the mount offset.
        """
        keys = list(draws)
        pos = np.stack([draws[i][0] for i in keys]) - self.origin
        rot = np.stack([draws[i][1] for i in keys])
        q, ok = analytic_ik(pos, rot)
        per_env = dict(zip(keys, ik_candidates_batch(q, ok, np.stack([q0s[i] for i in keys]))))
        free: Dict[int, list] = {i: [] for i in keys}
        if self.backend.vectorized:  # one call for every candidate of every env
            owners = [i for i in keys for _ in per_env[i]]
            if owners:
                hit = self.backend.in_collision(np.array(owners), np.stack([c for i in keys for c in per_env[i]]))
                for i, c, h in zip(owners, [c for i in keys for c in per_env[i]], hit):
                    if not h:
                        free[i].append(c)
        else:  # one query at a time; the nearest rule stops at the first free candidate
            for i in keys:
                for c in per_env[i]:
                    if not self.backend.in_collision(np.array([i]), c[None])[0]:
                        free[i].append(c)
                        if self.goal_choice == "nearest":
                            break
        return {i: pick_goal(q0s[i], free[i], self.goal_choice) for i in keys}

    def _track_goal(self, s: Dict[str, np.ndarray]) -> None:
        """Re-solve the observed goal configuration for the target as perceived now.

        Of the perceived target's fixed-base IK solutions (and their 2pi-shifted equivalents) the
        one nearest to the preceding observed goal, by the largest joint displacement, so the
        goal moves continuously along one solution branch as the target turns or its observation
        error fades (from the current configuration where there was none). Only the reset's
        solution is checked for collisions; a pose out of reach gives no goal (0 in the
        observation), as at reset.
        """
        rows = np.flatnonzero(self.sc.moving())  # the others' perceived target stands still (randomised episodes)
        if not len(rows):
            return
        tpos, trot = self.sc.perceived_target(self.t, s["target_pos"], s["target_rot"])
        q, ok = analytic_ik(tpos[rows] - self.origin, trot[rows])
        prev = self.obs_goal[rows]
        cands = ik_candidates_batch(q, ok, np.where(np.isnan(prev).any(1)[:, None], s["q"][rows], prev))
        for i, c in zip(rows, cands):
            self.obs_goal[i] = c[0] if len(c) else np.nan

    def refresh(self, idx: np.ndarray) -> None:
        """Read the backend state after resets of envs ``idx``: errors, previous values, obs."""
        state = self._read_state()
        if not self.prev:
            self.prev = {k: v.copy() for k, v in state.items()}
        for k, v in state.items():
            self.prev[k][idx] = v[idx]
        self.state = state
        obs = self._observe(state)
        for k in AGENTS:
            self.obs[k][idx] = obs[k][idx]
            self.fresh_obs[k][idx] = obs[k][idx]
        if self.delay_measurements:
            meas = self._measured(state)
            if not self.fresh_meas:
                self.fresh_meas = {k: v.copy() for k, v in meas.items()}
                self.seen_meas = {k: v.copy() for k, v in meas.items()}
            for k, v in meas.items():
                self.fresh_meas[k][idx] = v[idx]
                self.seen_meas[k][idx] = v[idx]

    # =========================================================================================
    # step
    # =========================================================================================
    def step(self, actions: Dict[str, np.ndarray]) -> Tuple[np.ndarray, np.ndarray, List[Dict[str, Any]]]:
        """Advance every env one control step.

        :param actions: validated, normalised actions ``{"manipulator": (B, 6), "base": (B, 3)}``
        :return: rewards (B,), truncated flags (B,), infos (list of B dicts)
        """
        if not self.started.all():
            raise RuntimeError("call reset() before step()")
        if np.any(self.t >= self.episode_steps):
            raise RuntimeError("the episode is over (truncated); call reset()")
        sc, t = self.sc, self.t.copy()
        a = np.concatenate([actions["manipulator"], actions["base"]], axis=1)
        repeat = sc.repeat_action(t, self.delay_rngs)
        sent = a  # what the agents sent at this step
        a = np.where(repeat[:, None], self.prev_sent_action, sent)  # one step stale, not a chain
        self.prev_sent_action = sent
        self.action = a

        # Physical scaling (section 3.2.2), faults, joint stops.
        qdot = sc.joint_velocities(model.JOINT_VELOCITY_LIMIT * a[:, :6])
        q = self.state["q"]
        lo = (-model.JOINT_LIMITS - q) / self.control_dt
        hi = (model.JOINT_LIMITS - q) / self.control_dt
        self.joint_limited = (qdot < lo) | (qdot > hi)
        requested, qdot = qdot, np.clip(qdot, lo, hi)
        # commanded speed the stops cut off, summed over joints, in units of the velocity limit
        self.joint_stop_cut = np.abs(requested - qdot).sum(1) / model.JOINT_VELOCITY_LIMIT
        bus_rot = self.prev["bus_rot"]
        omega_body = np.einsum("nji,nj->ni", bus_rot, self.prev["bus_ang_vel"])
        self.bus_torque_cmd = model.BUS_TORQUE_LIMIT * a[:, 6:]
        torques, delivered = sc.bus_torques(t, self.bus_torque_cmd, omega_body)
        self.joint_torques = self.backend.step(qdot, torques)

        self.t += 1
        prev_qdot_cmd, self.qdot_cmd = self.qdot_cmd, qdot
        self.bus_torque = delivered
        state = self._read_state()
        self.collision_pairs = self.backend.contacts()
        collision = np.array([bool(c) for c in self.collision_pairs])

        cfg, prev = self.reward_config, self.prev
        terms_m = task.manipulator_reward_terms(state["e_pos"], state["e_ori"], prev["e_ori"], qdot, prev_qdot_cmd, cfg, collision,
                                                self.joint_stop_cut, state["e_att"], state.get("e_fc"), prev.get("e_fc"))
        terms_b = task.base_reward_terms(state["e_att"], prev["e_att"], state["euler"], prev["euler"], cfg, state["e_pos"], state["e_ori"])
        r_m, r_b = sum(terms_m.values()), sum(terms_b.values())
        ok = task.within_thresholds(state["e_pos"], state["e_ori"], state["e_att"], cfg)
        self.success_run = np.where(ok, self.success_run + 1, 0)
        col = self.t - 1
        rows = np.arange(self.num_envs)
        for k in ("e_pos", "e_ori", "e_att"):
            self.history[k][rows, col] = state[k]
        self.history["collision"][rows, col] = collision
        self.history["joint_stop"][rows, col] = self.joint_limited.any(1)
        self.prev = state
        self.state = state

        if self.goal_moves:
            self._track_goal(state)
        obs = self._observe(state)
        keep = sc.repeat_observation(t, self.delay_rngs)
        for k in AGENTS:  # a delayed observation is the preceding step's own (undelayed) one
            self.obs[k] = np.where(keep[:, None], self.fresh_obs[k], obs[k])
            self.fresh_obs[k] = obs[k]
        if self.delay_measurements:
            meas = self._measured(state)
            self.seen_meas = {k: np.where(keep.reshape((-1,) + (1,) * (v.ndim - 1)), self.fresh_meas[k], v)
                              for k, v in meas.items()}
            self.fresh_meas = meas
        truncated = self.t >= self.episode_steps
        # Python floats per env from one tolist() per array (cheaper than float(v[i]) each); the
        # per-env dicts are made when an info entry is read (infos.StepInfo)
        r_m_l, r_b_l = np.asarray(r_m, float).tolist(), np.asarray(r_b, float).tolist()
        tm = {k: np.asarray(v, float).tolist() for k, v in terms_m.items()}
        tb = {k: np.asarray(v, float).tolist() for k, v in terms_b.items()}
        # per-step costs (constrained RL, e.g. DualPPO's cost_constraints): the bus attitude above
        # its threshold; above it by more than the bus torque could still take back before the
        # episode ends (task.attitude_recovery_margin, nominal bus); a contact with the spacecraft
        # or between links
        att_cost = (state["e_att"] > cfg.eps_att).astype(float).tolist()
        margin = task.attitude_recovery_margin(self.episode_steps - self.t, self.control_dt, model.BUS_TORQUE_LIMIT,
                                               model.BUS_INERTIA)
        unrecoverable_cost = (state["e_att"] > cfg.eps_att + margin).astype(float).tolist()
        contact_cost = collision.astype(float).tolist()
        infos = self.infos({
            "rewards": lambda i: {"manipulator": r_m_l[i], "base": r_b_l[i]},
            "costs": lambda i: {"attitude": att_cost[i], "attitude_unrecoverable": unrecoverable_cost[i],
                                "contact": contact_cost[i]},
            "reward_terms": lambda i: {"manipulator": {k: v[i] for k, v in tm.items()}, "base": {k: v[i] for k, v in tb.items()}},
        })
        for i in np.flatnonzero(truncated):
            h = {k: v[i] for k, v in self.history.items()}
            infos[i]["episode_metrics"] = task.episode_metrics(h["e_pos"], h["e_ori"], h["e_att"], h["collision"] > 0, cfg,
                                                               joint_stop=h["joint_stop"] > 0)
        return r_m + r_b, truncated, infos

    # =========================================================================================
    # state, observation, info
    # =========================================================================================
    def _read_state(self) -> Dict[str, np.ndarray]:
        s = dict(self.backend.state())
        s["bus_rot"] = quat_to_matrix(s["bus_quat"])
        s["target_pos"] = self.target_pos0.copy()
        s["target_rot"] = self.sc.target_rotation(self.t, self.target_rot0)
        s["e_pos"], s["e_ori"] = task.pose_errors(s["ee_pos"], s["ee_rot"], s["target_pos"], s["target_rot"])
        s["e_att"], s["euler"] = task.attitude_error(s["bus_rot"])
        if self.reward_config.k_forecast:  # the arm's forecast shaping (RewardConfig.k_forecast)
            # the rotation is kept with the goal it was made for: the observation reuses it when it
            # forecasts to the same goal (no perception error), rather than computing it twice
            s["fc_goal"] = self.goal.copy()
            s["fc_rot"] = task.attitude_forecast_rotation(s["bus_rot"], s["q"], s["fc_goal"])
            s["e_fc"] = rotation_angle(s["fc_rot"])  # = task.attitude_forecast
        return s

    def _observe(self, s: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        tpos, trot = self.sc.perceived_target(self.t, s["target_pos"], s["target_rot"])
        self.seen_target = (tpos, trot)  # published in the infos (the experts plan on it)
        e_pos, e_ori = task.pose_errors(s["ee_pos"], s["ee_rot"], tpos, trot)
        ee_rot_t = np.swapaxes(s["ee_rot"], -1, -2)
        # the forecast to the goal configuration of the target as perceived (the present error where none)
        forecast = None
        if self.forecast_obs or self.base_forecast_obs:
            same = "fc_rot" in s and np.array_equal(s["fc_goal"], self.obs_goal, equal_nan=True)
            forecast = rotation_log(s["fc_rot"] if same else task.attitude_forecast_rotation(s["bus_rot"], s["q"], self.obs_goal))
        manip = np.concatenate(  # in the order of layout.MANIPULATOR (+ GOAL_JOINTS)
            [
                s["ee_pos"] - self.origin,
                rot6(s["ee_rot"]),
                tpos - self.origin,
                rot6(trot),
                tpos - s["ee_pos"],
                rot6(ee_rot_t @ trot),
                e_pos[:, None],
                e_ori[:, None],
                s["q"],
                s["qdot"],
            ]
            + ([np.nan_to_num(self.obs_goal - s["q"])] if self.goal_joint_obs else [])  # 0 where no goal
            + ([s["euler"], np.einsum("nji,nj->ni", s["bus_rot"], s["bus_ang_vel"]), s["e_att"][:, None]] if self.bus_obs else [])
            + ([self._bus_coupling(s["q"])] if self.coupling_obs else [])
            + ([forecast] if self.forecast_obs else [])
            + ([task.attitude_forecast_gradient(s["bus_rot"], s["q"], self.obs_goal,
                                                            segments=task.FORECAST_GRADIENT_SEGMENTS)] if self.forecast_grad_obs else []),
            axis=1,
        )
        # tau_{b,t-1} of the paper's base state: the torque the agent commanded (not what faulty
        # actuators delivered, which would show the fault to the agent; identical when nominal)
        base = np.concatenate([rot6(s["bus_rot"]), s["q"][:, :3], s["qdot"][:, :3], self.bus_torque_cmd]
                              + ([forecast] if self.base_forecast_obs else []), axis=1)
        return {"manipulator": manip.astype(np.float32), "base": base.astype(np.float32)}

    def _bus_coupling(self, q: np.ndarray) -> np.ndarray:
        """``layout.COUPLING``: -I^-1 H at the joint angles ``q`` (n, 6), nominal bus mass (what the
        arm can know of its robot, also under a mass-variation scenario), flattened row-major."""
        from . import kernels

        out = np.empty((len(q), 3, 6))
        kernels.bus_coupling(np.ascontiguousarray(q, dtype=np.float64), out)
        return out.reshape(len(q), 18)

    def make_relabeller(self):
        """A :class:`~envs.space_manipulator.relabel.HindsightRelabeller` with this task's reward and workspace."""
        return HindsightRelabeller(self.reward_config, self.workspace, goal_joint_obs=self.goal_joint_obs, bus_obs=self.bus_obs,
                                   coupling_obs=self.coupling_obs, goal_choice=self.goal_choice, forecast_obs=self.forecast_obs,
                                   forecast_grad_obs=self.forecast_grad_obs)

    def observation(self, i: int) -> Dict[str, np.ndarray]:
        return {k: self.obs[k][i].copy() for k in AGENTS}

    def _target_views(self, s: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        """The true target in the bus frame and the target as the agents observe it (offset by the
        target observation errors while they last; the true target otherwise), what a fair prior
        plans on."""
        bus_rot_t = np.swapaxes(s["bus_rot"], -1, -2)
        rel = np.einsum("nij,nj->ni", bus_rot_t, s["target_pos"] - s["bus_pos"])
        seen_pos, seen_rot = self.seen_target
        target_quat, target_quat_base = matrix_to_quat(s["target_rot"]), matrix_to_quat(bus_rot_t @ s["target_rot"])
        if seen_pos is s["target_pos"] and seen_rot is s["target_rot"]:  # no observation error: the true target
            seen_rel, seen_quat, seen_quat_base = rel, target_quat, target_quat_base
        else:
            seen_rel = np.einsum("nij,nj->ni", bus_rot_t, seen_pos - s["bus_pos"])
            seen_quat, seen_quat_base = matrix_to_quat(seen_rot), matrix_to_quat(bus_rot_t @ seen_rot)
        return {"target_quat": target_quat, "target_pos_base": rel, "target_quat_base": target_quat_base,
                "observed_target_pos": seen_pos, "observed_target_quat": seen_quat,
                "observed_target_pos_base": seen_rel, "observed_target_quat_base": seen_quat_base}

    @staticmethod
    def _measured_views(s: Dict[str, np.ndarray], targets: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        """What a controller on board measures (``MEASURED_KEYS``; views of ``s``): what an
        observation delay delays."""
        out = {"joint_angles": s["q"], "joint_velocities": s["qdot"], "base_pos": s["bus_pos"], "base_quat": s["bus_quat"],
               "base_euler": s["euler"], "base_ang_vel": s["bus_ang_vel"], "ee_pos": s["ee_pos"],
               "ee_quat": matrix_to_quat(s["ee_rot"])}
        out.update({k: targets[k] for k in MEASURED_TARGET_KEYS})
        return out

    def _measured(self, s: Dict[str, np.ndarray]) -> Dict[str, np.ndarray]:
        """This step's undelayed measurements, copied (kept for the next step's delay)."""
        return {k: np.array(v, copy=True) for k, v in self._measured_views(s, self._target_views(s)).items()}

    def infos(self, extra: Optional[Dict[str, Any]] = None) -> List[Dict[str, Any]]:
        """One info mapping per env (fresh arrays, safe to keep), each entry made when it is first
        read (:class:`~envs.space_manipulator.infos.StepInfo`); ``extra``: more entries, as
        functions of the env index. Under an observation delay the measurement entries
        (``MEASURED_KEYS``) of a delayed step are the preceding step's, as the observation is; the
        errors, metrics and true target entries are always this step's."""
        s = self.state
        t = self._target_views(s)
        delayed = self.delay_measurements and self.seen_meas
        arrays = {
            **(self.seen_meas if delayed else self._measured_views(s, t)),
            "joint_velocity_command": self.qdot_cmd,
            # what the agents sent (rad/s), before an action delay, efficiency loss or the joint stops:
            # what a controller knows it commanded, where joint_velocity_command is what the joints were driven at
            "joint_velocity_sent": model.JOINT_VELOCITY_LIMIT * self.prev_sent_action[:, :6],
            "joint_limited": self.joint_limited,
            "joint_stop_cut": self.joint_stop_cut,
            "joint_torques": self.joint_torques,
            "bus_torque": self.bus_torque,
            "target_pos": s["target_pos"],
            "target_quat": t["target_quat"],
            "target_pos_base": t["target_pos_base"],
            "target_quat_base": t["target_quat_base"],
            "goal_joint_angles": self.goal,
            "observed_goal_joint_angles": self.obs_goal,
            "wheel_momentum": self.sc.wheel_momentum,
        }
        arrays = {k: np.array(v, copy=True) for k, v in arrays.items()}  # one copy, rows are views
        no_goal = np.isnan(self.goal).any(1).tolist()
        success = (self.success_run >= task.SUCCESS_HOLD_STEPS).tolist()
        step, e_pos, e_ori, e_att = (np.asarray(x).tolist() for x in (self.t, s["e_pos"], s["e_ori"], s["e_att"]))
        pairs = list(self.collision_pairs)  # a reset later in the step replaces entries of the env's list
        makers = {k: v.__getitem__ for k, v in arrays.items()}
        goal = arrays["goal_joint_angles"]
        makers["goal_joint_angles"] = lambda i: None if no_goal[i] else goal[i]
        seen_goal, no_seen_goal = arrays["observed_goal_joint_angles"], np.isnan(self.obs_goal).any(1).tolist()
        makers["observed_goal_joint_angles"] = lambda i: None if no_seen_goal[i] else seen_goal[i]
        makers.update(
            step=lambda i: int(step[i]), e_pos=e_pos.__getitem__, e_ori=e_ori.__getitem__, e_att=e_att.__getitem__,
            is_success=success.__getitem__, collision=lambda i: bool(pairs[i]), collision_pairs=lambda i: list(pairs[i]),
        )
        if extra:
            makers.update(extra)
        return InfoBatch(self.num_envs, makers).infos()
