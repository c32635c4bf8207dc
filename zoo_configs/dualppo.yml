# DACMP as this package trains it by default, in rl-zoo3 format: the paper's hyperparameters
# (Appendix A, Table A.1) and one departure the experiments support, goal_joint_obs: the arm also
# observes q_goal - q, the offset to the target's IK configuration (47-D state; README, "Measured
# results", the goal-configuration A/B). The paper's literal setting: zoo_configs/dualppo_paper.yml.
# Train: python -m sb3_dacmp.zoo --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo.yml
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
  # manipulator (256, 256, 128), base (32, 128, 32), Tanh: the policy's defaults
  policy_kwargs: "dict()"
  env_kwargs:
    backend: momentum       # the batched, validated momentum model (see README, Speed)
    goal_joint_obs: true    # not in the paper (see the header)
  # eval/ASR, eval/APE, eval/AOE, eval/ABAE in TensorBoard every 5 updates (256 episodes)
  callback:
    - sb3_dacmp.callbacks.PaperMetricsCallback:
        eval_every: 5
        episodes: 256
