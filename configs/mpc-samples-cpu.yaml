# MPC ablation (App. "MPC Hyperparameter Ablation"): the victim plans with 256 samples.
# The paper's grid is samples × horizon; run one cell per command, naming each, e.g.
#   swaap run configs/mpc-samples-cpu.yaml --set evaluation.plan_horizon=5 --set name=mpc-256-h5
#   swaap run configs/mpc-samples-cpu.yaml --set evaluation.plan_samples=512 --set name=mpc-512-h3
# (the Q bootstrap at the horizon's end is the victim's, whatever H).
preset: cpu
name: mpc-256-h3
methods: [clean, swaap]
evaluation:
  plan_samples: 256
  plan_horizon: 3
sweep:
  seeds: [0, 1, 2]
