# Top-r_p vs random transition selection (App. "Top-r_p Transition Selection vs. Random
# Selection"): the same Stage-1 target and budget, Stage 2 selecting either way (paper-figures
# item app:top_rp).
preset: cpu
name: top-rp
methods: [clean, swaap]
sweep:
  seeds: [0, 1, 2, 3, 4]
  grid:
    stage2.selection: [top, random]
