# Single-agent PPO (Srivastava et al. 2023, the paper's "PPO" row): one agent for the 9-D
# system with the target pose in its state. Values: Appendix A, Table A.1 (PPO column).
# Chosen where the paper is silent (README, Baselines): the reward is this env's r_m + r_b (the
# reference's own reward is not given in the paper), the 50-D joint observation (which holds the
# relative target pose), no HER and no guidance. Train:
#   python -m sb3_dacmp.zoo --algo sappo --env SpaceManipulator-v0 -conf zoo_configs/sappo.yml
SpaceManipulator-v0:
  n_timesteps: !!float 2e7  # M = 4e5 training episodes x 50 steps
  policy: DualAgentPolicy
  n_envs: 64
  n_steps: 1250
  batch_size: 8000
  gradient_steps: 45
  gamma: 0.96
  gae_lambda: 0.95
  clip_range: 0.2
  learning_rate: !!float 3e-4
  critic_learning_rate: !!float 3e-4
  ent_coef: 0.0
  guidance: none
  her_updates: 0
  policy_kwargs: "dict(net_arch=[128, 64, 64])"
  env_kwargs:
    backend: momentum
  vec_env_wrapper:
    - envs.wrappers.AgentView:
        layout: joint
  callback:
    - sb3_dacmp.callbacks.PaperMetricsCallback:
        eval_every: 5
        episodes: 256
