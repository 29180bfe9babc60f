# ros2 run sooc_ros plant_simulator_node --ros-args --params-file config/simulator.yaml
# The plant is the model's first problem (its system, control bounds, m0 and P0); its numbers are
# set here independently of the planner's, so model mismatch can be studied. This is the arm's
# table; another model's task.* and system.* come from its task dataclass and task file.
/**/sooc_plant_simulator:   # any namespace
  ros__parameters:
    model: arm6                  # as the planner's model (set at start)
    task_file: ""                # a task file: its values become the task.*, system.* and initial_* defaults
    task:                        # the plant's task (the arm: its noise and activation bounds matter)
      T: 0.6
      N: 60
      target_hand: [0.0, 0.4]
      hold: 0.0
      hand_var_max: 0.0
      P0: [0.0]
      q_var: 10000.0
      q_var_diag: [1.0, 1.0, 0.001, 0.001]
      alpha: 1.0
      sigma: [0.5, 0.5]          # plant noise per joint
      noise_level: acceleration  # acceleration | torque | activation (signal-dependent)
      activation_sigma: 0.0      # N/sqrt(Hz) per unit activation (noise_level activation)
      u_min: 0.0                 # activations outside [u_min, u_max] are refused
      u_max: 1.0
    model_parameters: arm6.yaml
    initial_state: [0.0625407617964917, 2.5347077429130977, 0.0, 0.0]   # used when use_plan_initial_state is false
    initial_covariance: [0.0, 0.0, 0.0, 0.0,
                         0.0, 0.0, 0.0, 0.0,
                         0.0, 0.0, 0.0, 0.0,
                         0.0, 0.0, 0.0, 0.0]
    dt: 0.001                    # s, integration step (upper bound; u held over each plan interval)
    scheme: heun                 # heun (weak order 2 for noise on velocities or constant noise) or euler
    trials: 100                  # trials per plan
    seed: 0                      # every batch uses this seed (common random numbers); -1 = random
    real_time_factor: 0.0        # 1.0 paces the stream to wall-clock time, 0 = as fast as possible
    publish_stream: false        # simulated/joint_states + simulated/hand at every step
    use_plan_initial_state: true # x0 ~ N(plan mean, plan covariance at t = 0)
    hit_radius: 0.01             # m (the arm's hand)
    dt_bias: false               # true: also on dt / 2 (same noise): the step's bias of the final mean in the summary
    feedback: false              # apply a typed plan's gains (planner with gains: true), u clipped to the bounds
    feedback_filter: false       # with feedback: the gains act on a Kalman filter's estimate (measured every replan_period)
    closed_loop: false           # re-plan from measured states (planner with replan: true)
    replan_period: 0.02          # s between measured states (whole plan intervals)
    replan_timeout: 5.0          # s; real_time_factor 0: how long a trial waits for each re-plan
    sensory_delay: 0.0           # s (whole plan intervals); the measured state sent at node k is node k - delay's
    command_delay: 0.0           # s (whole plan intervals) from a re-plan's arrival to its effect
    measurement_covariance: [0.0]   # n x n row-major, or v for v I
    system:
      sigma: [0.5, 0.5]          # the plant's system parameters over the task's
      activation_sigma: 0.0
