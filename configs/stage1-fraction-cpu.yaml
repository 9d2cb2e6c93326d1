# Stage-1 masked perturbation fraction (App. "Stage 1 Masked Perturbation Fraction"): w_c = 0.5.
preset: cpu
name: stage1-fraction-0.5
methods: [clean, dmp, swaap]
stage1:
  preset: cpu
  masked_fraction: 0.5
sweep:
  seeds: [0, 1, 2]
