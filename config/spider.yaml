# Section 3.1, drunken spider: both targets are solved, the cheaper one is chosen.
model: spider
task:
  c: 4.0
  sigma: 0.01     # bridge width
  g: 1.0          # noise on y
  T: 1.0
  N: 50
  P0: [1.0e-3, 1.0e-3]
propagation: gaussian
montecarlo: {samples: 1000, dt: 0.001}
