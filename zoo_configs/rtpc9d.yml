# RTPC-9D (section 4.2): RTPC extended to one agent for the 9-D action (6 joint velocities and
# the 3 bus torques), observing both agents' states (50-D), rewarded with r_m + r_b.
# Values: Appendix A, Table A.1 (RTPC-9D column). Train:
#   python -m sb3_dacmp.zoo --algo rtpc9d --env SpaceManipulator-v0 -conf zoo_configs/rtpc9d.yml
SpaceManipulator-v0:
  n_timesteps: !!float 2e7  # M = 4e5 training episodes x 50 steps
  policy: DualAgentPolicy
  n_envs: 64
  n_steps: 1250
  batch_size: 8000
  gradient_steps: 45
  gamma: 0.94
  gae_lambda: 0.95
  clip_range: 0.2
  learning_rate: !!float 2e-4
  critic_learning_rate: !!float 1e-4
  ent_coef: 0.0
  guidance: none
  her_updates: 100          # the relabeller rewrites the 41 goal-dependent entries (envs.wrappers.JointRelabeller)
  policy_kwargs: "dict(net_arch=[256, 256, 128])"
  env_kwargs:
    backend: momentum
    reward_config: rtpc     # the arm terms are the predecessor's; the bus terms are DACMP's (r_b)
  vec_env_wrapper:
    - envs.wrappers.AgentView:
        layout: joint
  callback:
    - sb3_dacmp.callbacks.PaperMetricsCallback:
        eval_every: 5
        episodes: 256
