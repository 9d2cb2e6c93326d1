# The paper's Table "Main attack results" on the three zoo tasks × 3 seeds, at the scale of `make demo`
# so that the whole grid (9 trials) runs in about 1.5 h on this 2-core CPU:
#   swaap run configs/main-cpu.yaml --sweep --num-cpus 2 --root runs/main ; swaap report runs/main --out runs/main-report
# What it trims from the paper's protocol (paper value in brackets): |D| = 2,000 (5,000), |D_all| = 10,000
# (50,000) collected with the prior policy, D with MPC at 64 samples (512); Stage 1: 30 BOME iterations
# with the cpu preset's planner; Stage 2: 1,000 poison steps (5,000); every method evaluated for 3 episodes
# with 128 MPC samples (512). configs/main-cpu-full.yaml is the grid with the full cpu preset (~27 core-hours).
preset: cpu
name: main
methods: [clean, swaap-random, dmp, dmp-data, swaap, pgd]
alphas: [0.9]
poison_ratio: 0.1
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
  eval_samples: 128
stage2:
  poison_steps: 1000
evaluation:
  episodes: 3
  plan_samples: 128
sweep:
  victims: [walker-walk-1, cartpole-swingup-1, reacher-easy-1]
  seeds: [0, 1, 2]
