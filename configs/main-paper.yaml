# Issue 19: the paper's Table "Main attack results" at the paper's protocol, on the zoo victims whose
# clean fine-tune record passes (|change| <= 3%, Welch p > 0.05 over 30 paired episodes):
#   reacher-easy-1-wm1m-mpc5  (10^6 clean transitions of pretraining; the paper fine-tune, 100 epochs
#                              at lr 1e-4: 926.1 -> 940.1, p 0.822)
#   walker-walk-1             (its longest passing setting, 3 epochs at lr 1e-4: 917.5 -> 911.3, p 0.568)
# and a third task whose record fails only the p criterion (issue 17 has no third passing victim):
#   cartpole-swingup-1        (the paper fine-tune raises it, 840.6 -> 851.7, +1.3%; its episodes
#                              differ by < 1, so any shift is significant: p 8e-32; harmless)
# `finetune: victim` fine-tunes each as its record says. Paper protocol otherwise: |D| = 5,000
# victim-MPC transitions (64 planning samples, 3% random actions), |D_all| = 50,000, r_p = 0.1,
# alpha = 0.9, Stage 2 at 5,000 steps, 10 evaluation episodes at 512 samples, horizon 3.
# One deviation: Stage 1 at this machine's scale (the prior acts in its rollouts, lambda 1.0, 60
# outer iterations, the target chosen between the checkpoints at 30 and 60 by 5 episodes at 128
# samples; at 512, the deployed planner, for reacher); the paper's MPC-acting Stage 1 costs
# ~0.15 s a step here. 30 iterations found no
# harmful reacher target (docs/results/stage1-runs/reacher-easy-1-wm1m-mpc5-probe/).
# Ten seeds; each redraws D, Stage 1, Stage 2, the fine-tunes and the evaluations (Stage 1 is not
# shared across seeds). Trials run seed by seed (both victims' seed 0 first).
# On a one-machine Ray cluster on loopback:
#   python -m swaap.runner.ray_node start --head --port 6390 --num-cpus 2
#   swaap --threads 1 --fused run configs/main-paper.yaml --sweep --address 127.0.0.1:6390 --root R
#   ray stop
#   swaap report R --out docs/results/main-paper-protocol
preset: paper
name: main-paper
victim: reacher-easy-1-wm1m-mpc5
# SWAAP right after Clean: a partial grid has the paired SWAAP − Clean first
methods: [clean, swaap, swaap-random, dmp, dmp-data, pgd]
alphas: [0.9]
poison_ratio: 0.1
sweep:
  victims: [reacher-easy-1-wm1m-mpc5, walker-walk-1, cartpole-swingup-1]
  seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8, 9]
  victim_fields:
    # reacher's targets chosen at 128 samples were not harmful to the 512-sample planner that is
    # deployed (docs/results/stage1-runs/reacher-easy-1-wm1m-mpc5-probe/): choose them with it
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
  # 2 episodes side by side: as fast per agent step here as 10 (1.39 vs 1.21 and 1.42 agent
  # steps/s, walker-walk-1 at 512 samples, one thread, Zen 1, beside the grid:
  # benchmarks/results/2026-12-25-amd-zen1/evaluate-batch-size.txt), and each finished pair is
  # saved, so an interrupted evaluation resumes at its next pair, not at its first episode
  num_envs: 2
