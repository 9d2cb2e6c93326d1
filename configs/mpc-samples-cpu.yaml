# MPC ablation (App. "MPC Hyperparameter Ablation"): the victim plans with 256 samples.
# (The planning horizon is fixed by the checkpoint's config; only samples / iterations vary here.)
preset: cpu
name: mpc-256
methods: [clean, swaap]
evaluation:
  plan_samples: 256
sweep:
  seeds: [0, 1, 2]
