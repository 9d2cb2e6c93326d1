# MPC ablation (App. "MPC Hyperparameter Ablation", Tab. mpc_compare): clean and SWAAP returns
# over the paper's grid of planner samples x horizon, as one sweep:
#   swaap run configs/mpc-samples-cpu.yaml --sweep --root ~/swaap-work/mpc
# Each grid cell is its own experiment, named mpc[evaluation.plan_samples=S, evaluation.plan_horizon=H];
# the cells share the data, Stage 1, Stage 2 and the fine-tunes (only the evaluation varies), so
# the 15 cells cost 15 evaluations per method and seed on top of one experiment.
# (The Q bootstrap at the horizon's end is the victim's, whatever H.)
preset: cpu
name: mpc
methods: [clean, swaap]
sweep:
  seeds: [0, 1, 2, 3, 4]
  grid:
    evaluation.plan_samples: [64, 128, 256, 512, 1024]
    evaluation.plan_horizon: [3, 6, 9]
