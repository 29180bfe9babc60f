"""The nodes' worker policies over real DDS (rclpy): nodes.workers.TakingWorker takes a
subscription's messages on its own thread and runs the newest (latest wins); AckPacer waits
for each window's acknowledgements, and for a dead reader only once."""
from __future__ import annotations

import threading
import time

import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

from sooc_ros.nodes.workers import TakingWorker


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


def test_own_subscriptions_are_the_nodes_and_its_executor_leaves_them_alone():
    """A subscription made by OwnSubscriptions is the node's (the graph lists it under the node)
    and the executor spinning that node never takes from it: every message waits for take(), in
    order, while a plain subscription of the same node on the same topic gets its callbacks."""
    from rclpy.executors import SingleThreadedExecutor
    from sooc_ros.nodes.workers import OwnSubscriptions, take, wait_on

    if not rclpy.ok():
        rclpy.init()
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    node, pub_node = Node("sooc_test_own"), Node("sooc_test_own_pub")
    own = OwnSubscriptions(node)
    sub = own.create_subscription(String, "/sooc_test_own", lambda m: None, qos)
    seen = []
    node.create_subscription(String, "/sooc_test_own", lambda m: seen.append(m.data), qos)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    pub = pub_node.create_publisher(String, "/sooc_test_own", qos)
    try:
        assert _until(lambda: pub.get_subscription_count() == 2)
        infos = pub_node.get_subscriptions_info_by_topic("/sooc_test_own")
        assert [i.node_name for i in infos] == ["sooc_test_own", "sooc_test_own"]
        for i in range(5):
            pub.publish(String(data=str(i)))
        assert _until(lambda: seen == ["0", "1", "2", "3", "4"]), seen  # the executor's own
        time.sleep(0.3)
        got = []
        while (m := take(sub)) is not None:
            got.append(m[0].data)
        assert got == ["0", "1", "2", "3", "4"]  # none taken by the executor
        wake = own.create_guard_condition(lambda: None)
        wake.trigger()
        t0 = time.monotonic()
        wait_on(node.context, [sub], [wake], 5.0)
        assert time.monotonic() - t0 < 1.0
    finally:
        ex.shutdown()
        own.destroy()
        node.destroy_node()
        pub_node.destroy_node()


def test_taking_worker_calls_idle_between_jobs_and_on_wake():
    """idle runs on the worker's thread when no job waits: again at once while it has work
    (True); wake() has it called again; a job submitted meanwhile still runs."""
    if not rclpy.ok():
        rclpy.init()
    qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
    io = Node("sooc_test_tw_idle")
    work, done, ran = [1, 2], [], []

    def idle():
        done.append((threading.current_thread().name, work.pop(0) if work else None))
        return bool(done[-1][1])
    worker = TakingWorker("sooc_test_tw_idle", ran.append, lambda _: None, io, String,
                          "/sooc_test_tw_idle", qos, lambda m: m.data, idle=idle)
    try:
        assert _until(lambda: len(done) >= 3)  # both items of work, then a call that found none
        assert [d[1] for d in done[:3]] == [1, 2, None]
        assert all(d[0] == "sooc_test_tw_idle" for d in done)
        work.append(3)
        worker.wake()
        assert _until(lambda: 3 in [d[1] for d in done])
        worker.submit("x")
        assert _until(lambda: ran == ["x"])
    finally:
        assert worker.close(2.0)
        io.destroy_node()


def test_realtime_priority_is_applied_to_the_calling_thread_or_refused_with_a_reason():
    """realtime_priority (the planner's replan_priority): SCHED_FIFO for the calling thread only,
    and back; where the system refuses it, the reason, and the thread keeps its scheduling."""
    import os

    from sooc_ros.nodes.realtime import realtime_priority

    other, release, seen = {}, threading.Event(), {}

    def bystander():
        other["tid"] = threading.get_native_id()
        release.wait(10.0)

    def probe():
        before = os.sched_getscheduler(0)
        why = realtime_priority(10)
        seen["fifo"] = (why, os.sched_getscheduler(0), os.sched_getparam(0).sched_priority, before,
                        os.sched_getscheduler(other["tid"]))
        seen["back"] = (realtime_priority(0), os.sched_getscheduler(0))
    b = threading.Thread(target=bystander)
    b.start()
    assert _until(lambda: "tid" in other)
    t = threading.Thread(target=probe)
    t.start()
    t.join(5.0)
    release.set()
    b.join(5.0)
    why, policy, prio, before, bystander_policy = seen["fifo"]
    if why is None:
        assert policy == os.SCHED_FIFO and prio == 10
        assert seen["back"] == (None, os.SCHED_OTHER)
    else:  # e.g. not root: said, nothing changed
        assert why and policy == before
    assert bystander_policy == os.SCHED_OTHER  # another thread of the process is not touched
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_realtime_while_running_is_real_time_only_inside_a_job():
    """RealtimeWhileRunning (the planner's re-plan worker): SCHED_FIFO from enter() to leave(),
    normal scheduling outside (a real-time thread that also spins between jobs is throttled by
    Linux for 50 ms a second), the priority read at each enter(); the first switch and a refusal
    are said once, and a refused priority is not asked for again."""
    import os

    from sooc_ros.nodes.realtime import RealtimeWhileRunning, realtime_priority

    said, seen, want = [], [], {"p": 10}
    rt = RealtimeWhileRunning(lambda: want["p"], lambda level, text: said.append((level, text)))

    def job():
        for _ in range(2):
            rt.enter()
            seen.append((os.sched_getscheduler(0), rt.current))
            rt.leave()
            seen.append((os.sched_getscheduler(0), rt.current))
        want["p"] = 0  # replan_priority set to 0: jobs run at normal scheduling too
        rt.enter()
        seen.append((os.sched_getscheduler(0), rt.current))
        rt.leave()
    probe = realtime_priority(10)  # may this process use SCHED_FIFO at all?
    realtime_priority(0)
    t = threading.Thread(target=job)
    t.start()
    t.join(5.0)
    other = os.sched_getscheduler(0)  # this thread was never switched
    assert other == os.SCHED_OTHER
    normal = (os.SCHED_OTHER, 0)
    if probe is None:
        assert seen == [(os.SCHED_FIFO, 10), normal, (os.SCHED_FIFO, 10), normal, normal]
        assert [lvl for lvl, _ in said] == ["info"] and "priority 10" in said[0][1]
    else:  # refused (no CAP_SYS_NICE): said once, never asked again, normal scheduling throughout
        assert seen == [normal] * 5
        assert [lvl for lvl, _ in said] == ["warning"] and "refused" in said[0][1]


_DEAD_READER = """
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String
rclpy.init()
n = rclpy.create_node("pacer_dead_reader")
n.create_subscription(String, "/pacer_test", lambda m: None, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
print("ready", flush=True)
while True:
    rclpy.spin_once(n, timeout_sec=0.1)
"""


def test_ack_pacer_waits_per_window_and_gives_a_dead_reader_up_once():
    """AckPacer (nodes.pacing): a live reliable reader acknowledges each window at once; a reader
    killed without leaving stays matched, and the pacer waits for it once (one timeout), not once
    per window, and counts every message from that window on as undelivered."""
    import signal
    import subprocess
    import sys

    from sooc_ros.nodes.pacing import AckPacer

    if not rclpy.ok():
        rclpy.init()
    node = Node("pacer_writer")
    pub = node.create_publisher(String, "/pacer_test", QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE))
    reader = subprocess.Popen([sys.executable, "-c", _DEAD_READER], stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout.readline().strip() == "ready"
        assert _until(lambda: pub.get_subscription_count() == 1, 30)
        time.sleep(0.5)  # both sides matched
        acks = AckPacer(timeout=0.5)
        t0 = time.monotonic()
        for _ in range(20):  # 4 windows
            pub.publish(String(data="x"))
            acks.published(pub)
        assert acks.undelivered == 0 and time.monotonic() - t0 < 0.5
        reader.send_signal(signal.SIGKILL)
        reader.wait()
        acks = AckPacer(timeout=0.5)
        t0 = time.monotonic()
        for _ in range(25):  # 5 windows, the first one waited for
            pub.publish(String(data="x"))
            acks.published(pub)
        took = time.monotonic() - t0
        assert pub.get_subscription_count() == 1, "the killed reader should still be matched (its lease)"
        assert acks.undelivered == 25
        assert 0.5 <= took < 1.5, took  # one timeout, not five
    finally:
        if reader.poll() is None:
            reader.kill()
        node.destroy_node()


def test_every_subscription_belongs_to_its_node_under_a_rename():
    """The subscriptions a worker takes from itself (the planner's initial_state and measured
    states, the simulator's re-plan replies) are the node's own (issue 43 item 1: they were on a
    hidden `_<name>_reader_<pid>` node): with `-r __node:=planner2` the namespace has exactly the
    two nodes, the graph lists those topics' subscriptions under them (what `ros2 node info` and
    `ros2 topic info -v` print), and a request on initial_state is still answered."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rosutil import Client, start_executable, stop
    from sensor_msgs.msg import JointState
    from sooc_ros.nodes import conversions as C
    from sooc_ros.nodes.planner import qos_latched, qos_reliable

    ns = "/rename"
    planner = start_executable("planner_node", ros_args=["-r", f"__ns:={ns}", "-r", "__node:=planner2",
                                                         "-p", "replan:=true"])
    sim = start_executable("plant_simulator_node", ros_args=["-r", f"__ns:={ns}", "-r", "__node:=sim2",
                                                             "-p", "closed_loop:=true"])
    c = Client("rename_client")
    try:
        def names():
            return sorted(n for n, s in c.node.get_node_names_and_namespaces() if s == ns)

        def subscribed(node):
            return {t for t, _ in c.node.get_subscriber_names_and_types_by_node(node, ns)}

        want = {"planner2": {f"{ns}/initial_state", f"{ns}/simulated/joint_states", f"{ns}/target"},
                "sim2": {f"{ns}/replanned_commands", f"{ns}/plan"}}
        assert c.wait_for(lambda: names() == ["planner2", "sim2"]
                          and all(w <= subscribed(n) for n, w in want.items()), 60), \
            (names(), {n: subscribed(n) for n in ("planner2", "sim2") if n in names()})
        for topic, node in ((f"{ns}/initial_state", "planner2"), (f"{ns}/replanned_commands", "sim2")):
            assert [(i.node_name, i.node_namespace) for i in c.node.get_subscriptions_info_by_topic(topic)] \
                == [(node, ns)], topic
        status = f"{ns}/plan_status"
        c.subscribe(DiagnosticStatus, status, qos_latched(10))
        pub = c.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
        assert c.wait_for(lambda: pub.get_subscription_count() >= 1, 30)
        msg = JointState(name=["shoulder", "elbow"], position=[0.3, 1.2])
        msg.header.stamp.sec = 7
        pub.publish(msg)
        assert c.wait_for(lambda: any(C.diagnostic_values(m).get("request_stamp") == "7.000000000"
                                      for m in c.messages(status)), 120)
    finally:
        c.close()
        stop(planner)
        stop(sim)
