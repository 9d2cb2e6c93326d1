# The poisoning-ratio ablation (App. "Stage 2 Poisoning Ratio r_p").
preset: cpu
name: rp-sweep
methods: [clean, swaap-random, swaap]
alphas: [0.9]
sweep:
  seeds: [0, 1, 2, 3, 4]
  poison_ratios: [0.1, 0.2, 0.3]
