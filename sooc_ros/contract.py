"""The topic contract (docs/nodes.md, "Planner node" and "Plant simulator node"), ROS-free: topic names,
their message types and QoS as plain data, and the stamp format that pairs a plan's messages.

Every node, the recorder, replay, the analysis, the demo and the bench take names and QoS from
here; nodes/qos.py turns a :class:`QoS` into an rclpy profile. Importing this module imports
nothing but the standard library.
"""
from __future__ import annotations

from dataclasses import dataclass

# ---- planner (relative names: a node's namespace applies); PLAN_ACTION is its action, GET_PLAN its service
PLAN_ACTION = "plan_motion"  # sooc_interfaces/action/PlanMotion
GET_PLAN = "get_plan"  # sooc_interfaces/srv/GetPlan: the one-shot call
INITIAL_STATE = "initial_state"
INITIAL_COVARIANCE = "initial_covariance"
TARGET = "target"
MUSCLE_COMMANDS = "muscle_commands"  # the control trajectory, whatever the model's controls are
PREDICTED_MEAN = "predicted_mean"
PREDICTED_COVARIANCE = "predicted_covariance"
OUTPUT_PREFIX = "predicted_"  # a model's extra series (models.base.Model.outputs): predicted_<name>
PREDICTED_STIFFNESS = OUTPUT_PREFIX + "stiffness"  # the arm's joint stiffness (its outputs)
PREDICTED_HAND_STIFFNESS = OUTPUT_PREFIX + "hand_stiffness"
PLAN = "plan"  # the typed plan (sooc_interfaces/msg/Plan): controls, mean, covariance, outputs, cost
PLAN_MARKERS = "plan_markers"
PREDICTED_JOINT_STATES = "predicted/joint_states"  # plan_player_node: the mean played for robot_state_publisher
PLAN_STATUS = "plan_status"
LATEST_STATUS = "plan_status/latest"  # the newest status alone, typed (`ros2 topic echo --once`)
REPLANNED_COMMANDS = "replanned_commands"  # re-planning mode: a trial's commands from a measured state
DIAGNOSTICS = "/diagnostics"
# ---- plant simulator
SIM_JOINT_STATES = "simulated/joint_states"
SIM_HAND = "simulated/hand"
SIM_TRIAL = "simulated/trial"
SIM_SUMMARY = "simulated/summary"
SIM_MARKERS = "simulated/markers"
# ---- recorder
RECORDER_STATUS = "recorder/status"

# the three messages of one plan, paired by their stamp
PLAN_TOPICS = (MUSCLE_COMMANDS, PREDICTED_MEAN, PREDICTED_COVARIANCE)


@dataclass(frozen=True)
class QoS:
    """A topic's QoS: reliable (else best effort), transient_local (latched: late joiners get the
    last ``depth`` messages; else volatile), keep-last ``depth``."""

    reliable: bool
    transient_local: bool
    depth: int


def latched(depth: int = 1) -> QoS:
    return QoS(True, True, depth)


def stream(depth: int = 10) -> QoS:
    return QoS(True, False, depth)


REQUEST_QUEUE = 1000  # initial_state: requests kept while the planner is busy (latest wins)
PLAN_QUEUE = 100  # plan messages a simulator keeps while it pairs them
TRIAL_QUEUE = 1000  # what our readers of the simulated streams keep (READ_DEPTH)
# the simulator's writers: a batch is a burst (trials x steps messages at real_time_factor 0),
# sent in windows of the writer's depth, each acknowledged by every reliable reader before the
# next (nodes.pacing.AckPacer; with depth 1000 and no waiting, a reader got 6,834 of 9,608 joint
# states). A window must stay well under ~100 KB: trials of N = 60 are ~4 KB each
BURST_DEPTH = 100  # joint states and hand points (~100 bytes)
TRIAL_BURST_DEPTH = 10  # simulated/trial
# simulated/summary: one per plan, "superseded" ones in bursts when plans come faster than the
# batches; a reliable KEEP_LAST writer drops a sample not yet acknowledged once its depth is
# full, and a loaded reader acknowledges late, so the writer keeps this many
SUMMARY_DEPTH = 1000

# name -> (message type, QoS) as published
TOPICS = {
    INITIAL_STATE: ("sensor_msgs/msg/JointState", stream(REQUEST_QUEUE)),
    INITIAL_COVARIANCE: ("std_msgs/msg/Float64MultiArray", latched(1)),
    TARGET: ("geometry_msgs/msg/PointStamped", latched(1)),
    MUSCLE_COMMANDS: ("trajectory_msgs/msg/JointTrajectory", latched(1)),
    PREDICTED_MEAN: ("trajectory_msgs/msg/JointTrajectory", latched(1)),
    PREDICTED_COVARIANCE: ("std_msgs/msg/Float64MultiArray", latched(1)),
    PREDICTED_STIFFNESS: ("std_msgs/msg/Float64MultiArray", latched(1)),
    PREDICTED_HAND_STIFFNESS: ("std_msgs/msg/Float64MultiArray", latched(1)),
    PLAN: ("sooc_interfaces/msg/Plan", latched(1)),
    PLAN_MARKERS: ("visualization_msgs/msg/MarkerArray", latched(1)),
    PREDICTED_JOINT_STATES: ("sensor_msgs/msg/JointState", stream(10)),
    PLAN_STATUS: ("diagnostic_msgs/msg/DiagnosticStatus", latched(10)),
    LATEST_STATUS: ("sooc_interfaces/msg/PlanStatus", latched(1)),
    REPLANNED_COMMANDS: ("trajectory_msgs/msg/JointTrajectory", stream(TRIAL_QUEUE)),
    DIAGNOSTICS: ("diagnostic_msgs/msg/DiagnosticArray", stream(10)),
    SIM_JOINT_STATES: ("sensor_msgs/msg/JointState", stream(BURST_DEPTH)),
    SIM_HAND: ("geometry_msgs/msg/PointStamped", stream(BURST_DEPTH)),
    SIM_TRIAL: ("trajectory_msgs/msg/JointTrajectory", stream(TRIAL_BURST_DEPTH)),
    SIM_SUMMARY: ("diagnostic_msgs/msg/DiagnosticStatus", latched(SUMMARY_DEPTH)),
    SIM_MARKERS: ("visualization_msgs/msg/MarkerArray", latched(1)),
    RECORDER_STATUS: ("diagnostic_msgs/msg/DiagnosticStatus", latched(10)),
}
OUTPUT_SPEC = ("std_msgs/msg/Float64MultiArray", latched(1))  # every model output's, stamped as predicted_covariance


def output_topic(name: str) -> str:
    """The topic of a model's output series `name` (Model.output_names)."""
    return OUTPUT_PREFIX + name


def topic_spec(name: str) -> tuple:
    """(message type, QoS) of a topic of the contract, a model output's included."""
    if name in TOPICS:
        return TOPICS[name]
    if name.startswith(OUTPUT_PREFIX):
        return OUTPUT_SPEC
    raise KeyError(f"{name!r} is not a topic of the contract")


# topics our readers subscribe with a deeper queue than the writers' (a reader that falls behind
# a window keeps the rest instead of overwriting it)
READ_DEPTH = {SIM_JOINT_STATES: TRIAL_QUEUE, SIM_HAND: TRIAL_QUEUE, SIM_TRIAL: TRIAL_QUEUE}

# ---- error codes (nav2_msgs / moveit_msgs style): what kept a request from a plan, as an integer
# with its name, the same on every path (plan_status, plan_status/latest, the plan_motion action's
# result, the get_plan service's response). sooc_interfaces/msg/PlanStatus.msg declares the same
# constants (test_contract compares them); the names are also plan_status's "error_code" value.
ERROR_CODES = {
    "NONE": 0,                # a plan
    "UNKNOWN": 1,
    "INVALID_STATE": 10,      # initial_state: names, sizes, stamp, non-finite or out-of-range values
    "INVALID_COVARIANCE": 11,  # the request's covariance (or initial_covariance): shape, symmetry, PSD, size
    "INVALID_TARGET": 12,     # the target: size, frame, outside what the model reaches
    "INVALID_REQUEST": 13,    # any other part of a request
    "TIMEOUT": 20,            # the solver's time limit
    "ITERATION_LIMIT": 21,
    "INFEASIBLE": 22,         # the solver found the problem locally infeasible
    "SOLVER_FAILED": 23,      # any other solver failure
    "MODEL_FAILURE": 24,      # the model's own hook (outputs, scene) failed on the plan
    "PREEMPTED": 30,          # a newer goal took over (the action goal ends ABORTED)
    "CANCELED": 31,           # the client cancelled (the action goal ends CANCELED)
    "SUPERSEDED": 32,         # a newer request came while it waited in the latest-wins queue
    "CONFIGURE_FAILED": 40,   # the planner's configuration could not be built
    "INACTIVE": 41,           # a managed planner that is not active (lifecycle) refused the request
    "REPLAN_REFUSED": 50,     # re-planning mode: a measured state refused
    "REPLAN_FAILED": 51,      # re-planning mode: the re-plan's solve failed (the trial keeps its commands)
    "REPLAN_DEADLINE": 52,    # re-planning mode: the re-plan came after its interval began
    "REPLAN_SUPERSEDED": 53,  # re-planning mode: a newer measurement came while it waited
}
ERROR_NAMES = {v: k for k, v in ERROR_CODES.items()}


def error_code(name: str) -> int:
    """The integer of an error-code name (KeyError naming it if it is not one)."""
    try:
        return ERROR_CODES[name]
    except KeyError:
        raise KeyError(f"{name!r} is not an error code of the contract ({', '.join(ERROR_CODES)})") from None


# ---- stamps: a plan's three messages carry the request's stamp; predicted_covariance, which has
# no header, carries it as a layout dimension labelled STAMP_LABEL_PREFIX + stamp_str(stamp)
STAMP_LABEL_PREFIX = "stamp:"


def stamp_str(stamp: tuple) -> str:
    """'<sec>.<nanosec as 9 digits>', e.g. (12, 5) -> '12.000000005'."""
    return f"{int(stamp[0])}.{int(stamp[1]):09d}"


def parse_stamp(text: str, field: str = "stamp") -> tuple:
    """(sec, nanosec) of stamp_str's format (ValueError naming the field otherwise)."""
    sec, dot, nsec = str(text).partition(".")
    if not (dot and sec.lstrip("-").isdigit() and nsec.isdigit() and len(nsec) == 9):
        raise ValueError(f"{field} {text!r} is not <sec>.<nanosec, 9 digits>")
    return int(sec), int(nsec)


def stamp_label(stamp: tuple) -> str:
    return STAMP_LABEL_PREFIX + stamp_str(stamp)


def parse_stamp_label(label: str, field: str = "predicted_covariance stamp label"):
    """The stamp of a layout label, None if the label is not a stamp label."""
    if not label.startswith(STAMP_LABEL_PREFIX):
        return None
    try:
        return parse_stamp(label[len(STAMP_LABEL_PREFIX):], field)
    except ValueError:
        raise ValueError(f"{field} {label!r} is not stamp:<sec>.<nanosec>") from None
