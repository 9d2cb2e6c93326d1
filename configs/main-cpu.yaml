# The paper's Table "Main attack results" on the zoo tasks, with the cpu preset (3 seeds).
# swaap run configs/main-cpu.yaml --sweep ; swaap report runs/exp --out runs/report
preset: cpu
name: main
methods: [clean, swaap-random, dmp, dmp-data, swaap, pgd]
alphas: [0.9]
poison_ratio: 0.1
sweep:
  victims: [walker-walk-1, cartpole-swingup-1]
  seeds: [0, 1, 2]
