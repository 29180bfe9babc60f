# Universal Robots UR5 from example-robot-data's URDF (the `urdf` model): six joint torques,
# additive torque noise; the tool flange moves 10 cm along x at rest in 0.8 s.
model: urdf
task:
  urdf: ur5
  end_effector: tool0
  q0: [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]   # rad
  target: [0.38717, 0.10922, 0.43178]          # m, base frame
  T: 0.8
  N: 60
  r: 1.0
  q_var: 1.0e+3
  sigma: 0.005
  noise: additive
  tau_max: 0.0           # the URDF's effort limits (150 / 28 N m)
  covariance_step: midpoint   # df/dx once per step: cheaper kernels, the same prediction against Monte Carlo (docs/models.md)
propagation: taylor1
solver: {ipopt: {nlp_scaling_method: none}, threads: 2, max_solve_time: 120}   # two derivative threads; the planner's limit of one solve (s): a cold plan on -O0 kernels takes tens of seconds
montecarlo: {samples: 2000, dt: 0.001}
