# Co-contraction against the size of signal-dependent noise (issue 41 item 2): the paper's reach
# (T = 0.6 s) under noise_level activation, each muscle's tension noise std activation_sigma x its
# activation, from a quarter to four times the value that matches the additive noise's end-point
# std (2.4), with and without the end-point variance cost.
task: arm_reaching.yaml
grid:
  noise_level: [activation]
  activation_sigma: [0.6, 1.2, 2.4, 4.8, 9.6]   # N/sqrt(Hz) per unit activation
  q_var: [0.0, 10000.0]
montecarlo: {samples: 200, seed: 0}
