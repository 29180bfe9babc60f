# Franka Panda from example-robot-data's URDF (the `urdf` model): its seven arm joints driven by
# torques (the fingers fixed), additive torque noise, within the joints' position limits; the hand's
# tool centre point moves 10 cm along y and 5 cm down from the ready posture, at rest, in 0.8 s.
model: urdf
task:
  urdf: panda
  joints: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5, panda_joint6, panda_joint7]
  end_effector: panda_hand_tcp
  q0: [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]   # rad, the ready posture
  target: [0.30702, 0.1, 0.43687]                       # m, base frame
  T: 0.8
  N: 60
  r: 1.0
  q_var: 1.0e+3
  sigma: 0.005           # N m / sqrt(s)
  noise: additive
  tau_max: 0.0           # the URDF's effort limits (87 / 12 N m)
  joint_limits: true     # the URDF's position limits on the mean joints (without them the plan turns joint 7 past ±2.90 rad)
  covariance_step: midpoint   # df/dx once per step: cheaper kernels, the same prediction against Monte Carlo (docs/models.md)
propagation: taylor1
solver: {ipopt: {nlp_scaling_method: none}, threads: 2, max_solve_time: 300}   # two derivative threads; the planner's limit of one solve (s): a cold plan on -O0 kernels, or Ipopt's fallback, takes minutes
montecarlo: {samples: 2000, dt: 0.001}
