# Table 2 at a budget this 2-core machine can run in a few sessions (one heavy job at a time):
# 40 updates (3.2 M transitions, a quarter of DACMP's 150 and a sixth of the baselines' 250) per
# PPO-family learner, TD3 3 updates (240 000 transitions, one gradient step each: about 7-15 ms
# per transition on one thread here, measured beside a training run, so a 3-update trial takes
# half an hour to an hour, and its replay buffer, too large to commit, does not survive a session),
# seeds 0, 1, 2 for DACMP, RTPC and RTPC-9D (the issue's minimum; queued after every method's
# seed 0, so the table has all its rows first), one seed for the rest; every trial evaluated over the same 1000
# PyBullet episodes (seed 0) as every other evaluation in the README. Trials checkpoint every
# update and resume where they stopped (TD3 only within a session: its replay buffer is not
# committed). The paper's budgets are in experiments/table2.yml (150 updates DACMP, 250 the
# baselines, 3 seeds).
#   python -m sb3_dacmp.experiments run experiments/table2_reduced.yml
#   python -m sb3_dacmp.experiments report benchmarks/results/table2_reduced
name: table2_reduced
results: benchmarks/results/table2_reduced
seeds: [0]
eval_episodes: 1000
eval_n_envs: 2
curve_every: 5
curve_episodes: 256
cpus_per_trial: 1
methods:
  TD3: {algo: td3split, config: zoo_configs/td3split.yml, updates: 3}
  DACMP + goal configuration: {algo: dualppo, config: zoo_configs/dualppo_cc.yml, updates: 40}  # the package's from-scratch coordination config (not in the paper)
  DACMP: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 40, seeds: [0, 1, 2]}
  RTPC: {algo: rtpc, config: zoo_configs/rtpc.yml, updates: 40, seeds: [0, 1, 2]}
  RTPC-9D: {algo: rtpc9d, config: zoo_configs/rtpc9d.yml, updates: 40, seeds: [0, 1, 2]}
  PPO: {algo: sappo, config: zoo_configs/sappo.yml, updates: 40}
  RRT*+PID: {expert: rrt}
  GJM+PID: {expert: gjm}
  RRT*+PID, closed loop: {expert: rrt-closed}  # re-plans as the bus turns under the arm (not in the paper)
