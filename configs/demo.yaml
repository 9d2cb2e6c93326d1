# `make demo`: the whole attack pipeline on the zoo cartpole in about 15 minutes on a 2-core CPU.
# What it trims from the paper's protocol is printed at the start of the demo.
# cartpole-swingup-1: its clean return barely varies between episodes (840.6 ± 0.4 over 10 in the
# zoo), so an attack's effect shows beyond the spread with few episodes, on any CPU.
preset: cpu
name: demo
victim: cartpole-swingup-1
methods: [clean, swaap-random, dmp, dmp-data, swaap, pgd]
alphas: [0.9]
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
  episodes: 6
  plan_samples: 128
# fine-tuning (victim and defenses): the cpu preset's one epoch (see swaap.finetune)
