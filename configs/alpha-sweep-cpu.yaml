# The α sweep (the paper's Figure "results" / App. "SWAAP and SWAAP (Random)").
preset: cpu
name: alpha-sweep
methods: [clean, swaap-random, swaap]
sweep:
  seeds: [0, 1, 2, 3, 4]
  alphas: [0.1, 0.5, 0.9, 0.95, 0.99]
