"""The nodes' worker policies over real DDS (rclpy): nodes.common.TakingWorker takes a
subscription's messages on its own thread and runs the newest (latest wins)."""
from __future__ import annotations

import threading
import time

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from sooc_ros.nodes.common import TakingWorker


def _until(pred, timeout=10.0):
    end = time.time() + timeout
    while time.time() < end and not pred():
        time.sleep(0.005)
    return pred()


def test_taking_worker_runs_the_newest_message_and_submitted_jobs():
    if not rclpy.ok():
        rclpy.init()
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pub_node, io = Node("sooc_test_tw_pub"), Node("sooc_test_tw_io")
    gate, ran, dropped = threading.Event(), [], []

    def run(job):
        ran.append(job)
        if job == "a":
            gate.wait(10.0)
    worker = TakingWorker("sooc_test_tw", run, dropped.append, io, String, "/sooc_test_tw", qos,
                          lambda m: None if m.data == "skip" else m.data)
    pub = pub_node.create_publisher(String, "/sooc_test_tw", qos)
    try:
        assert _until(lambda: pub.get_subscription_count() == 1)
        pub.publish(String(data="a"))
        assert _until(lambda: ran == ["a"])  # running, held at the gate
        for d in ("b", "skip", "c"):  # they wait in the subscription meanwhile
            pub.publish(String(data=d))
        assert pub.wait_for_all_acked(Duration(seconds=10))  # stored in the worker's reader
        gate.set()
        assert _until(lambda: ran == ["a", "c"]), ran  # the newest job; "skip" is no job
        assert dropped == ["b"]
        worker.submit("x")  # a job from another thread wakes the waiting worker
        assert _until(lambda: ran == ["a", "c", "x"]), ran
    finally:
        assert worker.close(2.0)
        pub_node.destroy_node()
        io.destroy_node()
