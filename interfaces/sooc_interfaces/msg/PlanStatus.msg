# The outcome of one plan request (what plan_status carries as a DiagnosticStatus, typed).

uint8 OK = 0
uint8 WARN = 1
uint8 ERROR = 2

std_msgs/Header header                    # stamp: when this status was made
builtin_interfaces/Time request_stamp     # the request's stamp (the plan's header stamp)
uint8 level                               # OK, WARN or ERROR
string category                           # OK, INVALID_REQUEST, TIMEOUT, ITERATION_LIMIT, INFEASIBLE, SOLVER_FAILURE, MODEL_FAILURE, SUPERSEDED, CANCELED, ...
string message
string model
float64 solve_time                        # [s] (0: not solved)
float64 cost                              # NaN: no plan
