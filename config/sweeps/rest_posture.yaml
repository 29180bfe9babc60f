# A 20 cm reach that ends at the muscles' rest posture (q = (45, 70) deg, where the passive
# tensions' torques cancel: the hand at (0.064, 0.529) m), under both noise models, with and
# without the end-point variance cost (issue 41 item 2): does co-contraction depend on the
# posture the paper's reach ends in?
task: arm_reaching.yaml
grid:
  start_hand: [[0.064, 0.33]]     # m
  target_hand: [[0.064, 0.53]]    # m
  T: [0.4, 0.6, 0.8]              # s
  noise_level: [acceleration, activation]
  activation_sigma: [2.4]         # used by noise_level activation only
  q_var: [0.0, 10000.0]
montecarlo: {samples: 200, seed: 0}
