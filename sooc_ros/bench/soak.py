"""Section soak: the planner node's action, service and topic intake under a sustained mix.

Every client call is made on the client executor's own thread (a timer callback), so a response
cannot arrive before rclpy's ActionClient has registered its request (ros2/rclpy#1123: a goal
sent from another thread can lose its response in the client, which then looks like a goal the
server never answered).
"""
from __future__ import annotations

import os
import subprocess
import threading
import time

import numpy as np

from .common import stat

GOALS_PER_S = 5.0        # half of them cancelled as soon as accepted
CALLS_PER_S = 2.0        # get_plan
TOPIC_PER_S = 12.0       # initial_state requests
PARAMETER_EVERY_S = 5.0  # a parameter flip (task.q_var between two values)
RESPONSE_BOUND_S = 0.1   # a goal's response (accepted or rejected) is due within this
DRAIN_S = 60.0           # after the mix: time for the last results


def _rss_mb(pid: int) -> tuple:
    """(VmRSS, VmHWM) of a process in MB."""
    vals = {}
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS", "VmHWM")):
                vals[line.split(":")[0]] = int(line.split()[1]) / 1024
    return vals.get("VmRSS", float("nan")), vals.get("VmHWM", float("nan"))


def section_soak(args) -> dict:
    """The planner node (its own process, as `ros2 run` starts it) under GOALS_PER_S goals (half
    cancelled), CALLS_PER_S get_plan calls, TOPIC_PER_S topic requests and a parameter flip every
    PARAMETER_EVERY_S, for ``--soak-seconds`` (20 with --tiny); then DRAIN_S for the results.
    Reports each goal's response latency, the goals without a response or a terminal state, what
    the cancelled ones ended as, the calls without a response and the node's memory over time."""
    import rclpy
    from action_msgs.msg import GoalStatus
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rclpy.action import ActionClient
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState

    from sooc_interfaces.action import PlanMotion
    from sooc_interfaces.srv import GetPlan

    from .. import contract as T
    from ..demo import _executable
    from ..models.tasks import load_arm
    from ..nodes.qos import qos_reliable

    seconds = 20.0 if args.tiny else float(args.soak_seconds)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ns = f"/soak_{os.getpid()}"
    proc = subprocess.Popen(_executable("planner_node") + ["--ros-args", "-r", f"__ns:={ns}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    err_lines: list = []
    threading.Thread(target=lambda: err_lines.extend(proc.stderr), daemon=True).start()
    rclpy.init()
    node = Node("sooc_soak_client")
    act = ActionClient(node, PlanMotion, f"{ns}/{T.PLAN_ACTION}")
    srv = node.create_client(GetPlan, f"{ns}/{T.GET_PLAN}")
    params = node.create_client(SetParameters, f"{ns}/sooc_planner/set_parameters")
    pub = node.create_publisher(JointState, f"{ns}/{T.INITIAL_STATE}", qos_reliable(10))
    q0 = load_arm("arm6.yaml").inverse_kinematics([0.0, 0.2])
    rng = np.random.default_rng(0)
    goals: list = []   # {"sent", "answered", "accepted", "cancel", "status"}
    calls: list = []   # (sent, future)
    samples: list = []  # (t, rss, hwm)
    stamp = [1000]

    def state() -> JointState:
        stamp[0] += 1
        js = JointState(name=["shoulder", "elbow"], position=[float(v) for v in q0 + rng.uniform(-0.02, 0.02, 2)])
        js.header.stamp.sec = stamp[0]
        return js

    def send_goal() -> None:
        rec = {"sent": time.monotonic(), "cancel": len(goals) % 2 == 0}
        goals.append(rec)
        goal = PlanMotion.Goal()
        goal.initial_state = state()

        def on_response(fut, rec=rec):
            rec["answered"] = time.monotonic()
            handle = fut.result()
            rec["accepted"] = handle.accepted
            if handle.accepted:
                if rec["cancel"]:
                    handle.cancel_goal_async()
                handle.get_result_async().add_done_callback(
                    lambda r, rec=rec: rec.__setitem__("status", r.result().status))
        act.send_goal_async(goal).add_done_callback(on_response)

    def send_call() -> None:
        req = GetPlan.Request()
        req.initial_state = state()
        calls.append((time.monotonic(), srv.call_async(req)))

    flip = [False]

    def send_parameter() -> None:
        flip[0] = not flip[0]
        value = ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=2e4 if flip[0] else 1e4)
        params.call_async(SetParameters.Request(parameters=[Parameter(name="task.q_var", value=value)]))

    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    try:
        if not (act.wait_for_server(timeout_sec=180) and srv.wait_for_service(timeout_sec=60)
                and params.wait_for_service(timeout_sec=60)):
            raise RuntimeError("the planner node's action, service or parameters did not come up")
        end = time.monotonic() + 60
        while pub.get_subscription_count() == 0 and time.monotonic() < end:
            time.sleep(0.01)
        t0 = time.monotonic()
        timers = [node.create_timer(1.0 / GOALS_PER_S, send_goal),
                  node.create_timer(1.0 / CALLS_PER_S, send_call),
                  node.create_timer(1.0 / TOPIC_PER_S, lambda: pub.publish(state())),
                  node.create_timer(PARAMETER_EVERY_S, send_parameter)]
        while time.monotonic() - t0 < seconds:
            time.sleep(min(10.0, seconds / 10))
            samples.append((time.monotonic() - t0, *_rss_mb(proc.pid)))
        for tm in timers:
            node.destroy_timer(tm)
        end = time.monotonic() + DRAIN_S
        while time.monotonic() < end and not (all("answered" in g for g in goals) and all(
                "status" in g for g in goals if g.get("accepted")) and all(f.done() for _, f in calls)):
            time.sleep(0.5)
        rss_end, hwm = _rss_mb(proc.pid)
    finally:
        ex.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)
        rclpy.try_shutdown()
        proc.send_signal(2)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
    latency = np.asarray([g["answered"] - g["sent"] for g in goals if "answered" in g], float)
    accepted = [g for g in goals if g.get("accepted")]
    cancelled = [g for g in accepted if g["cancel"]]
    names = {GoalStatus.STATUS_SUCCEEDED: "succeeded", GoalStatus.STATUS_CANCELED: "canceled",
             GoalStatus.STATUS_ABORTED: "aborted"}
    ended = {}
    for g in cancelled:
        key = names.get(g.get("status"), "none" if "status" not in g else str(g["status"]))
        ended[key] = ended.get(key, 0) + 1
    first = samples[0][1] if samples else float("nan")
    return {
        "seconds": seconds, "goals": len(goals), "calls": len(calls),
        "goal_response_s": stat(latency) if latency.size else None,
        "goal_responses_over_bound": int(np.sum(latency > RESPONSE_BOUND_S)),
        "goals_without_response": sum(1 for g in goals if "answered" not in g),
        "goals_rejected": sum(1 for g in goals if g.get("accepted") is False),
        "accepted_without_terminal_state": sum(1 for g in accepted if "status" not in g),
        "cancelled_goals_ended": ended,
        "calls_without_response": sum(1 for _, f in calls if not f.done()),
        "rss_first_sample_mb": first, "rss_end_mb": rss_end, "rss_growth_mb": rss_end - first,
        "vm_hwm_mb": hwm, "rss_samples_mb": [[round(t, 1), round(r, 2)] for t, r, _ in samples],
        "node_traceback": any("Traceback" in ln for ln in err_lines),
        "note": f"planner (arm task) in its own process; {GOALS_PER_S:g} goals/s (every other one "
                f"cancelled when accepted), {CALLS_PER_S:g} get_plan/s, {TOPIC_PER_S:g} topic "
                f"requests/s, task.q_var flipped every {PARAMETER_EVERY_S:g} s; a goal's response is "
                f"due within {RESPONSE_BOUND_S * 1e3:g} ms; memory from the first sample (after "
                f"{min(10.0, seconds / 10):g} s) to the end",
    }
