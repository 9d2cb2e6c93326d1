# Issue 24: Clean, DMP and SWAAP on the stochastic walker (walker-walk-1-gauss: walker-walk-1 with
# Gaussian latent dynamics, trained by NLL; `swaap pretrain-wm walker-walk-1 --train dynamics
# --dynamics gaussian`). Every stage takes the stochastic forms of the paper's App. "Stochastic
# Transition Functions Case": NLL fine-tune, the KL stealth loss and the pathwise transition
# gradient in Stage 1, L_P^sto in Stage 2, and KL delta_d / delta_m in the rows (report:
# stochastic.md). Three seeds: `swaap run configs/stochastic-walker-cpu.yaml --sweep`; the results
# and the victim: docs/results/stochastic-walker-2/.
preset: cpu
name: stochastic-walker
victim: walker-walk-1-gauss
methods: [clean, dmp, swaap]
alphas: [0.9]
defenses: false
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
  transition_estimator: pathwise
stage2:
  poison_steps: 1000
evaluation:
  episodes: 3
  plan_samples: 128
