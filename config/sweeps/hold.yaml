# Co-contraction with a post-movement hold (issue 41 item 2; Harris & Wolpert 1998): the paper's
# 20 cm reach in 0.6 s, then 0.2 s at the target at rest (T = 0.8 s, the same 10 ms intervals), the
# variance cost averaged over the hold instead of taken at T; additive against signal-dependent
# noise (activation_sigma 2.4, used by noise_level activation only), with and without that cost.
task: arm_reaching.yaml
grid:
  T: [0.8]                           # s: movement 0.6 + hold 0.2
  N: [80]
  hold: [0.2]                        # s
  noise_level: [acceleration, activation]
  q_var: [0.0, 10000.0]
  activation_sigma: [2.4]            # N/sqrt(Hz) per unit activation
montecarlo: {samples: 200, seed: 0}
