# Issue 22, the paper's Figure "results" (SWAAP vs SWAAP (Random) across alpha) on walker-walk-1, the
# victim whose clean fine-tune robustness record holds (3 epochs, lr 1e-4, batch 256: the cpu
# preset's `finetune: victim`). Five seeds, alpha at the paper's most relaxed (0.1) and main (0.9)
# stealth weights; the rest is cpu scale, as configs/unrolled-walker-cpu.yaml: |D| = 2,000 MPC
# transitions, |D_all| = 10,000, 30 Stage-1 iterations, 1,000 Stage-2 steps, r_p = 0.1, and 3
# evaluation episodes at 128 samples per method.
#   for S in 0 1 2 3 4; do swaap --threads 1 --fused run configs/alpha-sweep-walker-cpu.yaml --root R --set seed=$S; done
#   swaap report R --out R-report --paper-figures R-figures
preset: cpu
name: alpha-sweep-walker
victim: walker-walk-1
methods: [clean, swaap-random, swaap]
alphas: [0.1, 0.9]
poison_ratio: 0.1
sweep:
  seeds: [0, 1, 2, 3, 4]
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
