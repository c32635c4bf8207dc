# The paper's ablations (Tables 3-4, Figs. 7-8) at the reduced budget of table2_reduced.yml:
# 40 updates (3.2 M transitions) each, seeds 0-2 (the issue's minimum; the paper: 5), the same
# 1000 PyBullet episodes. The DACMP row is the same computation as table2_reduced's DACMP row (the
# same zoo config, seeds, budget and evaluation), so its finished trials were copied from
# benchmarks/results/table2_reduced/DACMP rather than trained twice; run from scratch, this file
# trains them again (same seed, same result: what the runner's resume test checks on a tiny grid).
# 35-50 min per trial on this 2-core machine, two at once: about 5.5 hours for the 15 others.
# The runner queues seed 0 of every method first, so an interrupted grid has whole rows.
#   python -m sb3_dacmp.experiments run experiments/table3_reduced.yml
#   python -m sb3_dacmp.experiments report benchmarks/results/table3_reduced
# The paper's budget (150 updates, 3 seeds): experiments/table3.yml.
name: table3_reduced
results: benchmarks/results/table3_reduced
seeds: [0, 1, 2]
eval_episodes: 1000
eval_n_envs: 2
curve_every: 5
curve_episodes: 256
cpus_per_trial: 1
methods:
  DACMP: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 40}
  w/o dual-agent: {algo: dualppo, config: zoo_configs/dacmp_wo_dual.yml, updates: 40}
  w/o TESG: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 40, hyperparams: {guidance: none}}
  w/o RRT*: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 40,
             hyperparams: {expert: {class: sb3_dacmp.experts.paper_prior, kwargs: {arm: false}}}}
  w/o PID: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 40,
            hyperparams: {expert: {class: sb3_dacmp.experts.paper_prior, kwargs: {base: false, checker: geometry}}}}
  linear blending: {algo: dualppo, config: zoo_configs/dualppo_paper.yml, updates: 40, hyperparams: {guidance: linear}}
tables:  # the report writes each apart (table_3.md, curves_table_3.png, ...): the paper's Tables 3-4, Figs. 7-8
  Table 3: [DACMP, w/o dual-agent, w/o TESG]
  Table 4: [DACMP, w/o RRT*, w/o PID, linear blending, w/o TESG]
