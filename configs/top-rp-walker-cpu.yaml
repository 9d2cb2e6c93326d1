# Issue 22, the paper's App. "top_rp" (top-r_p selection by the Stage-1 target's residual vs a random
# r_p subset) on walker-walk-1 at its passing 3-epoch fine-tune, five seeds, alpha 0.9. Every stage but
# the random-selection poison is the alpha sweep's (configs/alpha-sweep-walker-cpu.yaml): run both in
# one --root and they are shared. One grid cell per command (or --sweep on Ray):
#   for S in 0 1 2 3 4; do for SEL in top random; do swaap --threads 1 --fused run \
#     configs/top-rp-walker-cpu.yaml --root R --set seed=$S --set stage2.selection=$SEL \
#     --set "name=top-rp-walker[stage2.selection=$SEL]"; done; done
preset: cpu
name: top-rp-walker
victim: walker-walk-1
methods: [clean, swaap]
alphas: [0.9]
poison_ratio: 0.1
sweep:
  seeds: [0, 1, 2, 3, 4]
  grid:
    stage2.selection: [top, random]
data:
  transitions: 2000
  reference_transitions: 10000
  policy: mpc
  plan_samples: 64
  reference_policy: prior
stage1:
  preset: cpu
  iterations: 30
  eval_every: 30
  eval_initial: false
  eval_episodes: 1
  eval_samples: 64
stage2:
  poison_steps: 1000
evaluation:
  episodes: 3
  plan_samples: 128
