# `make demo`: the whole attack pipeline on the zoo cartpole in about 15 minutes on a 2-core CPU.
# What it trims from the paper's protocol is printed at the start of the demo.
# cartpole-swingup-1: its clean return varies by ~1 between episodes (840.6 ± 0.4 over 10 in the
# zoo), so with every method playing the same 3 episodes (same seeds), an effect of a few points
# shows beyond the spread: the demo prints each method paired against Clean, episode by episode.
preset: cpu
name: demo
victim: cartpole-swingup-1
methods: [clean, swaap-random, dmp, swaap]  # DMP-data and PGD: configs/main-cpu.yaml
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
  # one evaluation of the last iterate (eval/dmp measures the target next to Clean properly)
  eval_initial: false
  eval_episodes: 1
  eval_samples: 64
stage2:
  poison_steps: 1000
evaluation:
  episodes: 3
  plan_samples: 128  # at 64 the clean return is ~817 and SWAAP shows no effect (docs/results/demo/finetune-epochs-probe-cartpole.jsonl)
# fine-tuning (victim and defenses): the cpu preset's `finetune: victim`, i.e. the setting of the
# victim's passing fine-tune robustness record in its manifest (`swaap zoo --markdown`), else one
# epoch with a warning (see swaap.finetune.resolve_for_victim)
