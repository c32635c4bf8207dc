# Ablation "w/o dual-agent" (paper section 4.3, Table 3): DACMP's settings with one agent for the
# 9-D action (6 joint velocities, 3 bus torques), observing both agents' states (50-D), rewarded
# with r_m + r_b, guided by the same RRT*+PID prior under TESG (its proposal joined into one
# 9-D action), HER on the 41 goal-dependent entries. Network: the manipulator's (256, 256, 128).
SpaceManipulator-v0:
  n_timesteps: !!float 1.2e7
  policy: DualAgentPolicy
  n_envs: 64
  n_steps: 1250
  batch_size: 8000
  n_epochs: 9
  gamma: 0.96
  gae_lambda: 0.95
  clip_range: 0.1
  learning_rate: !!float 2e-4
  critic_learning_rate: !!float 1e-4
  ent_coef: 0.0
  guidance: tesg
  k_g: 15
  expert:
    class: sb3_dacmp.experts.JointExpert
    kwargs:
      expert: {class: sb3_dacmp.experts.paper_prior, kwargs: {checker: geometry}}
  her_updates: 70
  policy_kwargs: "dict(net_arch=[256, 256, 128])"
  env_kwargs:
    backend: momentum
  vec_env_wrapper:
    - envs.wrappers.AgentView:
        layout: joint
