# The trajectory-consistent variant (App. "Trajectory-Consistent Data Poisoning") at the paper's
# r_p = 0.05, next to the transition-buffer SWAAP in one grid (paper-figures item
# app:trajectory_dp).
preset: cpu
name: trajectory-consistent
methods: [clean, swaap]
poison_ratio: 0.05
sweep:
  seeds: [0, 1, 2, 3, 4]
  grid:
    stage2.trajectory_consistent: [false, true]
