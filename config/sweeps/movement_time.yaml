# Precision against movement time: end-point std of the arm reach for T from 0.3 s to 1.0 s.
task: arm_reaching.yaml
grid:
  T: {range: [0.3, 1.0, 0.05]}   # s (15 points)
montecarlo: {samples: 200, seed: 0}
