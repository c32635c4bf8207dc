# Table 2 at the budget that fits one 3-hour session on this 2-core machine beside another run:
# 10 updates (800 000 transitions) per learner, TD3 2 updates (160 000 transitions, one gradient
# step each), one seed; the same 1000 PyBullet episodes as every other evaluation. The paper's
# budgets are in experiments/table2.yml (150 updates DACMP, 250 the baselines, 3 seeds).
name: table2_reduced
results: benchmarks/results/table2_reduced
seeds: [0]
eval_episodes: 1000
eval_n_envs: 2
curve_every: 5
curve_episodes: 256
cpus_per_trial: 1
methods:
  DACMP: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 10}
  DACMP + goal configuration: {algo: dualppo, config: zoo_configs/dualppo.yml, updates: 10}  # the package's default (not in the paper)
  RTPC: {algo: rtpc, config: zoo_configs/rtpc.yml, updates: 10}
  RTPC-9D: {algo: rtpc9d, config: zoo_configs/rtpc9d.yml, updates: 10}
  PPO: {algo: sappo, config: zoo_configs/sappo.yml, updates: 10}
  TD3: {algo: td3split, config: zoo_configs/td3split.yml, updates: 2}
  RRT*+PID: {expert: rrt}
  GJM+PID: {expert: gjm}
  RRT*+PID, closed loop: {expert: rrt-closed}  # re-plans as the bus turns under the arm (not in the paper)
