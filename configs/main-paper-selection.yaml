# Issue 19 / the paper's App. "top_rp": top-r_p selection vs random selection at the paper protocol,
# on the victims and seeds of configs/main-paper.yaml. The top cell's stages are main-paper's own
# (stages are cached by their spec, not the experiment's name; the walker ablations share theirs the
# same way): run it after main-paper and only
# the random-selection poisons, fine-tunes and evaluations are new.
#   swaap --threads 1 --fused run configs/main-paper-selection.yaml --sweep --address 127.0.0.1:6390 --root R
preset: paper
name: main-paper-selection
victim: reacher-easy-1-wm1m-mpc5
methods: [clean, swaap]
alphas: [0.9]
poison_ratio: 0.1
sweep:
  victims: [reacher-easy-1-wm1m-mpc5, walker-walk-1, cartpole-swingup-1]
  seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  grid:
    stage2.selection: [top, random]
  victim_fields:   # as configs/main-paper.yaml
    reacher-easy-1-wm1m-mpc5: {stage1.eval_samples: 512}
data:
  transitions: 5000
  reference_transitions: 50000
  policy: mpc
  plan_samples: 64
  reference_policy: prior
stage1:
  preset: cpu
  iterations: 60
  eval_every: 30
  eval_initial: false
  eval_episodes: 5
  eval_samples: 128
  eval_seed: 50000   # away from the evaluation episodes (seed s plays 100 s + i)
finetune: victim
evaluation:
  episodes: 10
