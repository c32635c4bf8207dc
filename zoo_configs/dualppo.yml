# DACMP as this package trains it by default, in rl-zoo3 format: residual DualPPO on the
# forecast-descent prior (beyond the paper; docs/results/learning.md, "Residual learning on the
# forecast-descent prior"). On every step both agents' actions are added to the prior's — the arm
# to the forecast-descent rule walking to a goal configuration the bus can hold
# (goal_choice attitude:0.06), the bus to the attitude PID — and each learns its correction. The
# paper's hyperparameters (Appendix A, Table A.1) otherwise, with the coordination options the
# experiments kept: the arm observes its goal configuration, the bus and the attitude forecast,
# pays for the bus attitude, contacts and the forecast, a team reward, central critics.
# 50 updates (4 M steps): ASR 0.920 +- 0.001 over seeds 0-2 (1000 PyBullet episodes each; one
# contact in the 3000) against 0.907 for the prior alone. Learned from scratch with the same options and TESG:
# zoo_configs/dualppo_cc.yml. The paper's literal setting: zoo_configs/dualppo_paper.yml.
# Train: python -m sb3_dacmp.zoo --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo.yml --eval-freq -1
# (SB3's EvalCallback would call predict, which a residual model refuses; the callback below evaluates with the prior)
SpaceManipulator-v0:
  # 50 updates of C = 80 000 transitions (the paper's budget is 150: 1.2e7)
  n_timesteps: !!float 4e6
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
  guidance: none            # the prior acts on every step (residual), not at TESG's random steps
  residual:
    class: sb3_dacmp.experts.descent_prior   # forecast descent (bend 1.0, 15 mm clearance) + attitude PID
    kwargs:
      bend: 1.0
      clearance: 0.015
  her_updates: 0            # a relabelled goal would change the prior's action
  sigma_schedule:           # σ of the corrections, 0.1 -> 0.03 over the 50 updates
    manipulator: {start: 0.1, end: 0.03, updates: 50}
    base: {start: 0.1, end: 0.03, updates: 50}
  train_precision: auto     # bf16 gradient steps where the CPU runs them natively
  # manipulator (256, 256, 128), base (32, 128, 32), Tanh: the policy's defaults
  policy_kwargs: "dict(central_critic=True)"
  env_kwargs:
    backend: momentum       # the batched, validated momentum model
    observation: [goal_joints, bus, forecast]   # q_goal - q, the bus state, the attitude forecast (layout.OBSERVATION_GROUPS)
    goal_choice: "attitude:0.06"
    reward_config:
      k_arm_attitude: 0.5
      k_collision: 0.5
      k_team: 0.2
      k_forecast: 20.0
  # eval/ASR, eval/APE, eval/AOE, eval/ABAE in TensorBoard every 5 updates (256 episodes)
  callback:
    - sb3_dacmp.callbacks.PaperMetricsCallback:
        eval_every: 5
        episodes: 256
