# The paper's robustness study (section 4.4, Figs. 9-13): one trained model, or a model-based
# baseline, evaluated without fine-tuning on the PyBullet env across each scenario's values.
#   python -m sb3_dacmp.experiments sweeps experiments/robustness.yml --model reference
#   python -m sb3_dacmp.experiments sweeps experiments/robustness.yml --expert rrt
# The paper evaluates 5 seeds x 5000 episodes per point; this suite's default is 200 episodes of
# one seed per point (about +-0.035 on an ASR near 0.5), which fits this 2-core machine; raise it
# with --episodes. Values: the paper's stated points (0.2 rad/s, 3 and 10 N m, 45 and 50 %
# efficiency loss, 85-100 % saturation, -50 % mass, 0.12 and 0.21 m) plus evenly spaced ones
# between; the paper gives no numbers for the delay and orientation-error axes, so those ranges
# are chosen here. "paper" holds the ASR the paper states at a value (text of section 4.4).
# Every sweep starts at its nominal value 0 (for the wheels: capacity 3 N m s, wheels empty).
name: robustness
paper_nominal: 0.908  # DACMP's ASR in Table 2, taken as the nominal of the paper's robustness curves (their triangle)
episodes: 200
seed: 0
out: benchmarks/results/sweeps
sweeps:
  target_spin: {values: [0, 0.05, 0.1, 0.15, 0.2], paper: {0.2: 0.70}}
  disturbance_torque: {values: [0, 1, 3, 5, 10], paper: {10: 0.66}}  # one 0.1 s pulse (scenario.py says why)
  obs_delay: {values: [0, 0.1, 0.3, 0.5]}  # probability that a step's observation is the preceding step's
  action_delay: {values: [0, 0.1, 0.3, 0.5]}
  base_efficiency_loss: {values: [0, 0.1, 0.2, 0.3, 0.45, 0.5], paper: {0.45: "about 0.9", 0.5: 0.85}}
  arm_efficiency_loss: {values: [0, 0.1, 0.2, 0.3, 0.4, 0.5], paper: {0.5: 0.55}}
  wheel_saturation: {values: [0, 0.5, 0.85, 0.9, 0.95, 1.0], extra: {wheel_capacity: 3.0, wheel_model: physical},
                     paper: {0.85: "as nominal", 1.0: 0.75}}
  wheel_saturation_budget: {scenario: wheel_saturation, values: [0, 0.5, 0.85, 0.9, 0.95, 1.0],
                            extra: {wheel_capacity: 3.0, wheel_model: budget}, paper: {0.85: "as nominal", 1.0: 0.75}}
  base_mass_variation: {values: [-0.5, -0.25, 0, 0.25, 0.5], paper: {-0.5: 0.79}}
  target_pos_obs_error: {values: [0, 0.06, 0.12, 0.18, 0.21, 0.24], paper: {0.12: "as nominal", 0.21: "below 0.70"}}
  target_ori_obs_error: {values: [0, 0.1, 0.2, 0.3, 0.4, 0.5]}  # the paper: "high success rates throughout the tested range"
