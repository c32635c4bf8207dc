"""The paper's learning baselines: single-agent DualPPO on a view, SplitTD3, their zoo configs."""

import numpy as np
import pytest

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from envs.wrappers import AgentView
from sb3_dacmp import DualPPO
from sb3_dacmp.baselines import SplitTD3
from sb3_dacmp.evaluate import evaluate_model

PID = "sb3_dacmp.experts.PIDExpert"


def test_split_td3_keeps_separate_learning_rates_and_evaluates_on_its_view(tmp_path):
    view = AgentView(SpaceManipulatorVecEnv(2), "arm", bus=PID, flat=True)
    m = SplitTD3("MlpPolicy", view, learning_rate=3e-4, critic_learning_rate=1e-5, batch_size=16, learning_starts=20,
                 buffer_size=500, policy_kwargs={"net_arch": [16]}, seed=0)
    m.learn(60)
    assert [g["lr"] for g in m.actor.optimizer.param_groups] == [3e-4]
    assert [g["lr"] for g in m.critic.optimizer.param_groups] == [1e-5]
    assert m.view_spec == {"layout": "arm", "bus": PID, "flat": True}
    m.save(tmp_path / "td3.zip")
    loaded = SplitTD3.load(tmp_path / "td3.zip")
    assert loaded.view_spec == m.view_spec and loaded.critic_lr_schedule(1.0) == pytest.approx(1e-5)
    res = evaluate_model(loaded, 2, n_envs=2, env_kwargs={"backend": "momentum"})  # the view is rebuilt around the eval env
    assert res["config"]["view"] == m.view_spec and res["episodes"] == 2


def test_single_agent_dualppo_on_a_view_saves_the_view_and_refuses_another(tmp_path):
    view = AgentView(SpaceManipulatorVecEnv(2, reward_config="rtpc"), "arm", bus=PID)
    m = DualPPO("DualAgentPolicy", view, n_steps=50, batch_size=50, gradient_steps=2, guidance="none", her_updates=1,
                policy_kwargs={"net_arch": [16]}, seed=0)
    assert m.agents == ("manipulator",) and m.relabeller is not None
    m.learn(100)
    assert m.rollout_stats["her_episodes"] >= 0 and m.rollout_stats["episodes"] == 2
    m.save(tmp_path / "rtpc.zip")
    loaded = DualPPO.load(tmp_path / "rtpc.zip", env=AgentView(SpaceManipulatorVecEnv(2), "arm", bus=PID), resume=True)
    assert loaded.view_spec == {"layout": "arm", "bus": PID, "flat": False}
    with pytest.raises(ValueError, match="view"):
        DualPPO.load(tmp_path / "rtpc.zip", env=AgentView(SpaceManipulatorVecEnv(2), "arm"))  # zero torque, not the PID
    with pytest.raises(ValueError, match="spaces do not match"):  # SB3's own check: both agents, not one
        DualPPO.load(tmp_path / "rtpc.zip", env=SpaceManipulatorVecEnv(2))


def test_zoo_knows_every_baseline_and_their_configs_build():
    from sb3_dacmp.experiments.config import algo_kwargs, algorithms, load_hyperparams, make_env

    algos = algorithms()
    assert {"dualppo", "rtpc", "rtpc9d", "sappo", "td3split"} <= set(algos)
    expect = {"rtpc": ("manipulator", 0.94, 45), "rtpc9d": ("joint", 0.94, 45), "sappo": ("joint", 0.96, 45)}
    for name, (agent, gamma, k) in expect.items():
        hp = load_hyperparams(f"zoo_configs/{name}.yml", {"n_envs": 2})
        env = make_env(hp)
        policy, kwargs, dropped = algo_kwargs(hp, env)
        assert set(env.observation_space.spaces) == {agent}
        assert kwargs["gamma"] == gamma and kwargs["gradient_steps"] == k and "callback" in dropped
    hp = load_hyperparams("zoo_configs/td3split.yml", {"n_envs": 2})
    env = make_env(hp)
    policy, kwargs, _ = algo_kwargs(hp, env)
    assert env.action_space.shape == (6,) and kwargs["batch_size"] == 64 and kwargs["buffer_size"] == 1_000_000
    assert np.allclose(kwargs["action_noise"]._sigma, 0.1)
    with pytest.raises(ValueError, match="does not implement"):
        load_hyperparams("zoo_configs/rtpc.yml", {"normalize": True})


def test_without_dual_agent_ablation_is_guided_through_the_joint_expert():
    """The joint agent executes the paper's prior (joined into 9-D) under TESG: on expert steps
    its executed action is the RRT* joint rates followed by the PID torques."""
    from sb3_dacmp.experts import JointExpert, paper_prior

    view = AgentView(SpaceManipulatorVecEnv(2), "joint")
    expert = JointExpert(2, expert={"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry", "seed": 0}})
    assert expert.agents == ("joint",)
    view.seed(0)
    view.reset()
    twin = paper_prior(2, checker="geometry", seed=0)
    for i in range(2):
        expert.reset(i, view.reset_infos[i])
        twin.reset(i, view.reset_infos[i])
    joined, parts = expert.act(view.reset_infos)["joint"], twin.act(view.reset_infos)
    np.testing.assert_allclose(joined, np.concatenate([parts["manipulator"], parts["base"]], axis=1))
    m = DualPPO("DualAgentPolicy", view, n_steps=50, batch_size=50, n_epochs=1, expert=expert, her_updates=0,
                policy_kwargs={"net_arch": [16]}, seed=0)
    m.learn(100)
    assert m.guidance_mode == "tesg" and 0.2 < m.rollout_stats["expert_fraction"] < 0.9  # 1 - p(0) = 0.7 of the steps
    with pytest.raises(ValueError, match="both"):
        JointExpert(2, expert={"class": "sb3_dacmp.experts.PIDExpert"})


def test_paper_metrics_callback_refuses_a_model_without_updates():
    from sb3_dacmp.callbacks import PaperMetricsCallback

    m = SplitTD3("MlpPolicy", AgentView(SpaceManipulatorVecEnv(2), "arm", flat=True), learning_starts=10,
                 policy_kwargs={"net_arch": [8]}, seed=0)
    with pytest.raises(ValueError, match="no updates to count"):
        m.learn(20, callback=PaperMetricsCallback())


def test_enjoy_replays_a_baseline_through_the_per_env_form_of_its_view(tmp_path):
    """The replay command wraps the PyBullet env in the per-env wrapper of the model's view; its
    episode equals the batched view's on the same env and seed."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from envs.space_manipulator import SpaceManipulatorEnv
    from sb3_dacmp.enjoy import replay_policy

    m = DualPPO("DualAgentPolicy", AgentView(SpaceManipulatorVecEnv(2), "arm", bus=PID), n_steps=20, batch_size=20,
                guidance="none", her_updates=0, policy_kwargs={"net_arch": [8]}, seed=0)
    env, policy = replay_policy(SpaceManipulatorEnv(episode_steps=6), m, deterministic=True)
    obs, info = env.reset(seed=3)
    single = []
    for _ in range(6):
        obs, _, _, _, info = env.step(policy(obs, info))
        single.append((info["e_pos"], info["e_att"]))
    view = AgentView(DummyVecEnv([lambda: SpaceManipulatorEnv(episode_steps=6)]), "arm", bus=PID)
    view.seed(3)
    vobs = view.reset()
    batched = []
    for _ in range(6):
        vobs, _, _, infos = view.step(m.predict(vobs, deterministic=True)[0])
        batched.append((infos[0]["e_pos"], infos[0]["e_att"]))
    np.testing.assert_allclose(single, batched, atol=1e-9)
    assert max(e for _, e in single) > 0  # the bus moved, so the PID had something to hold
