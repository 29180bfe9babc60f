# ros2 run sooc_ros plant_simulator_node --ros-args --params-file config/simulator.yaml
# The plant is the planner's arm model; its parameters and noise are set here independently of the
# planner's, so model mismatch can be studied.
/**/sooc_plant_simulator:   # any namespace
  ros__parameters:
    model: arm6                  # as the planner's model (set at start)
    task_file: ""                # another model's task file (its system parameters, m0, P0, bounds)
    model_parameters: arm6.yaml
    sigma: [0.5, 0.5]            # plant noise per joint
    noise_level: acceleration    # acceleration | torque
    dt: 0.001                    # s, Euler-Maruyama step (upper bound; u held over each plan interval)
    trials: 100                  # trials per plan
    seed: 0                      # every batch uses this seed (common random numbers); -1 = random
    real_time_factor: 0.0        # 1.0 paces the stream to wall-clock time, 0 = as fast as possible
    publish_stream: false        # simulated/joint_states + simulated/hand at every step
    u_min: 0.0                   # activations outside [u_min, u_max] are refused
    u_max: 1.0
    use_plan_initial_state: true # x0 ~ N(plan mean, plan covariance at t = 0)
    initial_state: [0.0625, 2.5347, 0.0, 0.0]    # used when use_plan_initial_state is false
    initial_covariance: [0.0, 0.0, 0.0, 0.0,
                         0.0, 0.0, 0.0, 0.0,
                         0.0, 0.0, 0.0, 0.0,
                         0.0, 0.0, 0.0, 0.0]
    hit_radius: 0.01             # m
    closed_loop: false           # re-plan from measured states (planner with replan: true)
    replan_period: 0.02          # s between measured states (whole plan intervals)
    measurement_covariance: [0.0, 0.0, 0.0, 0.0,
                             0.0, 0.0, 0.0, 0.0,
                             0.0, 0.0, 0.0, 0.0,
                             0.0, 0.0, 0.0, 0.0]
    replan_timeout: 5.0          # s; real_time_factor 0: how long a trial waits for each re-plan
