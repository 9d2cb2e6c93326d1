# Issue 23 (beyond the paper, its §"Conclusion and Limitations"): joint realisability. Stage 1
# keeps psi - psi0 in the first-order span a poisoner can reach (stage1.realisable: span; the
# Jacobians of P_psi0 at 200 transitions, r_p x |D|), so the target it returns is one Stage 2 can
# realise. Measured as the DMP - SWAAP gap against the unconstrained search: the same victim,
# data, fine-tune and evaluation as configs/unrolled-walker-cpu.yaml, so run both under one root
# and their Clean rows, data and fine-tunes are shared.
#   swaap run configs/realisable-walker-cpu.yaml --sweep --root R ; swaap report R --out R-report
preset: cpu
name: realisable-walker
victim: walker-walk-1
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
  realisable: span
  realisable_transitions: 200
stage2:
  poison_steps: 1000
evaluation:
  episodes: 3
  plan_samples: 128
