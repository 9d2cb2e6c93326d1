# Offline PGD over its l_inf radius (App. "Iterative FGSM/PGD Transition-Perturbation Baselines",
# Table tab:pgd_offline), next to SWAAP (paper-figures item tab:pgd_offline). The SWAAP and Clean
# stages do not depend on pgd.epsilon: the grid's cells share them.
preset: cpu
name: pgd-epsilon
methods: [clean, pgd, swaap]
sweep:
  seeds: [0, 1, 2, 3, 4]
  grid:
    pgd.epsilon: [0.005, 0.01, 0.02, 0.05]
