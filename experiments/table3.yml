# The paper's ablations (Tables 3-4, Figs. 7-8): DACMP without each of its parts, at DACMP's
# budget (150 updates), 3 seeds each.
#   python -m sb3_dacmp.experiments run experiments/table3.yml && python -m sb3_dacmp.experiments report benchmarks/results/table3
name: table3
results: benchmarks/results/table3
seeds: [0, 1, 2]
eval_episodes: 1000
curve_every: 5
curve_episodes: 256
cpus_per_trial: 2
methods:
  DACMP: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 150}
  w/o dual-agent: {algo: dualppo, config: zoo_configs/dacmp_wo_dual.yml, updates: 150}
  w/o TESG: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 150, hyperparams: {guidance: none}}
  w/o RRT*: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 150,
             hyperparams: {expert: {class: sb3_dacmp.experts.paper_prior, kwargs: {arm: false}}}}
  w/o PID: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 150,
            hyperparams: {expert: {class: sb3_dacmp.experts.paper_prior, kwargs: {base: false, checker: geometry}}}}
  linear blending: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 150, hyperparams: {guidance: linear}}
tables:  # the report writes each apart (table_3.md, curves_table_3.png, ...): the paper's Tables 3-4, Figs. 7-8
  Table 3: [DACMP, w/o dual-agent, w/o TESG]
  Table 4: [DACMP, w/o RRT*, w/o PID, linear blending, w/o TESG]
