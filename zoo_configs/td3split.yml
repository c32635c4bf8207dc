# TD3 (the paper's off-policy baseline, section 4.2): the manipulator agent alone, the bus held by
# the attitude PID. Values: Appendix A, Table A.1 (TD3 column): replay 1e6, batch 64, gamma 0.96,
# actor 2e-4, critic 1e-4, (256, 256, 128) Tanh. Chosen where the paper is silent: one gradient
# step per transition (64 per vector step of 64 envs), 10 000 random steps first, Gaussian
# exploration noise sigma 0.1 (SB3's TD3 defaults otherwise). Train:
#   python -m sb3_dacmp.zoo --algo td3split --env SpaceManipulator-v0 -conf zoo_configs/td3split.yml
SpaceManipulator-v0:
  n_timesteps: !!float 2e7  # M = 4e5 training episodes x 50 steps
  policy: MlpPolicy
  n_envs: 64
  buffer_size: 1000000
  batch_size: 64
  gamma: 0.96
  learning_rate: !!float 2e-4
  critic_learning_rate: !!float 1e-4
  learning_starts: 10000
  train_freq: 1
  gradient_steps: 64
  noise_type: normal
  noise_std: 0.1
  policy_kwargs: "dict(net_arch=[256, 256, 128], activation_fn=nn.Tanh)"
  env_kwargs:
    backend: momentum
  vec_env_wrapper:
    - envs.wrappers.AgentView:
        layout: arm
        bus: sb3_dacmp.experts.PIDExpert
        flat: true          # Box spaces for SB3's TD3
