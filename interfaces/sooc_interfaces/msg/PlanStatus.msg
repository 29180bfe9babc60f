# The outcome of one plan request (what plan_status carries as a DiagnosticStatus, typed), and the
# error codes of the planner: the same integers on the topics, in the plan_motion action's result
# and in the get_plan service's response (nav2_msgs / moveit_msgs style).

uint8 OK = 0
uint8 WARN = 1
uint8 ERROR = 2

# error_code values
uint16 NONE = 0                  # a plan
uint16 UNKNOWN = 1
uint16 INVALID_STATE = 10        # initial_state: names, sizes, stamp, non-finite or out-of-range values
uint16 INVALID_COVARIANCE = 11   # the covariance: shape, symmetry, positive semidefinite, magnitude
uint16 INVALID_TARGET = 12       # the target: size, or outside what the model reaches
uint16 INVALID_REQUEST = 13      # any other part of the request
uint16 TIMEOUT = 20              # the solver's time limit
uint16 ITERATION_LIMIT = 21      # the solver's iteration limit
uint16 INFEASIBLE = 22           # the solver found the problem locally infeasible
uint16 SOLVER_FAILED = 23        # any other solver failure
uint16 MODEL_FAILURE = 24        # the model's own hook failed on the plan
uint16 PREEMPTED = 30            # a newer goal took over (the goal ends ABORTED)
uint16 CANCELED = 31             # the client cancelled (the goal ends CANCELED)
uint16 SUPERSEDED = 32           # a newer request came while it waited (latest wins)
uint16 CONFIGURE_FAILED = 40     # the planner's configuration could not be built
uint16 INACTIVE = 41             # a managed planner that is not active (lifecycle) refused the request
uint16 REPLAN_REFUSED = 50       # re-planning mode: a measured state refused
uint16 REPLAN_FAILED = 51        # re-planning mode: the re-plan failed (the trial keeps its commands)
uint16 REPLAN_DEADLINE = 52      # re-planning mode: the re-plan came after its interval began
uint16 REPLAN_SUPERSEDED = 53    # re-planning mode: a newer measurement came while it waited

std_msgs/Header header                    # stamp: when this status was made
builtin_interfaces/Time request_stamp     # the request's stamp (the plan's header stamp)
uint8 level                               # OK, WARN or ERROR
uint16 error_code                         # NONE, or what kept the request from a plan (the constants above)
string error_msg                          # empty for NONE, else what went wrong, naming the field and the bound
string message                            # what happened, for every outcome ("solved in 0.038 s", ...)
string model
float64 solve_time                        # [s] (0: not solved)
float64 cost                              # NaN: no plan
