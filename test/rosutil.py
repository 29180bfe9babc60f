"""Helpers for tests that talk to real nodes over DDS."""
from __future__ import annotations

import os
import subprocess
import threading
import time
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node


def installed_executable(name: str) -> Path:
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix("sooc_ros")) / "lib" / "sooc_ros" / name


def start_executable(name: str, params_file: Path | None = None, extra=(), ros_args=(), env=None):
    """Start an installed node as `ros2 run sooc_ros <name>` would (env: variables to add); returns
    the Popen."""
    cmd = [str(installed_executable(name))]
    rargs = list(ros_args)
    if params_file is not None:
        rargs += ["--params-file", str(params_file)]
    cmd += list(extra)
    if rargs:
        cmd += ["--ros-args"] + rargs
    env = dict(os.environ, **(env or {}), PYTHONUNBUFFERED="1")  # AMENT_PREFIX_PATH: conftest's or colcon's
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> str:
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.stdout.read() if proc.stdout else ""


class Client:
    """An rclpy test node spinning in a background thread; collects messages per topic."""

    def __init__(self, name: str = "sooc_test_client") -> None:
        # a context of its own, so a DDS participant of its own: a participant that stops
        # delivering then fails one test, not every DDS test after it
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = Node(name, context=self.context)
        self.inbox: dict[str, list] = {}
        self.subscriptions: dict[str, object] = {}
        self._lock = threading.Lock()
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._thread = threading.Thread(target=self.executor.spin, daemon=True)
        self._thread.start()

    def subscribe(self, msg_type, topic: str, qos):
        self.inbox.setdefault(topic, [])

        def cb(msg, topic=topic):
            with self._lock:
                self.inbox[topic].append(msg)

        sub = self.subscriptions[topic] = self.node.create_subscription(msg_type, topic, cb, qos)
        return sub

    def messages(self, topic: str) -> list:
        with self._lock:
            return list(self.inbox.get(topic, []))

    def wait_for(self, pred, timeout: float = 60.0, poll: float = 0.02) -> bool:
        end = time.time() + timeout
        while time.time() < end:
            if pred():
                return True
            time.sleep(poll)
        return pred()

    def wait_for_subscriber(self, pub, timeout: float = 30.0) -> bool:
        return self.wait_for(lambda: pub.get_subscription_count() > 0, timeout)

    def wait_for_publisher(self, sub, timeout: float = 30.0) -> bool:
        """Until our reader (a subscription, or the topic of one made by subscribe) has matched a
        writer. The graph (node.count_publishers) may list a writer before our reader has
        matched it, and a volatile writer's samples before that match are lost to us: a
        writer's match is not the reader's."""
        sub = self.subscriptions[sub] if isinstance(sub, str) else sub
        return self.wait_for(lambda: sub.get_publisher_count() > 0, timeout)

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=1.0)
        self._thread.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


def recorder_fails_cleanly(tmp_path: Path, output: str, ns: str, expect: str) -> None:
    """Start the recorder writing to `output`; its status must be an ERROR containing `expect`,
    the node must stay alive, and it must stop without a traceback."""
    import yaml
    from diagnostic_msgs.msg import DiagnosticStatus
    from sooc_ros.nodes.planner import qos_latched

    params = tmp_path / "r.yaml"
    params.write_text(yaml.safe_dump({"/**/sooc_recorder": {"ros__parameters": {"output": output}}}))
    client = Client(f"{ns.strip('/')}_client")
    topic = f"{ns}/recorder/status"
    client.subscribe(DiagnosticStatus, topic, qos_latched(10))
    proc = start_executable("recorder_node", params, ros_args=["-r", f"__ns:={ns}"])
    try:
        assert client.wait_for(lambda: bool(client.messages(topic)), 30)
        st = client.messages(topic)[-1]
        assert st.level == DiagnosticStatus.ERROR and expect in st.message, st.message
        time.sleep(0.5)
        assert proc.poll() is None  # still alive
    finally:
        client.close()
        out = stop(proc)
    assert "Traceback" not in out
