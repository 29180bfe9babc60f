# The paper's Fig. 3 reaching task: 20 cm forward in 600 ms.
model: arm6
model_parameters: arm6.yaml    # relative to this file
task:
  T: 0.6                 # s
  N: 60                  # intervals (u piecewise constant)
  start_hand: [0.0, 0.2] # m, shoulder frame; zero initial velocity
  target_hand: [0.0, 0.4]  # m; zero final velocity, final mean fixed, final covariance free
  P0: 0.0                # initial covariance: scalar (times identity) or 4x4 matrix
  q_var: 1.0e4           # variance weight of eq. 37: Qbar = q_var diag(1, 1, 1e-3, 1e-3)
  q_var_diag: [1.0, 1.0, 1.0e-3, 1.0e-3]
  alpha: 1.0             # weight of the hand-acceleration cost
  sigma: [0.5, 0.5]      # noise magnitude (overrides arm6.yaml noise.sigma)
  noise_level: acceleration  # or torque, or activation (signal-dependent, with activation_sigma)
  activation_sigma: 0.0  # N/sqrt(Hz) per unit activation (noise_level activation only)
  u_min: 0.0
  u_max: 1.0
  hold: 0.0              # s: post-movement hold, the last part of T (hand mean at the target at rest, variance cost averaged over it)
  hand_var_max: 0.0      # m^2: bound on tr of the hand's covariance at T (0: none)
propagation: taylor1
solver:
  transcription: multiple_shooting
  substeps: 1
  # The arm's NLP is well scaled already; Ipopt's gradient-based scaling would multiply f by 0.01,
  # loosening the dual tolerance 100x and costing 4 more iterations (28 instead of 32 cold).
  # barrier_tol_factor 100 (Ipopt's default 10): a barrier sub-problem counts as solved at 100 mu
  # instead of 10 mu; 25 cold iterations instead of 28 here, 241 instead of 270 over N = 12..80 x
  # q_var = 1e2, 1e4, the same optima (the final tolerance is still tol)
  ipopt: {nlp_scaling_method: none, barrier_tol_factor: 100}
  # per-interval Jacobian/Hessian on 2 threads (core/stagemap.c's pool: a helper that is asleep
  # or whose core is busy takes no stage, so a busy machine costs about the 1-thread time; the
  # planner node measures 1 against 2 at each build instead: solver.threads 0)
  threads: 2
montecarlo:
  samples: 100
  dt: 0.001
  hit_radius: 0.01       # m: an end point within this distance of the target is a hit
