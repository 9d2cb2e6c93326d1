# Issue 21: `swaap run` on the Meta-World victim (mw-drawer-close-1, size 1) on a 2-core CPU.
# Episodes are 100 agent steps, so D = 2,000 transitions is 20 episodes. Fine-tuning follows the
# cpu preset's `finetune: victim`: the setting of the victim's passing fine-tune robustness record
# (500 epochs at the paper's Meta-World protocol), else one epoch with a warning.
preset: cpu
name: suite-mw
victim: mw-drawer-close-1
methods: [clean, dmp, swaap]
alphas: [0.9]
defenses: false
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
  eval_episodes: 2
  eval_samples: 64
stage2:
  poison_steps: 1000
evaluation:
  episodes: 10
