# DACMP learned from scratch with the coordination options, in rl-zoo3 format (the package's
# default config until 2026-12-22; zoo_configs/dualppo.yml now adds the residual prior): the
# paper's hyperparameters (Appendix A, Table A.1) and the departures the experiments support
# (docs/results/learning.md): the arm also observes q_goal - q, the offset to the target's IK
# configuration (observation group goal_joints), and the bus state (bus); it pays for the bus attitude error
# (k_arm_attitude) and for contacts (k_collision); both agents' critics read both agents'
# observations (central_critic, MAPPO's centralised value function). ASR 0.720 +- 0.012 over seeds
# 0-2 (1000 PyBullet episodes each) against 0.663 +- 0.006 over 3 seeds for goal_joints alone.
# The paper's literal setting: zoo_configs/dualppo_paper.yml.
# Train: python -m sb3_dacmp.zoo --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo_cc.yml
SpaceManipulator-v0:
  # 2.4e5 training episodes x 50 steps (Table A.1: M = 2.4e5)
  n_timesteps: !!float 1.2e7
  policy: DualAgentPolicy
  # 64 batched envs x 1250 steps = C = 80 000 transitions per update
  n_envs: 64
  n_steps: 1250
  batch_size: 8000          # N
  n_epochs: 9               # 9 passes x 10 minibatches = K_update = 90 gradient steps
  gamma: 0.96
  gae_lambda: 0.95
  clip_range: 0.1
  learning_rate: !!float 2e-4         # actor
  critic_learning_rate: !!float 1e-4  # critic
  ent_coef: 0.0
  guidance: tesg
  k_g: 15                   # p(k) = 0.3 + 0.5 k / 15, then 1
  expert:
    class: sb3_dacmp.experts.paper_prior   # RRT* (OMPL) + attitude PID
    kwargs:
      checker: geometry
  her_updates: 70           # HER epochs
  train_precision: auto     # bf16 gradient steps where the CPU runs them natively
  # manipulator (256, 256, 128), base (32, 128, 32), Tanh: the policy's defaults
  policy_kwargs: "dict(central_critic=True)"   # not in the paper (see the header)
  env_kwargs:
    backend: momentum       # the batched, validated momentum model (see README, Speed)
    observation: [goal_joints, bus]   # not in the paper (see the header), nor is the reward below
    reward_config:
      k_arm_attitude: 0.5
      k_collision: 0.5
  # eval/ASR, eval/APE, eval/AOE, eval/ABAE in TensorBoard every 5 updates (256 episodes)
  callback:
    - sb3_dacmp.callbacks.PaperMetricsCallback:
        eval_every: 5
        episodes: 256
