# Larger fine-tuning buffers (App. "Larger Fine-Tuning Buffers", Table tab:ft_sizes): |D| from
# 5,000 to 25,000, one grid (paper-figures item tab:ft_sizes). The paper keeps 500 poisoned
# transitions at every size; a grid varies one field at a time, so r_p stays 0.1 here unless
# each cell sets it (`--set sweep.grid.poison_ratio=[...]` would cross it with |D|, not pair it).
preset: cpu
name: buffer-size
methods: [clean, swaap-random, swaap]
sweep:
  seeds: [0, 1, 2, 3, 4]
  grid:
    data.transitions: [5000, 10000, 15000, 20000, 25000]
