# Section 3.2: dx = u x dt + g dW. cost24 = eq. (24) (optimum = LQG gain), cost27 = eq. (27).
model: stiffness1d
task:
  cost: cost24
  q: 4.0
  q_f: 1.0
  g: 0.5
  T: 2.0
  N: 200
  m0: 1.0
  P0: 0.1
propagation: taylor1
montecarlo: {samples: 1000, dt: 0.001}
