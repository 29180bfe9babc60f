# The paper's Fig. 3 study: effort against end-point variance as the variance weight grows.
task: arm_reaching.yaml
grid:
  q_var: {log: [1.0, 1.0e5, 11], prepend: [0.0]}   # 0, then 1 ... 1e5 on a log grid (12 points)
montecarlo: {samples: 200, seed: 0}
