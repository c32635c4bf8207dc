# The paper's Table 2 / Fig. 5 at the paper's budgets (Appendix A: DACMP 2.4e5 episodes = 150
# updates of C = 80 000; the baselines 4e5 episodes = 250 updates), 3 seeds for the PPO family,
# 1 for TD3 and single-agent PPO (they fail in the paper). About an hour per PPO trial on 2 cores:
#   python -m sb3_dacmp.experiments run experiments/table2.yml            # this machine
#   python -m sb3_dacmp.experiments run experiments/table2.yml --address HEAD:6379   # a Ray cluster
#   python -m sb3_dacmp.experiments report benchmarks/results/table2
name: table2
results: benchmarks/results/table2
seeds: [0, 1, 2]
eval_episodes: 1000
curve_every: 5
curve_episodes: 256
cpus_per_trial: 2
methods:
  DACMP: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 150}
  DACMP + goal configuration: {algo: dualppo, config: zoo_configs/dualppo_cc.yml, updates: 150}  # the package's from-scratch coordination config (not in the paper)
  RTPC: {algo: rtpc, config: zoo_configs/rtpc.yml, updates: 250}
  RTPC-9D: {algo: rtpc9d, config: zoo_configs/rtpc9d.yml, updates: 250}
  TD3: {algo: td3split, config: zoo_configs/td3split.yml, updates: 250, seeds: [0]}
  PPO: {algo: sappo, config: zoo_configs/sappo.yml, updates: 250, seeds: [0]}
  RRT*+PID: {expert: rrt}
  GJM+PID: {expert: gjm}
  RRT*+PID, closed loop: {expert: rrt-closed}  # re-plans as the bus turns under the arm (not in the paper)
  Residual DACMP (the shipped reference): {model: reference}  # the package's default config at 50 updates (not in the paper); its choices were made on this seed
  Residual DACMP + optimiser fallback: {model: reference, fallback: {gate: 0.07}}  # its hard episodes (7-12 %) planned by the trajectory optimiser; the gate chosen on evaluation seed 1
