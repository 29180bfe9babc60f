"""Section node: the planner node's answer latency over DDS, less the solve."""
from __future__ import annotations

import os
import subprocess
import time

import numpy as np

from .common import stat, peak_mb


def section_node(args) -> dict:
    """Planner node in its own process (as `ros2 run` starts it), requests from this process."""
    import threading

    import rclpy
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from trajectory_msgs.msg import JointTrajectory

    from ..demo import _executable
    from ..nodes import conversions as C
    from .. import contract as T
    from ..contract import parse_stamp
    from ..nodes.qos import qos_latched, qos_reliable

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    ns = f"/bench_{os.getpid()}"
    proc = subprocess.Popen(_executable("planner_node") + [
        "--ros-args", "-r", f"__ns:={ns}", "-p", f"task.N:={args.N}",
        "-p", f"solver.codegen:={'false' if args.no_codegen else 'true'}"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    rclpy.init()
    client = Node("sooc_bench_client")
    # Raw (serialized) subscriptions: the arrival time is taken before any Python decoding, which
    # is the client's cost, not the node's; it is measured separately (client_decode_s).
    from rclpy.serialization import deserialize_message

    from sooc_interfaces.msg import Plan as PlanMsg
    from visualization_msgs.msg import MarkerArray

    types = {"u": JointTrajectory, "m": JointTrajectory, "c": Float64MultiArray,
             "k": Float64MultiArray, "h": Float64MultiArray, "mk": MarkerArray, "p": PlanMsg}
    arrivals = {k: [] for k in types}
    got = {k: {} for k in types}
    decode = []
    solve_times, parts = {}, {}

    def stamp_of(kind, msg):
        if kind in ("c", "k", "h"):
            return C.covariance_series_arrays(msg)[1]
        return C.stamp_tuple(msg.markers[0].header.stamp if kind == "mk" else msg.header.stamp)

    def collect():
        for kind, items in arrivals.items():
            while items:
                t, data = items.pop(0)
                t0 = time.perf_counter()
                msg = deserialize_message(data, types[kind])
                decode.append((kind, time.perf_counter() - t0))
                got[kind][stamp_of(kind, msg)] = t

    def on_status(st):
        v = C.diagnostic_values(st)
        if st.level == DiagnosticStatus.OK:
            stamp = parse_stamp(v["request_stamp"])
            solve_times[stamp] = float(v["solve_time_s"])
            parts[stamp] = {k: float(v.get(k, "nan")) for k in ("outputs_s", "scene_s", "publish_s", "wait_s", "queue_s")}

    topics = {"u": T.MUSCLE_COMMANDS, "m": T.PREDICTED_MEAN, "c": T.PREDICTED_COVARIANCE,
              "k": T.PREDICTED_STIFFNESS, "h": T.PREDICTED_HAND_STIFFNESS, "mk": T.PLAN_MARKERS,
              "p": T.PLAN}
    for kind, topic in topics.items():
        client.create_subscription(types[kind], f"{ns}/{topic}",
                                   lambda data, k=kind: arrivals[k].append((time.perf_counter(), data)),
                                   qos_latched(1), raw=True)
    client.create_subscription(DiagnosticStatus, f"{ns}/{T.PLAN_STATUS}", on_status, qos_latched(10))
    pub = client.create_publisher(JointState, f"{ns}/{T.INITIAL_STATE}", qos_reliable(10))
    ex = SingleThreadedExecutor()
    ex.add_node(client)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    q0 = np.array([0.06254, 2.53471])
    overheads, split = [], []
    try:
        end = time.time() + 60
        while pub.get_subscription_count() == 0 and time.time() < end:
            time.sleep(0.01)
        # 4x the repeats: a re-plan takes ~10 ms, and DDS delivery on a 2-core machine is noisy
        # (medians of 5 ranged 3.7..5.4 ms between runs)
        for i in range(4 * args.repeats + 1):
            stamp = (1000 + i, 0)
            msg = JointState(name=["shoulder", "elbow"], position=(q0 + np.deg2rad([0.5 * i, 0])).tolist(),
                             velocity=[0.0, 0.0])
            msg.header.stamp = C.to_time(stamp)
            sent = time.perf_counter()
            pub.publish(msg)
            end = time.time() + 180
            while time.time() < end and not (all(stamp in got[k] for k in got) and stamp in solve_times):
                time.sleep(0.0002)
                collect()
            if i > 0:  # the first request includes the one-time NLP build
                overheads.append(max(got[k][stamp] for k in got) - sent - solve_times[stamp])
                split.append({**parts[stamp], "solve_s": solve_times[stamp]})
    finally:
        ex.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)
        rclpy.try_shutdown()
        proc.send_signal(2)
        proc.wait(timeout=10)
    per_request = {}
    for kind, dt in decode:
        per_request.setdefault(kind, []).append(dt)
    client_decode = [sum(v[i] for v in per_request.values()) for i in range(min(map(len, per_request.values())))]
    outputs = [s["outputs_s"] + s["scene_s"] for s in split]
    publish = [s["publish_s"] for s in split]
    rest = [h - o - p for h, o, p in zip(overheads, outputs, publish)]
    inside = [s["wait_s"] - s["solve_s"] for s in split]  # request received -> plan published, less the solve
    return {"overhead_s": stat(overheads), "outputs_s": stat(outputs),
            "model_outputs_s": stat([s["outputs_s"] for s in split]), "publish_s": stat(publish),
            "dds_and_intake_s": stat(rest), "queue_s": stat([s["queue_s"] for s in split]),
            "in_planner_s": stat(inside),
            "dds_s": stat([h - i for h, i in zip(overheads, inside)]),
            "client_decode_s": stat(client_decode), "N": args.N,
            "note": "planner in its own process; overhead = request published -> every plan message "
                    "(commands, mean, covariance, joint and hand stiffness, markers, the typed plan) taken by the "
                    "client (rclpy raw subscriptions), less the solve; its split from the planner's "
                    "status: outputs_s (the model's outputs and the scene; model_outputs_s the outputs alone: the arm's joint and hand stiffness along the plan), publish_s (building and writing the plan's "
                    "messages), dds_and_intake_s (the rest: the request's delivery and intake, the "
                    "messages' delivery), in_planner_s (request taken -> plan published, less the solve: "
                    "intake, validation, report, outputs, publishing) and dds_s (the rest: delivery "
                    "both ways); client_decode_s = rclpy decoding of the seven messages in "
                    "Python; peak_mb is the requesting process", "peak_mb": peak_mb()}
