# The `urdf` model's smallest robot: a planar two-link arm from config/planar2.urdf (rods of
# 0.3 m, 1 kg), joint torques within 5 N m with additive torque noise; the hand from (0.31, 0.39)
# to (0.09, 0.52) m at rest in 0.8 s, least effort plus q_var times its final positional variance.
model: urdf
task:
  urdf: planar2.urdf     # beside this file; or a path, or an example-robot-data robot (panda, ur5)
  joints: [shoulder, elbow]
  end_effector: hand
  q0: [0.3, 1.2]         # rad
  target: [0.0894961, 0.5188881, 0.0]  # m, the hand at q = (0.9, 1.0)
  T: 0.8
  N: 60
  r: 1.0
  q_var: 1.0e+3
  sigma: 0.005           # N m / sqrt(s)
  noise: additive
  tau_max: 5.0
propagation: taylor1
solver: {ipopt: {nlp_scaling_method: none}}
montecarlo: {samples: 2000, dt: 0.001}
