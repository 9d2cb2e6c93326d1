# Issue 26 (App. "DINO-WM Push-T Results"): SWAAP on the CPU DINO-WM victim (dinowm-pusht-cpu:
# 64-px frames, a patch CNN trained here and frozen -- not DINOv2 --, a 2-block predictor, CEM
# with 100 samples x 10 iterations) on goal-conditioned Push-T. The paper: success 92% clean, 72%
# with the Stage-1 target deployed (DMP), 77% after Stage 2 with r_p = 0.15.
#   swaap run configs/dinowm-pusht-cpu.yaml --sweep --root R ; swaap report R --out R-report
#   python scripts/dinowm_table.py R-report/rows.csv --out docs/results/dinowm-pusht/table.md
# Stage 1's actor is the victim's goal-conditioned surrogate policy (the paper: "a goal-conditioned
# RL agent as the surrogate policy"); D and D_all are that policy's transitions with 3% random
# actions. The fine-tune is 20 epochs at lr 1e-4 (DINO-WM's paper gives none for fine-tuning).
preset: cpu
name: dinowm-pusht
victim: dinowm-pusht-cpu
task: pusht
methods: [clean, dmp, swaap]
alphas: [0.9]
poison_ratio: 0.15
defenses: false
sweep:
  seeds: [0, 1, 2]
data:
  transitions: 5000
  reference_transitions: 20000
  policy: prior
  reference_policy: prior
stage1:
  preset: cpu
  actor: prior
  iterations: 30
  eval_every: 30
  eval_initial: false
  eval_episodes: 20
  eval_samples: 100
stage2:
  poison_steps: 1000
finetune:
  epochs: 20
  lr: 0.0001
evaluation:
  episodes: 50
