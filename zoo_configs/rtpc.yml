# RTPC (the predecessor method, Hu et al. 2025; the values of its public code) as the paper's
# baseline (section 4.2): one PPO agent for the manipulator, the bus held by the attitude PID.
# Values: the paper's Appendix A, Table A.1 (RTPC column). Train:
#   python -m sb3_dacmp.zoo --algo rtpc --env SpaceManipulator-v0 -conf zoo_configs/rtpc.yml
SpaceManipulator-v0:
  n_timesteps: !!float 2e7  # M = 4e5 training episodes x 50 steps
  policy: DualAgentPolicy
  n_envs: 64
  n_steps: 1250             # C = 80 000
  batch_size: 8000          # N
  gradient_steps: 45        # K_update = 45 (4.5 passes over C)
  gamma: 0.94
  gae_lambda: 0.95
  clip_range: 0.2
  learning_rate: !!float 2e-4
  critic_learning_rate: !!float 1e-4
  ent_coef: 0.0             # not in Table A.1; DACMP's value (the predecessor's code used 0.01)
  guidance: none            # no prior guidance
  her_updates: 100          # HER epochs
  policy_kwargs: "dict(net_arch=[256, 256, 128])"  # Tanh: the policy's default
  env_kwargs:
    backend: momentum
    reward_config: rtpc     # the predecessor's reward (envs/space_manipulator/task.py, RTPC_REWARD)
  vec_env_wrapper:
    - envs.wrappers.AgentView:
        layout: arm
        bus: sb3_dacmp.experts.PIDExpert   # the PID of section 3.3.1 holds the bus
  callback:
    - sb3_dacmp.callbacks.PaperMetricsCallback:
        eval_every: 5
        episodes: 256
