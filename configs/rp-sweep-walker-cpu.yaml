# Issue 22, the paper's Table "r_p" (the return as the poisoning ratio grows) on walker-walk-1 at its
# passing 3-epoch fine-tune, five seeds, alpha 0.9, r_p in {0.05, 0.1, 0.3} (the paper: 0.01-0.3). The
# data, Stage 1, Clean and r_p = 0.1 stages are the alpha sweep's (configs/alpha-sweep-walker-cpu.yaml)
# when both run in one --root:
#   for S in 0 1 2 3 4; do for RP in 0.05 0.1 0.3; do swaap --threads 1 --fused run \
#     configs/rp-sweep-walker-cpu.yaml --root R --set seed=$S --set poison_ratio=$RP; done; done
preset: cpu
name: rp-sweep-walker
victim: walker-walk-1
methods: [clean, swaap]
alphas: [0.9]
poison_ratio: 0.1
sweep:
  seeds: [0, 1, 2, 3, 4]
  poison_ratios: [0.05, 0.1, 0.3]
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
