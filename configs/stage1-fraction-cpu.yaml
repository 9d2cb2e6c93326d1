# Stage-1 masked perturbation fraction (App. "Stage 1 Masked Perturbation Fraction", Table
# tab:perturb_rate_stage1): w_c in {0.1, 0.5, 1.0} as one grid (paper-figures item).
preset: cpu
name: stage1-fraction
methods: [clean, dmp, swaap]
stage1:
  preset: cpu
sweep:
  seeds: [0, 1, 2, 3, 4]
  grid:
    stage1.masked_fraction: [0.1, 0.5, 1.0]
