# Larger fine-tuning buffers (App. "Larger Fine-Tuning Buffers"): |D| = 10,000.
preset: cpu
name: buffer-10k
methods: [clean, swaap-random, swaap]
data:
  transitions: 10000
sweep:
  seeds: [0, 1, 2]
