# The end-point variance as a constraint instead of a cost (issue 41 item 2): no variance cost
# (q_var 0), the hand's final variance tr(J P_q J^T) bounded by 4e-5 m^2 (a total std of 6.3 mm,
# below the q_var = 1e4 optimum's 7.9 mm at T = 0.6 s), effort and co-contraction against the
# movement time under additive and signal-dependent noise (activation_sigma 2.4).
task: arm_reaching.yaml
grid:
  T: {range: [0.4, 1.0, 0.1]}        # s (7 points)
  noise_level: [acceleration, activation]
  q_var: [0.0]
  hand_var_max: [4.0e-5]             # m^2
  activation_sigma: [2.4]            # N/sqrt(Hz) per unit activation
montecarlo: {samples: 200, seed: 0}
