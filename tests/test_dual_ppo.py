"""DualPPO in the sb3-contrib spirit: tiny networks, a few hundred steps, round trips."""

import copy

import numpy as np
import pytest
import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from stable_baselines3.common.callbacks import BaseCallback

from sb3_dacmp import DualAgentPolicy, DualPPO
from sb3_dacmp.experts import ExpertPolicy
from sb3_dacmp.dual_ppo.guidance import Guidance, GuidanceSchedule

FAST_EXPERT = {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}}
TINY = dict(net_arch=[16, 16])


def make_model(n_envs=4, **kw):
    venv = SpaceManipulatorVecEnv(n_envs, episode_steps=10)
    args = dict(n_steps=20, batch_size=40, n_epochs=2, expert=FAST_EXPERT, k_g=2, policy_kwargs=TINY, seed=0)
    args.update(kw)
    return DualPPO("DualAgentPolicy", venv, **args)


def test_learn_runs_on_the_real_env_with_per_agent_networks():
    model = make_model(policy_kwargs=dict(net_arch=[16, 16], agent_kwargs={"base": {"net_arch": [8]}}))
    model.learn(160)
    assert model.num_timesteps == 160 and model.n_updates_done == 2
    base = model.policy.policies["base"].mlp_extractor.policy_net
    assert [m.out_features for m in base if isinstance(m, th.nn.Linear)] == [8]
    groups = {g["name"]: g["lr"] for g in model.policy.policies["manipulator"].optimizer.param_groups}
    assert groups == {"actor": 2e-4, "critic": 1e-4}


def test_paper_network_sizes_by_default():
    model = make_model(policy_kwargs={})
    sizes = {
        a: [m.out_features for m in model.policy.policies[a].mlp_extractor.value_net if isinstance(m, th.nn.Linear)]
        for a in ("manipulator", "base")
    }
    assert sizes == {"manipulator": [256, 256, 128], "base": [32, 128, 32]}
    assert isinstance(model.policy.policies["base"].mlp_extractor.policy_net[1], th.nn.Tanh)


def test_save_load_round_trip(tmp_path):
    model = make_model()
    model.learn(80)
    obs = model.env.reset()
    before, _ = model.predict(obs, deterministic=True)
    path = tmp_path / "dual.zip"
    model.save(path)
    loaded = DualPPO.load(path, env=None)
    after, _ = loaded.predict(obs, deterministic=True)
    for b, a in zip(before, after):
        for k in b:
            np.testing.assert_allclose(b[k], a[k], atol=1e-6)
    for agent in ("manipulator", "base"):
        s0 = model.policy.policies[agent].optimizer.state_dict()["state"]
        s1 = loaded.policy.policies[agent].optimizer.state_dict()["state"]
        assert s0.keys() == s1.keys() and len(s0) > 0
        for key in s0:
            th.testing.assert_close(s0[key]["exp_avg"], s1[key]["exp_avg"])
        np.testing.assert_allclose(
            model.policy.normalizers[agent].mean.numpy(), loaded.policy.normalizers[agent].mean.numpy()
        )
    assert loaded.n_updates_done == model.n_updates_done and loaded.guidance.mode == "tesg"
    assert loaded.expert_config == model.expert_config
    # learning continues after load, with an env
    loaded.set_env(SpaceManipulatorVecEnv(4, episode_steps=10))
    loaded.learn(80, reset_num_timesteps=False)
    assert loaded.n_updates_done == model.n_updates_done + 1


def test_single_observation_gives_one_action_dict():
    model = make_model()
    obs = model.env.reset()
    action, _ = model.predict({k: v[0] for k, v in obs.items()})
    assert set(action) == {"manipulator", "base"} and action["manipulator"].shape == (6,)
    # the single observation's action is the batch's first row (values: tests/test_training_math.py)
    batch, _ = model.predict(obs, deterministic=True)
    single, _ = model.predict({k: v[0] for k, v in obs.items()}, deterministic=True)
    np.testing.assert_allclose(single["manipulator"], batch[0]["manipulator"], rtol=0, atol=1e-6)


def test_tesg_schedule_values_and_measured_expert_fraction():
    sched = GuidanceSchedule(k_g=15)
    assert sched(0) == pytest.approx(0.3) and sched(15) == pytest.approx(0.8) and sched(16) == 1.0
    assert sched(7) == pytest.approx(0.3 + 0.5 * 7 / 15)
    g = Guidance("tesg", sched)
    rng = np.random.default_rng(0)
    agent = {"manipulator": np.zeros((1000, 6)), "base": np.zeros((1000, 3))}
    expert = {"manipulator": np.ones((1000, 6)), "base": np.ones((1000, 3))}
    shares = []
    for _ in range(20):
        out, share = g.mix(5, agent, expert, rng)
        # one draw shared by both agents: rows switch together
        np.testing.assert_array_equal(out["manipulator"][:, 0], out["base"][:, 0])
        shares.append(share.mean())
    assert np.mean(shares) == pytest.approx(1 - sched(5), abs=0.01)
    assert g.mix(16, agent, expert, rng)[1].sum() == 0  # guidance over


def test_linear_blending_mixes():
    g = Guidance("linear", GuidanceSchedule(k_g=10))
    out, share = g.mix(0, {"base": np.full((2, 3), 1.0)}, {"base": np.full((2, 3), -1.0)}, np.random.default_rng(0))
    np.testing.assert_allclose(out["base"], 0.3 * 1.0 + 0.7 * -1.0)
    np.testing.assert_allclose(share, 0.7)


class CountingExpert(ExpertPolicy):
    """A user's own expert: always commands +0.5 on the arm, counts its resets."""

    agents = ("manipulator",)

    def __init__(self, n_envs=1):
        super().__init__(n_envs)
        self.resets = 0

    def _reset(self, env_index, info):
        self.resets += 1

    def _act(self, infos):
        return {"manipulator": np.full((self.n_envs, 6), 0.5)}


def test_executed_expert_actions_are_stored_with_current_log_probs():
    expert = CountingExpert(n_envs=4)
    model = make_model(expert=expert, k_g=4, guidance_p0=0.0, guidance_span=0.0)  # p(k) = 0: expert always
    _, callback = model._setup_learn(80, callback=None)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=20)
    buf = model.rollout_buffer["manipulator"]
    np.testing.assert_allclose(buf.actions, 0.5)  # every stored manipulator action is the expert's
    assert not np.allclose(model.rollout_buffer["base"].actions, 0.5)  # the base agent acts itself
    assert model.logger.name_to_value["guidance/expert_fraction"] == 1.0
    assert expert.resets == 4 * 3  # initial episodes + one new episode per env every 10 steps
    with th.no_grad():  # stored log-probabilities are the current policy's, of the executed actions
        obs = th.as_tensor(buf.observations.reshape(-1, 41))
        _, lp, _ = model.policy.evaluate_actions("manipulator", obs, th.as_tensor(buf.actions.reshape(-1, 6)))
    np.testing.assert_allclose(lp.numpy(), buf.log_probs.reshape(-1), rtol=1e-5, atol=1e-5)


def test_guidance_none_needs_no_expert_and_guidance_needs_one():
    model = make_model(guidance="none", expert=None)
    model.learn(80)
    assert model.expert is None
    # expert=None on the project's env means the paper prior it declares ...
    assert make_model(expert=None).expert_config["class"] == "sb3_dacmp.experts.paper_prior"
    # ... and explicit guidance on an env that declares no expert (nor is registered) needs one.
    venv = SpaceManipulatorVecEnv(2, episode_steps=10)
    venv.metadata = {"render_modes": []}  # as if it were another env: nothing declared
    venv.env_id = "SomebodyElses-v3"
    with pytest.raises(ValueError, match="needs an expert"):
        DualPPO("DualAgentPolicy", venv, guidance="tesg", n_steps=20, policy_kwargs=TINY)
    with pytest.raises(ValueError, match="guidance must be one of"):
        make_model(guidance="sometimes")
    with pytest.raises(ValueError, match="batch_size"):
        make_model(batch_size=10_000)


def test_tensorboard_has_per_agent_tags(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = make_model(tensorboard_log=str(tmp_path))
    model.learn(120)
    run = next(p for p in tmp_path.iterdir() if p.is_dir())
    acc = EventAccumulator(str(run))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("train/manipulator/policy_loss", "train/base/value_loss", "train/base/approx_kl",
                "train/manipulator/entropy", "train/manipulator/clip_frac", "train/base/explained_var",
                "guidance/p", "guidance/expert_fraction", "rollout/ASR", "rollout/ABAE",
                "reward/manipulator/pose", "reward/base/attitude"):
        assert tag in tags, tag


def test_eval_and_checkpoint_callbacks_work(tmp_path):
    from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback

    model = make_model()
    eval_env = SpaceManipulatorVecEnv(2, episode_steps=10)
    cb = [EvalCallback(eval_env, n_eval_episodes=2, eval_freq=20, verbose=0),
          CheckpointCallback(save_freq=20, save_path=str(tmp_path), name_prefix="dual")]
    model.learn(80, callback=cb)
    assert any(p.suffix == ".zip" for p in tmp_path.iterdir())
    assert cb[0].last_mean_reward != -np.inf


def test_same_seed_same_result():
    """With guidance and relabelling on; the expert is a deterministic script (the RRT*
    expert's planner has a time budget, so its plans depend on the machine's speed)."""
    from tests.test_resume import expert as scripted_expert

    a = make_model(expert=scripted_expert(4))
    a.learn(80)
    b = make_model(expert=scripted_expert(4))
    b.learn(80)
    assert a.relabeller is not None and a.rollout_stats["expert_fraction"] > 0
    for (n1, p1), (n2, p2) in zip(a.policy.state_dict().items(), b.policy.state_dict().items()):
        th.testing.assert_close(p1, p2)


class RecordRollout(BaseCallback):
    """Keeps what the relabeller needs, taken independently from the rollout's locals."""

    def __init__(self):
        super().__init__()
        self.rollouts, self.her, self.normalizers = [], [], []

    def _on_rollout_start(self):
        self.steps = []

    def _on_step(self):
        loc = self.locals
        terms = {int(i): np.asarray(loc["infos"][i]["terminal_observation"]["manipulator"]) for i in np.flatnonzero(loc["dones"])}
        cmds = np.stack([info["joint_velocity_command"] for info in loc["infos"]])
        self.steps.append((np.array(loc["raw"]["manipulator"]), cmds, terms))
        return True

    def _on_rollout_end(self):
        self.rollouts.append(self.steps)
        self.her.append(self.model._her_data)
        self.normalizers.append(copy.deepcopy(self.model.policy.normalizers["manipulator"]))


def test_hindsight_relabelling_adds_recomputed_episodes_for_the_first_updates():
    from envs.space_manipulator.relabel import HindsightRelabeller

    wide = HindsightRelabeller(workspace=(0.0, 5.0))  # every final pose accepted
    model = make_model(n_envs=2, n_steps=10, batch_size=20, guidance="none", expert=None, her_updates=1, relabeller=wide)
    cb = RecordRollout()
    model.learn(40, callback=cb)
    first, second = cb.her
    assert second is None  # relabelling ends after her_updates updates
    assert first["episodes"] == 2 and len(first["actions"]) == 20
    # an independent replay of the first rollout's two episodes (policy as after the first rollout)
    steps = cb.rollouts[0]
    ref_obs, ref_rewards = [], []
    for i in range(2):
        obs = np.stack([s[0][i] for s in steps] + [steps[-1][2][i]])
        cmds = np.stack([s[1][i] for s in steps])
        new_obs, rewards = wide.relabel(obs, {"joint_velocity_command": cmds})
        assert new_obs[-1, 27] < 1e-6  # the goal is the final flange pose
        ref_obs.append(new_obs[:-1])
        ref_rewards.append(rewards)
    got = first["observations"]
    assert got.shape == (20, 41)
    # the relabelled rewards went into the advantages through the GAE recursion (checked below;
    # returns = advantages + values holds by construction, so it is not a check)
    returns, values = first["returns"].numpy(), first["old_values"].numpy()
    for i in range(2):
        r = ref_rewards[i]
        ret = returns[10 * i : 10 * i + 10]
        v = values[10 * i : 10 * i + 10]
        adv = ret - v
        # GAE recursion: adv[t] = r[t] + gamma V[t+1] - V[t] + gamma lambda adv[t+1] (t < last)
        lhs = adv[:-1] - model.gamma * model.gae_lambda * adv[1:]
        np.testing.assert_allclose(lhs, r[:-1] + model.gamma * v[1:] - v[:-1], atol=1e-4)
        # the relabelled observations, normalised with the statistics of that moment
        expected = cb.normalizers[0](th.as_tensor(ref_obs[i])).numpy()
        np.testing.assert_allclose(got[10 * i : 10 * i + 10].numpy(), expected, atol=1e-4)


def test_her_updates_and_relabeller_are_validated():
    with pytest.raises(ValueError, match="her_updates"):
        make_model(her_updates=-1)
    with pytest.raises(ValueError, match="relabeller"):
        make_model(relabeller=42)


@pytest.mark.parametrize("vec", ["dummy", "subproc", "vecnormalize"])
def test_learns_on_sb3_vector_envs_of_the_gym_env(vec):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize

    import envs  # noqa: F401

    cls = SubprocVecEnv if vec == "subproc" else DummyVecEnv
    kwargs = {"start_method": "fork"} if vec == "subproc" else {}
    venv = make_vec_env("SpaceManipulator-v0", n_envs=2, seed=0, vec_env_cls=cls, vec_env_kwargs=kwargs,
                        env_kwargs={"backend": "momentum", "episode_steps": 10})
    if vec == "vecnormalize":  # observations only: DualPPO refuses norm_reward (tests/test_surface.py)
        venv = VecNormalize(venv, norm_reward=False)
    args = dict(n_steps=10, batch_size=20, n_epochs=1, expert=FAST_EXPERT, policy_kwargs=TINY, seed=0)
    if vec == "vecnormalize":  # normalised observations cannot be relabelled: relabelling off, said so
        model = DualPPO("DualAgentPolicy", venv, relabeller=None, **args)
        assert model.relabeller is None
    else:
        model = DualPPO("DualAgentPolicy", venv, **args)
        assert model.relabeller is not None  # found through get_attr on the wrapped gym env
    model.learn(40)
    assert model.num_timesteps == 40 and model.n_updates_done == 2
    venv.close()


class HoldStill(ExpertPolicy):
    """An expert defined in a test module: zero joint velocities and zero torque."""

    agents = ("manipulator", "base")

    def _reset(self, env_index, info):
        pass

    def _act(self, infos):
        return {"manipulator": np.zeros((self.n_envs, 6)), "base": np.zeros((self.n_envs, 3))}


def test_load_with_an_expert_that_cannot_be_rebuilt(tmp_path):
    model = make_model(n_envs=2, expert=HoldStill(2))
    model.learn(40)
    model.save(tmp_path / "m.zip")
    model.expert_config = {"class": "no_such_module.Expert", "kwargs": {}}
    model.save(tmp_path / "broken.zip")
    env = SpaceManipulatorVecEnv(2, episode_steps=10)
    with pytest.warns(UserWarning, match="could not be rebuilt"):
        loaded = DualPPO.load(tmp_path / "broken.zip", env=env)
    loaded.predict(env.reset())  # predicting needs no expert
    with pytest.raises(RuntimeError, match="expert="):
        loaded.learn(40, reset_num_timesteps=False)
    again = DualPPO.load(tmp_path / "broken.zip", env=env, expert=HoldStill(2))
    again.learn(40, reset_num_timesteps=False)
    assert again.n_updates_done == 2 and again.expert_config["class"].endswith("HoldStill")
    with pytest.raises(ValueError, match="ExpertPolicy instance"):
        DualPPO.load(tmp_path / "m.zip", env=env, expert="sb3_dacmp.experts.paper_prior")


def test_train_metrics_of_the_last_update_reach_tensorboard(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = make_model(tensorboard_log=str(tmp_path))
    model.learn(80)  # one rollout, one update: SB3 alone would never dump its train/* values
    acc = EventAccumulator(str(next(p for p in tmp_path.iterdir() if p.is_dir())))
    acc.Reload()
    assert [e.step for e in acc.Scalars("train/manipulator/policy_loss")] == [80]


def test_paper_metrics_callback_logs_periodic_evaluations(tmp_path):
    from sb3_dacmp.callbacks import PaperMetricsCallback

    model = make_model(n_envs=2, n_steps=10, batch_size=20)
    cb = PaperMetricsCallback(eval_every=2, episodes=4, env_kwargs={"backend": "momentum", "episode_steps": 10},
                              best_model_path=str(tmp_path / "best.zip"))
    model.learn(80, callback=cb)  # 4 updates: evaluations after updates 2 and 4 (the end)
    assert [r["update"] for r in cb.history] == [2, 4]
    # the logged figures are those of an independent evaluation of the model at that update
    from sb3_dacmp.evaluate import evaluate_model

    ref = evaluate_model(model, 4, seed=777, n_envs=4, env_kwargs={"backend": "momentum", "episode_steps": 10})
    for key in ("ASR", "SSR", "APE", "AOE", "ABAE", "collision_rate"):
        assert cb.history[-1][key] == ref[key], key
    assert (tmp_path / "best.zip").exists()
    with pytest.raises(ValueError, match="eval_every"):
        PaperMetricsCallback(eval_every=0)


def test_progress_bar(capsys):
    model = make_model(n_envs=2, n_steps=10, batch_size=20)
    model.learn(40, progress_bar=True)  # SB3's tqdm/rich bar with ETA
    assert model.num_timesteps == 40
    out = capsys.readouterr()
    assert "40/40" in out.out + out.err  # the bar reached the budget


def test_the_design_card_call_runs_with_the_paper_defaults():
    """``DualPPO("DualAgentPolicy", gym.make(...)).learn(...)`` as the mission states it: the
    buffer is the paper's C = 80 000 whatever the env count, N = C / 10, and the paper's prior
    (RRT*+PID) guides without being named. The run itself is shortened (n_steps) for the test."""
    import gymnasium as gym

    import envs  # noqa: F401  (registers the id)
    from sb3_dacmp import DualPPO
    from sb3_dacmp.experts import CompositeExpert

    env = gym.make("envs:SpaceManipulator-v0")
    model = DualPPO("DualAgentPolicy", env, _init_setup_model=False)
    assert (model.n_steps, model.n_envs) == (80_000, 1) and model.batch_size == 8_000
    assert model.guidance_mode == "tesg" and model.expert_config["class"] == "sb3_dacmp.experts.paper_prior"
    model = DualPPO("DualAgentPolicy", env, n_steps=60, seed=0)
    assert model.batch_size == 6 and isinstance(model.expert, CompositeExpert)
    model.learn(60)
    assert model.n_updates_done == 1 and model.num_timesteps == 60
    env.close()


def test_batched_env_gets_the_paper_buffer_and_prior():
    venv = SpaceManipulatorVecEnv(64)
    model = DualPPO("DualAgentPolicy", venv, _init_setup_model=False)
    assert model.n_steps == 1250 and model.batch_size == 8000 and model.guidance_mode == "tesg"
    venv3 = SpaceManipulatorVecEnv(3)
    assert DualPPO("DualAgentPolicy", venv3, _init_setup_model=False).n_steps == 26_667  # C rounded up


def test_unknown_env_runs_unguided_with_one_warning_and_bad_guidance_is_named_first():
    venv = SpaceManipulatorVecEnv(2)
    venv.metadata = {"render_modes": []}  # as if it were another env with the same spaces: it declares nothing ...
    venv.env_id = "SomebodyElses-v3"  # ... and nothing is registered for its id
    with pytest.warns(UserWarning, match="without guidance"):
        model = DualPPO("DualAgentPolicy", venv, n_steps=10)
    assert model.guidance_mode == "none" and model.expert is None
    with pytest.raises(ValueError, match="guidance must be one of"):
        DualPPO("DualAgentPolicy", venv, guidance="foo", batch_size=10**9)


class _SigmaLog(BaseCallback):
    """Each rollout's σ per agent, read while the rollout is collected."""

    def __init__(self):
        super().__init__()
        self.sigmas = []

    def _on_step(self) -> bool:
        if self.n_calls % self.model.n_steps == 1:
            self.sigmas.append({a: p.log_std.exp().detach().clone() for a, p in self.model.policy.policies.items()})
        return True


def test_sigma_schedule_sets_sigma_log_linearly_per_update_and_does_not_learn_it(tmp_path):
    sched = {"start": 0.5, "end": 0.02, "updates": 2}
    venv = SpaceManipulatorVecEnv(2)
    model = DualPPO("DualAgentPolicy", venv, n_steps=8, batch_size=8, n_epochs=2, guidance="none", her_updates=0, seed=0,
                    sigma_schedule=sched)
    assert model.sigma_at(0) == pytest.approx(0.5)
    assert model.sigma_at(1) == pytest.approx(0.1)  # the geometric midpoint of 0.5 and 0.02
    assert model.sigma_at(2) == pytest.approx(0.02) and model.sigma_at(7) == pytest.approx(0.02)
    weights = {a: [q.detach().clone() for q in p.mlp_extractor.parameters()] for a, p in model.policy.policies.items()}
    log = _SigmaLog()
    model.learn(3 * 16, callback=log)
    assert len(log.sigmas) == 3
    for k, sig in enumerate(log.sigmas):
        for agent, s in sig.items():
            assert th.allclose(s, th.full_like(s, model.sigma_at(k)), rtol=1e-6), (k, agent)
    for agent, policy in model.policy.policies.items():
        assert not policy.log_std.requires_grad
        assert any(not th.equal(a, b) for a, b in zip(weights[agent], policy.mlp_extractor.parameters()))  # the rest learns
    model.save(tmp_path / "m.zip")
    loaded = DualPPO.load(tmp_path / "m.zip", env=SpaceManipulatorVecEnv(2), device="cpu")
    assert loaded.sigma_schedule == sched and loaded.n_updates_done == 3
    assert all(not p.log_std.requires_grad for p in loaded.policy.policies.values())
    log2 = _SigmaLog()
    loaded.learn(16, callback=log2, reset_num_timesteps=False)
    assert all(th.allclose(s, th.full_like(s, 0.02), rtol=1e-6) for s in log2.sigmas[0].values())


@pytest.mark.parametrize("bad, match", [
    ({"start": 0.5, "end": 0.02}, "exactly the keys"),
    ({"start": 0.5, "end": 0.02, "updates": 10, "agents": ["base"]}, "exactly the keys"),
    ([0.5, 0.02, 10], "exactly the keys"),
    ({"start": 0.0, "end": 0.02, "updates": 10}, r"\['start'\] must be a finite number > 0"),
    ({"start": 0.5, "end": float("nan"), "updates": 10}, r"\['end'\] must be a finite number > 0"),
    ({"start": 0.5, "end": 0.02, "updates": 0}, r"\['updates'\] must be an integer >= 1"),
    ({"start": 0.5, "end": 0.02, "updates": 2.5}, r"\['updates'\] must be an integer >= 1"),
])
def test_sigma_schedule_refuses_bad_values(bad, match):
    with pytest.raises(ValueError, match=match):
        DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, guidance="none", sigma_schedule=bad)


def test_per_agent_sigma_schedule_sets_the_named_agents_sigma_and_leaves_the_others_learned(tmp_path):
    sched = {"base": {"start": 0.5, "end": 0.02, "updates": 2}}
    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=2, guidance="none", her_updates=0,
                    seed=0, sigma_schedule=sched, policy_kwargs={"log_std_init": -1.0})  # the manipulator's learned σ starts at e^-1
    assert model.sigma_at(1, "base") == pytest.approx(0.1) and model.sigma_at(1, "manipulator") is None
    with pytest.raises(ValueError, match="name the agent"):
        model.sigma_at(1)
    arm_start = model.policy.policies["manipulator"].log_std.detach().clone()
    assert th.allclose(arm_start, th.full_like(arm_start, -1.0))
    log = _SigmaLog()
    model.learn(3 * 16, callback=log)
    for k, sig in enumerate(log.sigmas):
        assert th.allclose(sig["base"], th.full_like(sig["base"], model.sigma_at(k, "base")), rtol=1e-6), k
    arm = model.policy.policies["manipulator"].log_std
    assert arm.requires_grad and not th.equal(arm.detach(), arm_start)  # learned: PPO's steps moved it
    assert not model.policy.policies["base"].log_std.requires_grad
    model.save(tmp_path / "m.zip")
    loaded = DualPPO.load(tmp_path / "m.zip", env=SpaceManipulatorVecEnv(2), device="cpu")
    assert loaded.sigma_schedule == sched
    assert not loaded.policy.policies["base"].log_std.requires_grad and loaded.policy.policies["manipulator"].log_std.requires_grad
    assert th.equal(loaded.policy.policies["manipulator"].log_std, arm.detach())


@pytest.mark.parametrize("bad, kwargs, match", [
    ({"bus": {"start": 0.5, "end": 0.02, "updates": 2}}, {}, r"names agents \['bus'\] this env does not have"),
    ({"base": {"start": 0.5, "end": 0.02}}, {}, r"sigma_schedule\['base'\] must be a dict with exactly the keys"),
    ({"base": {"start": 0.5, "end": -1.0, "updates": 2}}, {}, r"sigma_schedule\['base'\]\['end'\] must be a finite number > 0"),
    ({"base": {"start": 0.5, "end": 0.02, "updates": 2}}, {"agent_kwargs": {"base": {"log_std_init": -1.0}}}, "log_std_init"),
    ({"base": {"start": 0.5, "end": 0.02, "updates": 2}, "manipulator": {"start": 1.0, "end": 0.1, "updates": 2}},
     {"log_std_init": -1.0}, "log_std_init"),
])
def test_per_agent_sigma_schedule_refuses_unknown_agents_bad_values_and_overridden_inits(bad, kwargs, match):
    with pytest.raises(ValueError, match=match):
        DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, guidance="none", sigma_schedule=bad,
                policy_kwargs=kwargs)


def test_sigma_schedule_refuses_log_std_init_it_would_override():
    with pytest.raises(ValueError, match="log_std_init"):
        DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, guidance="none",
                sigma_schedule={"start": 0.5, "end": 0.02, "updates": 2}, policy_kwargs={"log_std_init": -1.0})


class _StepLog(BaseCallback):
    """Each rollout step's raw per-agent rewards, done flags and, at episode ends, the critics'
    values of the terminal observation (taken here, under the observation normaliser of that step)."""

    def __init__(self):
        super().__init__()
        self.steps = []

    def _on_step(self):
        infos, dones = self.locals["infos"], self.locals["dones"]
        agents = ("manipulator", "base")
        term_values = {}
        for i in np.flatnonzero(dones):
            obs = self.model.policy.agent_obs({b: np.asarray(infos[i]["terminal_observation"][b])[None] for b in agents})
            with th.no_grad():
                term_values[i] = {a: float(self.model.policy.predict_values(a, obs[a])[0, 0]) for a in agents}
        self.steps.append(({a: np.array([i["rewards"][a] for i in infos]) for a in agents}, np.array(dones), term_values))
        return True


def test_reward_scaling_divides_each_agents_rewards_by_its_running_return_std():
    """The buffer holds raw reward / std(discounted return) + the timeout bootstrap in critic
    units, the std recomputed here from the logged raw rewards, each agent its own."""
    model = make_model(n_envs=2, n_steps=25, guidance="none", her_updates=0, reward_scaling=True)
    log = _StepLog()
    _, callback = model._setup_learn(50, callback=log)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=25)
    assert len(log.steps) == 25 and sum(d.sum() for _, d, _ in log.steps) == 4  # 10-step episodes: two timeouts per env
    scales = {}
    for a in ("manipulator", "base"):
        ret, seen = np.zeros(2), []
        for r, d, _ in log.steps:
            ret = model.gamma * ret + r[a]
            seen.append(ret.copy())
            ret[d] = 0.0
        scales[a] = np.std(np.concatenate(seen))
        assert model.reward_scale(a) == pytest.approx(scales[a], rel=1e-4)  # (SB3's statistic has a 1e-4 prior count)
        expected = np.stack([r[a] for r, _, _ in log.steps]) / model.reward_scale(a)
        for t, (_, _, term_values) in enumerate(log.steps):
            for i, v in term_values.items():
                expected[t, i] += model.gamma * v[a]
        np.testing.assert_allclose(model.rollout_buffer[a].rewards, expected, rtol=1e-5, atol=1e-6)
    assert abs(np.log(scales["manipulator"] / scales["base"])) > 0.1  # two statistics, not one shared


def test_reward_scaling_applies_the_rollouts_scale_to_relabelled_episodes():
    from sb3_dacmp.dual_ppo.buffers import hindsight_samples

    model = make_model(n_envs=2, guidance="none")
    rng = np.random.default_rng(0)
    episodes = [(rng.normal(size=(n + 1, 41)).astype(np.float32), rng.normal(size=n), rng.uniform(-1, 1, (n, 6)), trunc)
                for n, trunc in ((5, True), (3, False))]
    scaled = hindsight_samples(episodes, model.policy, "manipulator", 0.96, 0.95, "cpu", reward_scale=4.0)
    by_hand = [(o, r / 4.0, act, tr) for o, r, act, tr in episodes]
    plain = hindsight_samples(by_hand, model.policy, "manipulator", 0.96, 0.95, "cpu")
    th.testing.assert_close(scaled["advantages"], plain["advantages"])
    th.testing.assert_close(scaled["returns"], plain["returns"])
    unscaled = hindsight_samples(episodes, model.policy, "manipulator", 0.96, 0.95, "cpu")
    assert not th.allclose(unscaled["returns"], scaled["returns"])


def test_reward_scaling_is_validated_and_off_by_default():
    model = make_model(n_envs=2, guidance="none")
    assert model.reward_scaling is False and model.reward_scale("manipulator") == 1.0
    with pytest.raises(ValueError, match="reward_scaling must be True or False"):
        make_model(n_envs=2, guidance="none", reward_scaling="return_std")


def test_gradient_norms_are_logged_per_agent_and_group_before_the_clip():
    model = make_model(n_envs=2, guidance="none", her_updates=0, grad_clip="separate", max_grad_norm=1e-6)
    _, callback = model._setup_learn(40, callback=None)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=20)
    model.train()
    logged = dict(model.logger.name_to_value)  # this update's values, before the logger dumps them
    for agent in ("manipulator", "base"):
        for group in ("actor", "critic"):
            # after the clip each group's norm would be 1e-6; the logged one is the gradient's own
            assert logged[f"train/{agent}/{group}_grad_norm"] > 1e-3, (agent, group)


def _squash_spaces():
    from gymnasium import spaces
    obs = spaces.Dict({"manipulator": spaces.Box(-np.inf, np.inf, (4,), np.float32), "base": spaces.Box(-np.inf, np.inf, (3,), np.float32)})
    act = spaces.Dict({"manipulator": spaces.Box(np.array([0.0, -2.0], np.float32), np.array([1.0, 2.0], np.float32)),
                       "base": spaces.Box(-1.0, 1.0, (3,), np.float32)})
    return obs, act


def test_squash_mean_keeps_the_mean_inside_uneven_bounds_by_the_tanh_formula():
    obs_space, act_space = _squash_spaces()
    policy = DualAgentPolicy(obs_space, act_space, lambda _: 1e-3, net_arch=[8], squash_mean=["manipulator"])
    p = policy.policies["manipulator"]
    with th.no_grad():  # a mean head large enough that an unsquashed mean would leave the bounds
        p.action_net.linear.weight.normal_(0.0, 30.0)
        p.action_net.linear.bias.copy_(th.tensor([5.0, -0.3]))
    x = th.randn(64, 4)
    latent = p.mlp_extractor.forward_actor(p.extract_features(x, p.pi_features_extractor))
    z = (latent @ p.action_net.linear.weight.T + p.action_net.linear.bias).detach().numpy().astype(np.float64)
    expected = np.array([0.5, 0.0]) + np.array([0.5, 2.0]) * np.tanh(z)
    mean = p.get_distribution(x).distribution.mean.detach().numpy()
    np.testing.assert_allclose(mean, expected, atol=1e-6)
    assert np.abs(z).max() > 3  # the unsquashed mean would lie outside [-2, 2] somewhere
    # the other agent keeps SB3's linear head
    assert isinstance(policy.policies["base"].action_net, th.nn.Linear)


def test_squash_mean_survives_save_and_load_and_trains(tmp_path):
    model = make_model(policy_kwargs=dict(net_arch=[16, 16], squash_mean=True))
    model.learn(80)
    from sb3_dacmp.dual_ppo.policies import SquashedMean
    assert all(isinstance(p.action_net, SquashedMean) for p in model.policy.policies.values())
    obs = model.env.reset()
    before, _ = model.predict(obs, deterministic=True)
    model.save(tmp_path / "sq.zip")
    loaded = DualPPO.load(tmp_path / "sq.zip", env=None)
    assert loaded.policy.squash_mean is True
    assert all(isinstance(p.action_net, SquashedMean) for p in loaded.policy.policies.values())
    after, _ = loaded.predict(obs, deterministic=True)
    for b, a in zip(before, after):
        for k in b:
            np.testing.assert_allclose(b[k], a[k], atol=1e-6)


@pytest.mark.parametrize("bad, match", [("yes", "squash_mean must be True, False or a list"),
                                        (["arm"], r"unknown agents \['arm'\]"), ([1], "squash_mean must be")])
def test_squash_mean_refuses_bad_values(bad, match):
    obs_space, act_space = _squash_spaces()
    with pytest.raises(ValueError, match=match):
        DualAgentPolicy(obs_space, act_space, lambda _: 1e-3, net_arch=[8], squash_mean=bad)


def test_squash_mean_refuses_an_unbounded_action_box():
    from gymnasium import spaces
    obs_space, act_space = _squash_spaces()
    act_space = spaces.Dict({"manipulator": spaces.Box(-np.inf, np.inf, (2,), np.float32), "base": act_space["base"]})
    with pytest.raises(ValueError, match="bounded Box action space; agent 'manipulator'"):
        DualAgentPolicy(obs_space, act_space, lambda _: 1e-3, net_arch=[8], squash_mean=True)
    DualAgentPolicy(obs_space, act_space, lambda _: 1e-3, net_arch=[8], squash_mean=["base"])  # only the bounded one: fine


class _NotFlat(th.nn.Module):  # a features extractor the fast path does not know
    def __init__(self, observation_space):
        super().__init__()
        self.features_dim = int(np.prod(observation_space.shape))

    def forward(self, x):
        return 2.0 * x.flatten(1)


@pytest.mark.parametrize("squash,activation,extractor", [
    (False, th.nn.Tanh, None), (True, th.nn.Tanh, None), (False, th.nn.ReLU, None), (False, th.nn.ELU, None),
    (False, th.nn.Tanh, _NotFlat)])
def test_deterministic_fast_path_returns_exactly_sb3s_distribution_mode(squash, activation, extractor):
    """The deterministic predict skips building the Gaussian and the module calls; its action must be
    SB3's mode, bit for bit, for every activation (ELU runs as its module) and with a custom extractor
    (SB3's own path)."""
    kw = dict(TINY, squash_mean=squash, activation_fn=activation)
    if extractor is not None:
        kw.update(features_extractor_class=extractor)
    model = make_model(policy_kwargs=kw)
    policy = model.policy
    fast_path = policy._actor_mean("manipulator", th.zeros((1,) + policy.observation_space["manipulator"].shape))
    assert (fast_path is None) == (extractor is not None)
    with th.no_grad():  # move the heads away from their near-zero initialisation
        for p in policy.policies.values():
            for prm in p.parameters():
                prm.add_(0.3 * th.randn_like(prm))
    obs = {k: th.as_tensor(v) for k, v in model.env.reset().items()}
    with th.no_grad():
        fast = policy._predict(obs, deterministic=True)
        for a in policy.agents:
            sb3 = policy.policies[a].get_distribution(policy.normalize(a, obs[a])).get_actions(deterministic=True)
            assert th.equal(fast[a], sb3)
        th.manual_seed(1)
        sampled = policy._predict(obs, deterministic=False)
        th.manual_seed(1)
        for a in policy.agents:  # the stochastic path is SB3's own, unchanged
            assert th.equal(sampled[a], policy.policies[a]._predict(policy.normalize(a, obs[a]), False))
    assert not th.equal(sampled["manipulator"], fast["manipulator"])


@pytest.mark.parametrize("squash,activation,extractor,central", [
    (False, th.nn.Tanh, None, False), (True, th.nn.Tanh, None, False), (False, th.nn.ReLU, None, False),
    (False, th.nn.ELU, None, False), (False, th.nn.Tanh, None, True), (False, th.nn.Tanh, _NotFlat, False)])
@pytest.mark.parametrize("deterministic", [False, True])
def test_rollout_forward_is_sb3s_forward_to_the_bit_with_the_same_draws(squash, activation, extractor, central, deterministic):
    """The rollout's forward writes SB3's ActorCriticPolicy.forward out without modules or Normal
    objects; its actions, values and log-probabilities must be SB3's bit for bit, drawn from the
    same random stream (the generator left where SB3 leaves it), for every activation, a squashed
    mean and a central critic; a custom extractor takes SB3's own path."""
    kw = dict(TINY, squash_mean=squash, activation_fn=activation, central_critic=central)
    if extractor is not None:
        kw.update(features_extractor_class=extractor)
    policy = make_model(policy_kwargs=kw).policy
    with th.no_grad():  # weights and sigma away from their initialisation, so every term counts
        for p in policy.policies.values():
            for prm in p.parameters():
                prm.add_(0.3 * th.randn_like(prm))
    obs = {a: th.as_tensor(np.random.default_rng(3).normal(size=(5,) + policy.observation_space[a].shape), dtype=th.float32)
           for a in policy.agents}
    inputs = policy.agent_obs(obs)
    assert (policy._flat_forward("manipulator", inputs["manipulator"]) is None) == (extractor is not None)
    with th.no_grad():
        th.manual_seed(7)
        ours = policy(inputs, deterministic)
        after_ours = th.random.get_rng_state()
        th.manual_seed(7)
        sb3 = {a: policy.policies[a](inputs[a], deterministic) for a in policy.agents}
        assert th.equal(th.random.get_rng_state(), after_ours)
    for a in policy.agents:
        for k in range(3):
            assert ours[k][a].shape == sb3[a][k].shape and th.equal(ours[k][a], sb3[a][k]), (a, k)
    if not deterministic:  # the draw is in the actions: they are not the mean
        assert not th.equal(ours[0]["manipulator"], policy.policies["manipulator"](inputs["manipulator"], True)[0])


def test_rollout_forward_refuses_a_nan_mean_as_sb3s_gaussian_does():
    policy = make_model().policy
    obs = policy.agent_obs({a: np.full((2,) + policy.observation_space[a].shape, np.nan, np.float32) for a in policy.agents})
    with pytest.raises(ValueError, match="action mean is NaN"):
        policy._flat_forward("manipulator", obs["manipulator"])
    with pytest.raises(ValueError):  # SB3's own path refuses it too (Normal's argument check)
        policy.policies["manipulator"](obs["manipulator"])


def test_normalizer_statistics_cache_follows_every_change_of_the_buffers():
    """The normaliser caches mean and sqrt(var + eps) per dtype; after an update, a load, an in-place
    edit or a replaced buffer its output must still be the formula on the current statistics."""
    from sb3_dacmp.dual_ppo.policies import RunningNormalizer

    rng = np.random.default_rng(0)
    norm = RunningNormalizer(3)
    x = th.as_tensor(rng.normal(0, 3, (5, 3)), dtype=th.float32)

    def formula(n):
        return th.clamp((x - n.mean.float()) / th.sqrt(n.var.float() + n.epsilon), -n.clip, n.clip)

    before = norm(x)
    assert th.equal(before, formula(norm))
    norm.update(rng.normal(5, 2, (50, 3)))
    assert th.equal(norm(x), formula(norm)) and not th.equal(norm(x), before)
    other = RunningNormalizer(3)
    other.update(rng.normal(-4, 1, (50, 3)))
    norm.load_state_dict(other.state_dict())
    assert th.equal(norm(x), formula(other))
    with th.no_grad():
        norm.mean.fill_(1.5)
    assert th.equal(norm(x), formula(norm))
    norm.var = th.full((3,), 4.0, dtype=th.float64)  # a new tensor object, version 0 like a fresh one
    assert th.equal(norm(x), formula(norm))
    assert th.equal(norm(x.double()), th.clamp((x.double() - 1.5) / th.sqrt(th.tensor(4.0 + 1e-8, dtype=th.float64)), -10, 10))


# --- train_precision: bf16 mixed-precision gradient steps ---------------------------------------
def _spy_old_log_prob(model, recompute=True):
    """Wrap ``model._old_log_prob``: record, per agent, how far the training precision's log-probs lie
    from fp32's on the same (rollout) parameters; ``recompute=False`` hands back the fp32 ones, as
    the stored rollout log-probs would be."""
    seen, orig = {}, model._old_log_prob

    def spy(agent, obs, act, chunk):
        new = orig(agent, obs, act, chunk)
        with th.no_grad():
            _, fp32, _ = model.policy.evaluate_actions(agent, obs, act)
        seen[agent] = float((new - fp32).abs().max())
        return new if recompute else fp32.float()

    model._old_log_prob = spy
    return seen


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_first_gradient_step_has_ratio_one_in_either_precision(precision):
    model = make_model(train_precision=precision, guidance="none", expert=None, her_updates=0,
                       policy_kwargs=dict(net_arch=[64, 64], log_std_init=-2.0))
    seen = _spy_old_log_prob(model) if precision == "bf16" else {}
    model.learn(80)
    for agent in model.agents:
        assert model.timings[f"first_ratio_dev_{agent}"] <= 1e-6
        if precision == "bf16":  # bf16 really ran: its log-probs differ from fp32's on the same parameters
            assert seen[agent] > 1e-4
        for p in model.policy.policies[agent].parameters():  # fp32 master weights and Adam state
            assert p.dtype == th.float32
        for state in model.policy.policies[agent].optimizer.state.values():
            assert state["exp_avg"].dtype == th.float32 and state["exp_avg_sq"].dtype == th.float32


def test_bf16_without_recomputed_log_probs_would_not_start_at_ratio_one():
    # the check above can fail: with the fp32 rollout log-probs kept, the first ratio is off
    model = make_model(train_precision="bf16", guidance="none", expert=None, her_updates=0,
                       policy_kwargs=dict(net_arch=[64, 64], log_std_init=-2.0))
    _spy_old_log_prob(model, recompute=False)
    model.learn(80)
    assert all(model.timings[f"first_ratio_dev_{a}"] > 1e-4 for a in model.agents)


def test_bf16_training_learns_from_the_same_data_close_to_fp32():
    # same seed, one update each: the parameters move the same way, up to bf16's rounding
    runs = {}
    for precision in ("fp32", "bf16"):
        model = make_model(train_precision=precision, guidance="none", expert=None, her_updates=0)
        start = {k: v.clone() for k, v in model.policy.state_dict().items()}
        model.learn(80)
        runs[precision] = {k: v - start[k] for k, v in model.policy.state_dict().items() if v.dtype == th.float32}
    names = [k for k in runs["fp32"] if k.endswith("weight") and "optimizer" not in k]
    d32 = th.cat([runs["fp32"][k].flatten() for k in names])
    d16 = th.cat([runs["bf16"][k].flatten() for k in names])
    assert not th.equal(d32, d16)
    cos = float(th.dot(d32, d16) / (d32.norm() * d16.norm()))
    assert cos > 0.99, cos  # measured 0.9999; another seed gives about 0.05


def test_train_precision_is_validated_resolved_saved_and_defaults_to_fp32_for_old_checkpoints(tmp_path, caplog):
    import json
    import logging
    import zipfile

    from sb3_dacmp.dual_ppo import bf16_is_fast, resolve_train_precision

    with pytest.raises(ValueError, match="train_precision must be one of"):
        make_model(train_precision="fp16")
    assert resolve_train_precision("auto", "cpu") == ("bf16" if bf16_is_fast("cpu") else "fp32")
    with caplog.at_level(logging.INFO, logger="sb3_dacmp"):
        model = make_model(train_precision="auto")
    chosen = resolve_train_precision("auto", "cpu")
    assert [r.getMessage() for r in caplog.records if r.name == "sb3_dacmp"][-1].startswith(f"DualPPO gradient steps in {chosen}")
    model.save(tmp_path / "m.zip")
    assert DualPPO.load(tmp_path / "m.zip").train_precision == "auto"
    # a checkpoint from before the option: its data has no train_precision -> loads as fp32
    with zipfile.ZipFile(tmp_path / "m.zip") as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])
    del data["train_precision"]
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(tmp_path / "old.zip", "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    old = DualPPO.load(tmp_path / "old")
    assert old.train_precision == "fp32" and old._train_dtype is None


def test_learn_without_a_budget_trains_the_papers_150_updates(monkeypatch):
    # DualPPO("DualAgentPolicy", env).learn(), the design card's call: the paper's 12 M steps
    import gymnasium as gym
    from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm

    import envs  # noqa: F401

    from stable_baselines3.common.logger import configure

    asked = []

    def record(self, total_timesteps, *args, **kwargs):  # SB3's loop replaced: only the budget is looked at
        asked.append(total_timesteps)
        self.set_logger(configure(None, []))
        return self

    monkeypatch.setattr(OnPolicyAlgorithm, "learn", record)
    env = gym.make("envs:SpaceManipulator-v0")
    DualPPO("DualAgentPolicy", env).learn()
    env.close()
    model = make_model()
    model.learn()
    assert asked == [12_000_000, 150 * 20 * 4]


@pytest.mark.parametrize("coupling_obs,dim", [(False, 54), (True, 72)])
def test_learns_and_relabels_with_the_bus_observed_by_the_arm(coupling_obs, dim):
    venv = SpaceManipulatorVecEnv(4, episode_steps=10, bus_obs=True, goal_joint_obs=True, coupling_obs=coupling_obs)
    model = DualPPO("DualAgentPolicy", venv, n_steps=20, batch_size=40, n_epochs=1, expert=FAST_EXPERT, k_g=2,
                    policy_kwargs=TINY, seed=0, her_updates=2)
    model.learn(160)
    assert model.policy.observation_space["manipulator"].shape == (dim,)
    assert model.rollout_stats["her_episodes"] > 0  # relabelled episodes of these observations entered the update


def test_a_model_saved_before_an_option_goes_on_as_it_was_trained(tmp_path):
    # her_minibatches: "extra" was the behaviour before the option existed; today's default is "fixed"
    import json
    import zipfile

    model = make_model()
    model.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as z:
        members = {n: z.read(n) for n in z.namelist()}
    data = json.loads(members["data"])
    for key in ("her_minibatches", "grad_clip"):
        del data[key]
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(tmp_path / "old.zip", "w") as z:
        for n, b in members.items():
            z.writestr(n, b)
    old = DualPPO.load(tmp_path / "old.zip", env=SpaceManipulatorVecEnv(4, episode_steps=10))
    assert old.her_minibatches == "extra" and old.grad_clip == "joint"
    with pytest.warns(UserWarning, match=r"before DualPPO had \['her_minibatches'\].*her_minibatches='extra'"):
        old.learn(80)  # said when it trains
    assert DualPPO.load(tmp_path / "old.zip", her_minibatches="fixed").her_minibatches == "fixed"
    import warnings as w
    with w.catch_warnings():
        w.simplefilter("error")  # today's checkpoint: nothing to say
        assert DualPPO.load(tmp_path / "m.zip").her_minibatches == "fixed"


@pytest.mark.parametrize("kwargs, match", [
    ({"gamma": 2.0}, "gamma"), ({"gamma": -0.1}, "gamma"), ({"gamma": float("nan")}, "gamma"),
    ({"gae_lambda": 1.5}, "gae_lambda"), ({"clip_range": 0.0}, "clip_range"), ({"clip_range": -0.2}, "clip_range"),
    ({"clip_range": True}, "clip_range"),
])
def test_discount_lambda_and_clip_range_out_of_range_are_refused(kwargs, match):
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    with pytest.raises(ValueError, match=match):
        DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, **kwargs)


def test_a_clip_range_schedule_that_reaches_zero_is_refused_when_it_does():
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    model = DualPPO("DualAgentPolicy", SpaceManipulatorVecEnv(2), n_steps=8, batch_size=8, n_epochs=1, guidance="none",
                    her_updates=0, clip_range=lambda progress: 0.0)
    with pytest.raises(ValueError, match="clip_range schedule gave 0.0"):
        model.learn(16)


def test_the_env_declares_the_defaults_and_the_registry_serves_envs_that_do_not():
    from sb3_dacmp.dual_ppo.env_interface import env_defaults
    from sb3_dacmp.experts import registry

    venv = SpaceManipulatorVecEnv(2, episode_steps=10)
    assert env_defaults(venv, "expert") == {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {}}
    assert env_defaults(venv, "net_arch") == {"manipulator": [256, 256, 128], "base": [32, 128, 32]}
    assert env_defaults(venv, "action_filter")["class"] == "sb3_dacmp.shield.ClearanceShield"
    model = DualPPO("DualAgentPolicy", venv, guidance="none", n_steps=10, batch_size=20)
    sizes = [m.out_features for m in model.policy.policies["base"].mlp_extractor.policy_net if isinstance(m, th.nn.Linear)]
    assert sizes == [32, 128, 32]  # the env's declared networks
    # an env that declares nothing falls back to what is registered for its id
    venv.metadata = {"render_modes": []}
    venv.env_id = "Declared-Nowhere-v0"
    assert env_defaults(venv, "expert") is None
    registry.register_default_expert("Declared-Nowhere-v0", FAST_EXPERT)
    try:
        assert env_defaults(venv, "expert") == {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}}
    finally:
        registry._DEFAULTS.pop("Declared-Nowhere-v0")
    with pytest.raises(ValueError, match="kind must be one of"):
        env_defaults(venv, "critic")
