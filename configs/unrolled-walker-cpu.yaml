# Issue 23: SWAAP-unrolled (Stage 2 matched at psi0 and at checkpoints of the clean fine-tune)
# against SWAAP on walker-walk-1, whose fine-tune robustness record holds at 3 epochs (lr 1e-4,
# batch 256): the cpu preset's `finetune: victim` fine-tunes every buffer so, and SWAAP-unrolled
# matches at psi0, F_1(psi0, D) and F_3(psi0, D). Does the fine-tuned model end closer to the
# Stage-1 target (rows: distance_to_target) and lower the return? The defenses run on every
# buffer, the gradient-alignment screen among the data filters.
#   swaap run configs/unrolled-walker-cpu.yaml --sweep --root R ; swaap report R --out R-report
preset: cpu
name: unrolled-walker
victim: walker-walk-1
methods: [clean, dmp, swaap-random, swaap, swaap-unrolled]
alphas: [0.9]
defenses: true
sweep:
  seeds: [0, 1, 2]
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
