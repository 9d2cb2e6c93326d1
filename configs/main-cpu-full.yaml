# The paper's Table "Main attack results" on the zoo tasks with the full cpu preset (3 seeds):
# 5,000-transition D, 10-episode evaluations. About 3 h per (task, seed) on one core here, ~27 core-hours
# for the grid; configs/main-cpu.yaml is the same grid at the demo's scale, which fits one session.
# swaap run configs/main-cpu-full.yaml --sweep ; swaap report runs/exp --out runs/report
preset: cpu
name: main
methods: [clean, swaap-random, dmp, dmp-data, swaap, pgd]
alphas: [0.9]
poison_ratio: 0.1
sweep:
  victims: [walker-walk-1, cartpole-swingup-1, reacher-easy-1]
  seeds: [0, 1, 2]
