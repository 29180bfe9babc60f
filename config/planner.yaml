# ros2 run sooc_ros planner_node --ros-args --params-file config/planner.yaml
# Every parameter is declared with a description and range (ros2 param describe /sooc_planner ...).
/**/sooc_planner:   # any namespace
  ros__parameters:
    model: arm6                      # arm6 | spider | stiffness1d | chain | an installed model | package.module:attribute
    task_file: ""                    # a `sooc plan` task file: its values become the task.* defaults
    model_parameters: arm6.yaml      # path, or a file in the package's config/
    task:
      T: 0.6                         # s
      N: 60                          # control intervals
      q_var: 10000.0                 # variance weight (eq. 37)
      q_var_diag: [1.0, 1.0, 0.001, 0.001]   # final-variance weights of q1, q2, q1_dot, q2_dot
      alpha: 1.0                     # hand-acceleration weight
      sigma: [0.5, 0.5]              # noise magnitude per joint
      noise_level: acceleration      # acceleration | torque | activation (signal-dependent)
      activation_sigma: 0.0          # N/sqrt(Hz) per unit activation (noise_level activation)
      u_min: 0.0
      u_max: 1.0
      target_hand: [0.0, 0.4]        # m, default target until a target message arrives
      hold: 0.0                      # s, post-movement hold at the target (the last part of T; 0: none)
      hand_var_max: 0.0              # m^2, bound on the hand's final variance (0: none)
      P0: [0.0]                      # initial covariance until initial_covariance arrives: v (v I) or 4x4 row-major
    propagation: taylor1             # linear | taylor1 | taylor2
    solver:
      transcription: multiple_shooting   # multiple_shooting | collocation
      max_iter: 500
      tol: 1.0e-8
      codegen: true                  # compile the NLP to C once, cached in ~/.cache/sooc_ros
      tiered_compile: true           # a new structure: -O0 kernels at once, -O1 in the background
      threads: 0                     # per-interval derivative threads; 0: the faster of 1 and 2, measured at each build (2 where a cold solve is longer than 5 s)
      nlp_scaling: none              # Ipopt nlp_scaling_method: none | gradient-based
      barrier_tol_factor: 100.0      # Ipopt's (default 10): 25 instead of 28 cold iterations on the arm
    max_solve_time: 10.0             # s; a longer solve ends with a TIMEOUT status (default: the task file's solver.max_solve_time, else 10)
    warm_start: true
    grid_error: false                # true: also solve on 2N intervals, grid_error_cost_abs in plan_status
    gains: false                     # true: LQG feedback gains and the closed loop's covariance in the typed plan
    replan: false                    # re-planning mode: measured states of simulated trials -> replanned_commands
    replan_measurement_covariance: [0.0]   # n x n row-major, or v for v I
    replan_filter: false             # re-plan from a Kalman filter's estimate and covariance, not the raw state
    replan_time_limit: 0.0           # s; a re-plan's deadline (0: every re-plan converges; see README)
    replan_lookahead: 1              # plan intervals; re-plan from the state predicted this far on (0: the measured one)
    replan_spin: 0.03                # s the re-plan worker polls (a busy core) before it sleeps (0: sleep at once)
    replan_give_up: 0.05             # s; a re-plan not converged (nor close) by then gives up (0: never)
    replan_soft_terminal: 4          # re-plans with at most this many intervals left: terminal equalities as a penalty (0: hard)
    replan_terminal_penalty: 1.0e+8  # that penalty's weight, per squared unit of the residuals
    replan_predict: true             # between re-plans, predict the trial's next re-plan as its warm start (false: none)
    replan_priority: 0               # SCHED_FIFO priority (1-99) of the re-plan worker while it re-plans, where permitted (0: normal scheduling)
