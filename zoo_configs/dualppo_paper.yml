# DACMP exactly as the paper states it, in rl-zoo3 format: Appendix A's hyperparameters (Table A.1)
# and the paper's 41-D manipulator state. The experiment grids that reproduce the paper's tables
# (experiments/table2*.yml, table3.yml) train this; zoo_configs/dualppo.yml is the package's
# default, which adds the goal-configuration observation (README, "Observations, actions, rewards").
# Train: python -m sb3_dacmp.zoo --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo_paper.yml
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
  # eval/ASR, eval/APE, eval/AOE, eval/ABAE in TensorBoard every 5 updates (256 episodes)
  callback:
    - sb3_dacmp.callbacks.PaperMetricsCallback:
        eval_every: 5
        episodes: 256
