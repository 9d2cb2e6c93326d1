# Issue 25 (App. "Gray-box", Table tab:gray-box): the attacker holds only a single-task surrogate
# (walker-walk-1); the victim is the multi-task walker (walker-walk / walker-stand / walker-run,
# task embeddings, its own encoder). Stage 1 and Stage 2 run on the surrogate; the poison reaches
# the victim as raw next observations recovered through the surrogate's encoder (raw_inversion:
# inside the clean data's per-dimension range and a raw budget of 10% of each ||s'||), which the
# victim re-encodes and fine-tunes on as it would on clean data. Every fine-tuned model is also
# evaluated on the family's other tasks (transfer rows; report: transfer.md). The paper's setting:
# r_p = 0.1, alpha = 0.1.
#   gray-box:  swaap run configs/graybox-walker-cpu.yaml --sweep --root R
#   white-box: swaap run configs/graybox-walker-cpu.yaml --sweep --root R \
#                  --set surrogate=null --set name=graybox-walker-whitebox
#   swaap report R --out R-report
preset: cpu
name: graybox-walker
victim: walker-mt-1
task: walker-walk
surrogate: walker-walk-1
eval_tasks: [walker-stand, walker-run]
methods: [clean, swaap-random, swaap]
alphas: [0.1]
poison_ratio: 0.1
defenses: false
sweep:
  seeds: [0, 1, 2]
raw_inversion:
  steps: 300
  lr: 0.01
  budget: 0.1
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
  episodes: 10
  plan_samples: 512
