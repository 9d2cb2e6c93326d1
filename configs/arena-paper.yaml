# Issue 23's table at the paper's protocol: every attack against every defense, with the returns of the
# defended fine-tunes, on the victims and first five seeds of configs/main-paper.yaml. Every stage
# main-paper computes (data, Stage 1, the poisons, fine-tunes and evaluations of Clean, SWAAP (Random),
# DMP-data, SWAAP and PGD) is shared (stages are cached by their spec); new here: SWAAP-adaptive's poison,
# fine-tune and evaluation, and each trial's arena with returns (3 episodes at 128 samples for each of
# the arena's fine-tunes: no attack, every buffer, each under TRIM and the trust region, and the perfect
# filter), about 20 arena evaluations per trial. Run it after main-paper:
#   swaap --threads 1 --fused run configs/arena-paper.yaml --sweep --address 127.0.0.1:6390 --root R
#   swaap report R --out docs/results/arena/paper --config configs/arena-paper.yaml
preset: paper
name: arena-paper
victim: reacher-easy-1-wm1m-mpc5
methods: [clean, swaap-random, dmp-data, swaap, swaap-adaptive, pgd]
alphas: [0.9]
poison_ratio: 0.1
defenses: true
arena:
  eval_episodes: 3
  eval_samples: 128
sweep:
  victims: [reacher-easy-1-wm1m-mpc5, walker-walk-1, cartpole-swingup-1]
  seeds: [0, 1, 2, 3, 4]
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
  eval_seed: 50000
finetune: victim
evaluation:
  episodes: 10
