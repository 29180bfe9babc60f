# One plan of the sooc_ros planner: open-loop controls with the predicted mean and covariance of
# the state, in one message (no pairing of topics by stamp). Matrices are row-major.

std_msgs/Header header           # stamp: the request's stamp; frame_id: the model's frame
string model                     # the model planned (sooc models lists them)
string problem                   # the chosen alternative's label
string[] state_names             # n names
string[] control_names           # m names
float64[] t                      # N + 1 node times (s) from the start; u_k holds on [t_k, t_k+1)
float64[] controls               # N x m
float64[] mean                   # (N + 1) x n: the predicted mean at each node
float64[] covariance             # (N + 1) x n x n: the predicted covariance at each node
# feedback around the plan (the planner's gains parameter; empty when not computed): the
# time-varying LQG gains K_k of u = u_k + K_k (x(t_k) - mean_k), held on [t_k, t_k+1) and
# clipped to the control bounds, and the covariance the closed loop is predicted to have
float64[] gains                  # N x m x n
float64[] closed_loop_covariance # (N + 1) x n x n
# the model's extra series (the arm's joint and hand stiffness): output k is (N + 1) x
# output_rows[k] x output_cols[k] numbers of outputs, in the order of output_names
string[] output_names
uint32[] output_rows
uint32[] output_cols
float64[] outputs
float64 cost
string[] cost_term_names
float64[] cost_terms
string solver_status             # the method's own status (Solve_Succeeded, Newton_Converged, ...)
string method                    # ipopt, riccati_ipm, newton, ...
uint32 iterations
float64 solve_time               # [s]
