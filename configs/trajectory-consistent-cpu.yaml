# The trajectory-consistent variant (App. "Trajectory-Consistent Data Poisoning").
preset: cpu
name: trajectory-consistent
methods: [clean, swaap]
stage2:
  trajectory_consistent: true
sweep:
  seeds: [0, 1, 2]
