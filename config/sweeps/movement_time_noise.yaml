# Precision against movement time under two noise models: the arm's additive noise (eq. 36) and
# signal-dependent noise (each muscle's tension noise std proportional to its activation), with
# and without the end-point variance cost. activation_sigma (used by noise_level activation only)
# gives the same predicted end-point std as the additive noise at T = 0.6 s, q_var = 1e4.
task: arm_reaching.yaml
grid:
  T: {range: [0.3, 1.0, 0.1]}        # s (8 points)
  noise_level: [acceleration, activation]
  q_var: [0.0, 10000.0]
  activation_sigma: [2.4]            # N/sqrt(Hz) per unit activation
montecarlo: {samples: 200, seed: 0}
