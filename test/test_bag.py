"""Recording, repair, replay and analysis: checked with independent readers (rosbags, mcap_ros2)."""
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
from procutil import sooc_exe, tool
import pytest
import yaml
from builtin_interfaces.msg import Time
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rclpy.serialization import deserialize_message, serialize_message
from rosutil import Client, recorder_fails_cleanly, start_executable
from sensor_msgs.msg import JointState

from sooc_ros.bag.qos import offered_qos_yaml
from sooc_ros.bag.repair import repair
from sooc_ros.bag.writer import BagWriter
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.planner import qos_latched, qos_reliable


def sample_messages():
    """One message of every type the package records, with distinctive values."""
    js = JointState(name=["shoulder", "elbow"], position=[0.1, 2.5], velocity=[0.3, -0.4])
    js.header.stamp = Time(sec=11, nanosec=22)
    cov = C.covariance_series(np.arange(2 * 16, dtype=float).reshape(2, 4, 4) * 0.5, (11, 22))
    pt = PointStamped()
    pt.header.stamp, pt.header.frame_id = Time(sec=3, nanosec=4), "shoulder"
    pt.point.x, pt.point.y = 0.01, 0.4
    traj = C.trajectory(["a", "b"], np.array([0.0, 0.1]), np.array([[1.0, 2.0], [3.0, 4.0]]), (5, 6),
                        velocities=np.array([[0.5, 0.6], [0.7, 0.8]]), frame_id="trial_3")
    st = C.diagnostic("sooc_planner: plan", "WARN", "superseded", {"request_stamp": "5.000000006", "x": 1.5})
    arr = DiagnosticArray(status=[st])
    arr.header.stamp = Time(sec=9, nanosec=1)
    from sooc_ros.models.tasks import load_arm
    from sooc_ros.nodes.markers import plan_markers
    from sooc_ros.models.arm6 import plan_scene

    mean = np.tile([0.06, 2.53, 0.0, 0.0], (3, 1))
    markers = plan_markers(plan_scene(load_arm("arm6.yaml"), mean, np.tile(np.eye(4) * 1e-4, (3, 1, 1)),
                                      [0.0, 0.4]), (7, 8))
    return {"/initial_state": js, "/predicted_covariance": cov, "/target": pt,
            "/muscle_commands": traj, "/plan_status": st, "/diagnostics": arr, "/plan_markers": markers}


def _type(msg) -> str:
    return f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"


def _qos():
    return offered_qos_yaml([qos_latched(1)])


@pytest.fixture
def bag_with_every_type(tmp_path):
    path = tmp_path / "all.mcap"
    w = BagWriter(path)
    msgs = sample_messages()
    for i, (topic, msg) in enumerate(msgs.items()):
        w.add_topic(topic, _type(msg), _qos())
        w.write_message(topic, msg, 1_000_000_000 + i)
    w.close()
    return path, msgs


def _equal(ours, theirs, path=""):
    """Field-by-field comparison of an rclpy message with a decoded one (rosbags / mcap_ros2)."""
    if hasattr(ours, "get_fields_and_field_types"):
        for f in ours.get_fields_and_field_types():
            _equal(getattr(ours, f), getattr(theirs, f), f"{path}.{f}")
    elif isinstance(ours, (list, tuple)) or hasattr(ours, "tolist"):
        ours = list(ours)
        theirs = list(theirs)
        assert len(ours) == len(theirs), path
        for i, (a, b) in enumerate(zip(ours, theirs)):
            _equal(a, b, f"{path}[{i}]")
    elif isinstance(ours, bytes):
        assert bytes(ours) == bytes(theirs) if not isinstance(theirs, int) else ours[0] == theirs, path
    else:
        assert ours == theirs, f"{path}: {ours!r} != {theirs!r}"


def test_trimmed_serialization_is_the_same_message():
    from sooc_ros.bag.cdr import serialize

    for msg in sample_messages().values():
        data = serialize(msg)
        assert len(data) <= len(serialize_message(msg))
        assert deserialize_message(data, type(msg)) == msg
        with pytest.raises(ValueError, match="truncated"):
            from sooc_ros.bag.cdr import cdr_length

            cdr_length(data[:-4], _type(msg))


def test_every_type_round_trips_with_rosbags(bag_with_every_type):
    from rosbags.highlevel import AnyReader

    path, msgs = bag_with_every_type
    with AnyReader([path]) as reader:
        seen = {}
        for conn, _, raw in reader.messages(connections=reader.connections):
            seen[conn.topic] = reader.deserialize(raw, conn.msgtype)
    assert set(seen) == set(msgs)
    for topic, msg in msgs.items():
        _equal(msg, seen[topic], topic)


def test_every_type_round_trips_with_mcap_ros2(bag_with_every_type):
    from mcap_ros2.reader import read_ros2_messages

    path, msgs = bag_with_every_type
    seen = {m.channel.topic: m for m in read_ros2_messages(str(path))}
    assert set(seen) == set(msgs)
    for topic, msg in msgs.items():
        _equal(msg, seen[topic].ros_msg, topic)
        assert seen[topic].channel.message_encoding == "cdr"
        assert seen[topic].schema.encoding == "ros2msg"
        q = yaml.safe_load(seen[topic].channel.metadata["offered_qos_profiles"])
        assert q[0]["durability"] == "transient_local" and q[0]["reliability"] == "reliable"


def test_file_layout_is_rosbag2s(bag_with_every_type):
    from mcap.reader import make_reader

    path, msgs = bag_with_every_type
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    assert summary.statistics.message_count == len(msgs)
    assert summary.chunk_indexes and all(c.compression == "zstd" for c in summary.chunk_indexes)
    assert all(c.message_index_offsets for c in summary.chunk_indexes)
    schema = next(s for s in summary.schemas.values() if s.name == "trajectory_msgs/msg/JointTrajectory")
    text = schema.data.decode()
    assert "=" * 80 + "\nMSG: trajectory_msgs/JointTrajectoryPoint\n" in text
    assert "MSG: std_msgs/Header" in text and "MSG: builtin_interfaces/Duration" in text


def test_recorder_node_records_everything_and_closes_on_sigterm(tmp_path):
    bag = tmp_path / "rec"  # a rosbag2 folder, as `ros2 bag record -o rec`
    params = tmp_path / "r.yaml"
    params.write_text(yaml.safe_dump({"/**/sooc_recorder": {"ros__parameters": {
        "output": str(bag), "topics": ["initial_state", "plan_status"]}}}))
    client = Client("rec_test")
    pub = client.node.create_publisher(JointState, "/recns/initial_state", qos_reliable(1000))
    pub_st = client.node.create_publisher(DiagnosticStatus, "/recns/plan_status", qos_latched(10))
    pub_st.publish(C.diagnostic("x", "OK", "latched before the recorder started", {}))
    proc = start_executable("recorder_node", params, ros_args=["-r", "__ns:=/recns"])
    t_start = time.time_ns()
    try:
        assert client.wait_for(lambda: pub.get_subscription_count() >= 1, 30)
        n = 2000
        for i in range(n):
            m = JointState(name=["shoulder"], position=[float(i)])
            m.header.stamp = Time(sec=100 + i, nanosec=7)
            pub.publish(m)
            if i % 200 == 0:
                time.sleep(0.01)
        time.sleep(1.5)
    finally:
        proc.send_signal(signal.SIGTERM)
        out = proc.communicate(timeout=10)[0]
        client.close()
    assert proc.returncode == 0 and "Traceback" not in out, out
    assert sorted(p.name for p in bag.iterdir()) == ["metadata.yaml", "rec_0.mcap"]
    from rosbags.rosbag2 import Reader

    with Reader(bag) as rb:  # rosbags' rosbag2 reader: metadata.yaml's counts and QoS
        counts = {c.topic: c.msgcount for c in rb.connections}
        qos = {c.topic: c.ext.offered_qos_profiles for c in rb.connections}
        assert rb.message_count == sum(counts.values()) == sum(1 for _ in rb.messages())
    assert counts["/recns/initial_state"] == 2000
    # one entry per publisher, from the graph (which carries no history depth, as rosbag2 records it)
    assert [(q.durability.name, q.reliability.name) for q in qos["/recns/plan_status"]] == [("TRANSIENT_LOCAL", "RELIABLE")]
    assert [q.durability.name for q in qos["/recns/initial_state"]] == ["VOLATILE"]
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        got = {}
        for conn, t, raw in reader.messages(connections=reader.connections):
            got.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    positions = [m.position[0] for m in got["/recns/initial_state"]]
    assert positions == [float(i) for i in range(n)]  # nothing lost, in order
    assert got["/recns/plan_status"][0].message == "latched before the recorder started"
    from mcap.reader import make_reader

    with open(bag / "rec_0.mcap", "rb") as f:
        msgs = list(make_reader(f).iter_messages(topics=["/recns/initial_state"]))
    # as rosbag2: publish_time = the sender's timestamp (not the header stamp), at most log_time
    for _, _, m in msgs:
        assert t_start <= m.publish_time <= m.log_time < m.publish_time + 5 * 10**9, (m.publish_time, m.log_time)


def test_sigkill_then_repair_recovers_completed_chunks(tmp_path):
    bag = tmp_path / "killed"
    params = tmp_path / "r.yaml"
    params.write_text(yaml.safe_dump({"/**/sooc_recorder": {"ros__parameters": {
        "output": str(bag), "topics": ["initial_state"], "chunk_size": 4096, "flush_interval": 0.2,
        "status_period": 0.05}}}))
    client = Client("kill_test")
    status = "/killns/recorder/status"
    client.subscribe(DiagnosticStatus, status, qos_latched(10))
    pub = client.node.create_publisher(JointState, "/killns/initial_state", qos_reliable(1000))
    proc = start_executable("recorder_node", params, ros_args=["-r", "__ns:=/killns"])
    n = 1500

    def count():
        return max((int(C.diagnostic_values(m)["messages"]) for m in client.messages(status)),
                   default=0)

    try:
        assert client.wait_for(lambda: pub.get_subscription_count() >= 1, 30)
        for i in range(n):
            pub.publish(JointState(name=["q"], position=[float(i)]))
            if i % 100 == 0:
                time.sleep(0.01)
        # the recorder's own count, not the send time, says when all n are written: a sample DDS
        # lost is repaired at the next heartbeat (3 s), and reliable delivery holds the rest until then
        assert client.wait_for(lambda: count() >= n, 20), count()
        time.sleep(0.2 + 0.3)  # flush_interval, and scheduling: every message is in a completed chunk
        for i in range(n, n + 30):  # these may still sit in the open chunk
            pub.publish(JointState(name=["q"], position=[float(i)]))
        time.sleep(0.05)
    finally:
        proc.kill()
        proc.wait()
        client.close()
    # the killed folder's metadata.yaml says what its last flush put on disk
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["relative_file_paths"] == ["killed_0.mcap"]
    assert n <= meta["message_count"] <= n + 30, meta["message_count"]
    fixed = tmp_path / "fixed"  # repaired into a rosbag2 folder
    res = repair(bag, fixed)
    assert res["truncated"]
    from rosbags.highlevel import AnyReader

    with AnyReader([fixed]) as reader:
        pos = [reader.deserialize(raw, c.msgtype).position[0]
               for c, _, raw in reader.messages(connections=reader.connections)]
    assert pos[:n] == [float(i) for i in range(n)]
    assert res["messages"] == len(pos) >= meta["message_count"]
    fixed_meta = yaml.safe_load((fixed / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert fixed_meta["message_count"] == len(pos) and fixed_meta["relative_file_paths"] == ["fixed_0.mcap"]
    # the CLI does the same
    r = subprocess.run([sooc_exe(), "bag", "repair", str(bag),
                        str(tmp_path / "fixed2.mcap")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and '"messages"' in r.stdout


def test_a_bag_folder_is_rosbag2s_layout_and_every_reader_opens_it(tmp_path, bag_with_every_type):
    """An output without .mcap is a rosbag2 folder (NAME/NAME_0.mcap, metadata.yaml version 9):
    its metadata counts what is on disk after each flush, rosbags' rosbag2 reader (which reads
    metadata.yaml) opens it, our readers take the folder and the bare file alike, a previous bag
    there is replaced and a folder with other files is refused."""
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from rosbags.rosbag2 import Reader
    from std_msgs.msg import String
    from sooc_ros.bag.errors import BagError, bag_file
    from sooc_ros.bag.info import info

    folder = tmp_path / "run"
    w = BagWriter(folder)
    q = offered_qos_yaml([QoSProfile(depth=7, durability=DurabilityPolicy.TRANSIENT_LOCAL)])
    w.add_topic("/a/initial_state", "sensor_msgs/msg/JointState", q)
    w.add_topic("/b", "std_msgs/msg/String", offered_qos_yaml([QoSProfile(depth=3)]))
    meta = lambda: yaml.safe_load((folder / "metadata.yaml").read_text())["rosbag2_bagfile_information"]  # noqa: E731
    assert meta()["message_count"] == 0  # written at once: a killed recorder leaves one
    for i in range(100):
        w.write_message("/a/initial_state", JointState(name=["x"], position=[float(i)]), 10**9 + i * 1000)
    assert meta()["message_count"] == 0
    w.flush()
    assert meta()["message_count"] == 100 and meta()["duration"] == {"nanoseconds": 99_000}
    for i in range(5):
        w.write_message("/b", String(data=str(i)), 2 * 10**9 + i)
    w.close()
    assert sorted(p.name for p in folder.iterdir()) == ["metadata.yaml", "run_0.mcap"]
    m = meta()
    assert (m["version"], m["storage_identifier"], m["ros_distro"], m["message_count"]) == (9, "mcap", "jazzy", 105)
    assert m["starting_time"] == {"nanoseconds_since_epoch": 10**9} and m["duration"] == {"nanoseconds": 10**9 + 4}
    assert m["files"] == [{"path": "run_0.mcap", "starting_time": {"nanoseconds_since_epoch": 10**9},
                           "duration": {"nanoseconds": 10**9 + 4}, "message_count": 105}]
    with Reader(folder) as rb:
        got = {c.topic: (c.msgtype, c.msgcount, [p.depth for p in c.ext.offered_qos_profiles]) for c in rb.connections}
        assert got == {"/a/initial_state": ("sensor_msgs/msg/JointState", 100, [7]), "/b": ("std_msgs/msg/String", 5, [3])}
        assert sum(1 for _ in rb.messages()) == 105
    assert bag_file(folder) == folder / "run_0.mcap"
    text = info(folder)
    assert "messages: 105" in text and "/b  std_msgs/msg/String  5 msgs" in text
    path, msgs = bag_with_every_type  # a bare .mcap is still read as before
    assert bag_file(path) == path and f"messages: {len(msgs)}" in info(path)
    r = subprocess.run([sooc_exe(), "bag", "info", str(folder)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "messages: 105" in r.stdout, r.stderr
    BagWriter(folder).close()  # a previous bag is replaced
    assert meta()["message_count"] == 0 and sorted(p.name for p in folder.iterdir()) == ["metadata.yaml", "run_0.mcap"]
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="notes.txt"):
        BagWriter(folder)
    assert (folder / "notes.txt").read_text() == "mine"
    split = tmp_path / "split"
    split.mkdir()
    for k in (0, 1):
        (split / f"split_{k}.mcap").write_bytes((folder / "run_0.mcap").read_bytes())
    with pytest.raises(BagError, match="2 storage files"):
        bag_file(split)
    r = subprocess.run([sooc_exe(), "bag", "info", str(split)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_recorder_unwritable_path_is_a_clear_error_node_alive(tmp_path):
    recorder_fails_cleanly(tmp_path, "/proc/nonexistent/dir/x.mcap", "/badrec", "cannot open")


def _timed_bag(path, n=6, gap_ns=200_000_000):
    w = BagWriter(path)
    w.add_topic("/replay_ns/initial_state", "sensor_msgs/msg/JointState", offered_qos_yaml([qos_reliable(10)]))
    w.add_topic("/replay_ns/plan_status", "diagnostic_msgs/msg/DiagnosticStatus", offered_qos_yaml([qos_latched(10)]))
    w.write_message("/replay_ns/plan_status", C.diagnostic("x", "OK", "latched", {}), 10**9)
    for i in range(n):
        m = JointState(name=["q"], position=[float(i)])
        w.write_message("/replay_ns/initial_state", m, 10**9 + (i + 1) * gap_ns)
    w.close()


def test_replay_timing_and_qos(tmp_path):
    """rate 2: the recorded 200 ms gaps replayed as 100 ms, in order. Between windows of
    PACE_WINDOW messages the replay waits for every reliable reader's acknowledgement, which
    Fast DDS sometimes sends only with a periodic heartbeat (3 s): the gap across a window
    boundary is not early, and at most one such repair late; the gaps inside a window are the
    replay's own timing."""
    from sooc_ros.nodes.replay import PACE_WINDOW

    bag = tmp_path / "timed.mcap"
    _timed_bag(bag)
    client = Client("replay_test")
    arrivals = []
    client.node.create_subscription(JointState, "/replay_ns/initial_state",
                                    lambda m: arrivals.append((time.monotonic(), m.position[0])), qos_reliable(10))
    proc = subprocess.Popen([sooc_exe(), "replay", str(bag), "--rate", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out = proc.communicate(timeout=60)[0]
        assert proc.returncode == 0, out
        assert [p for _, p in arrivals] == [float(i) for i in range(6)]
        gaps = np.diff([t for t, _ in arrivals])
        boundary = np.arange(1, 6) % PACE_WINDOW == 0  # gap i: message i -> i + 1
        np.testing.assert_allclose(gaps[~boundary], 0.1, atol=0.04)  # 200 ms recorded, rate 2
        assert np.all(gaps[boundary] > 0.06) and np.all(gaps[boundary] < 3.5), gaps
    finally:
        client.close()


def test_replay_keeps_transient_local(tmp_path):
    bag = tmp_path / "timed.mcap"
    _timed_bag(bag, n=1)
    proc = subprocess.Popen([sooc_exe(), "replay", str(bag), "--loop",
                             "--topics", "/replay_ns/plan_status"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    client = Client("late_replay")
    try:
        time.sleep(2.0)  # join after it was published
        client.subscribe(DiagnosticStatus, "/replay_ns/plan_status", qos_latched(10))
        assert client.wait_for(lambda: bool(client.messages("/replay_ns/plan_status")), 10)
        assert client.messages("/replay_ns/plan_status")[0].message == "latched"
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=10)
        client.close()


def test_replay_start_paused_waits_for_resume(tmp_path):
    from std_srvs.srv import Trigger

    bag = tmp_path / "timed.mcap"
    _timed_bag(bag, n=3, gap_ns=50_000_000)
    client = Client("paused_test")
    got = []
    client.node.create_subscription(JointState, "/replay_ns/initial_state", got.append, qos_reliable(10))
    proc = subprocess.Popen([sooc_exe(), "replay", str(bag), "--start-paused"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, text=True)
    try:
        cli = client.node.create_client(Trigger, "/sooc_replay/resume")
        assert cli.wait_for_service(timeout_sec=30)
        time.sleep(1.5)
        assert got == []  # paused: nothing published yet
        fut = cli.call_async(Trigger.Request())
        assert client.wait_for(fut.done, 10) and fut.result().success
        assert client.wait_for(lambda: len(got) == 3, 10)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        client.close()


def test_trajectory_cdr_is_the_trajectory_message_rclpy_reads():
    """The numpy-written JointTrajectory bytes the planner and simulator publish: rclpy decodes them
    to the message C.trajectory builds (names, stamps, every value, times to the nanosecond), and
    they equal the generic encoder's (zero padding) for every alignment of names, frame and sizes."""
    from rclpy.serialization import deserialize_message
    from trajectory_msgs.msg import JointTrajectory

    from sooc_ros.bag.cdr import encode
    from sooc_ros.nodes.conversions import trajectory, trajectory_arrays, trajectory_cdr

    rng = np.random.default_rng(5)
    for _ in range(200):
        K, J = int(rng.integers(0, 70)), int(rng.integers(0, 8))
        names = ["abcdefg"[:int(rng.integers(0, 8))] for _ in range(J)]
        t = np.sort(rng.uniform(0, 5, K))
        pos = rng.normal(size=(K, J))
        vel = rng.normal(size=(K, J)) if rng.random() < 0.5 else None
        frame = "x" * int(rng.integers(0, 9))
        stamp = (int(rng.integers(0, 2 ** 31)), int(rng.integers(0, 10 ** 9)))
        data = trajectory_cdr(names, t, pos, stamp, velocities=vel, frame_id=frame)
        got, want = deserialize_message(data, JointTrajectory), trajectory(names, t, pos, stamp, vel, frame)
        assert got == want
        tt, p2, v2 = trajectory_arrays(got)
        assert np.array_equal(p2.reshape(K, J), pos) and (vel is None or K == 0 or np.array_equal(v2, vel))
        ns = [int(round(x * 1e9)) for x in t]
        assert data == encode("trajectory_msgs/msg/JointTrajectory", {
            "header": {"stamp": {"sec": stamp[0], "nanosec": stamp[1]}, "frame_id": frame}, "joint_names": names,
            "points": [{"positions": pos[k], "velocities": [] if vel is None else vel[k],
                        "time_from_start": {"sec": ns[k] // 10 ** 9, "nanosec": ns[k] % 10 ** 9}}
                       for k in range(K)]})
    with pytest.raises(ValueError, match="times for"):
        trajectory_cdr(["a"], np.zeros(3), np.zeros((2, 1)), (0, 0))


def test_repair_refuses_an_output_that_is_the_input(tmp_path, bag_with_every_type):
    """Same path, ./.. spellings, a symlink and a hard link (same device and inode) are refused
    with exit 2 and the input is untouched (before: a hard link made the input 298 bytes, exit 0)."""
    import os

    src, _ = bag_with_every_type
    before = src.read_bytes()
    os.link(src, tmp_path / "hard.mcap")
    (tmp_path / "soft.mcap").symlink_to(src)
    sooc = sooc_exe()
    for out in (src, tmp_path / "." / src.name, tmp_path / "hard.mcap", tmp_path / "soft.mcap"):
        r = subprocess.run([sooc, "bag", "repair", str(src), str(out)], capture_output=True, text=True,
                           timeout=60)
        assert r.returncode == 2 and "is the input file itself" in r.stderr, (out, r.stdout, r.stderr)
        assert "Traceback" not in r.stderr
        assert src.read_bytes() == before


def _plan_bag(path, plans, extra=()):
    """A bag with plans [(namespace, stamp, n_trials)] as the planner and simulator publish them;
    extra: (topic, type, raw CDR bytes) written as they are."""
    from sooc_ros.nodes.conversions import covariance_series, diagnostic, trajectory

    w = BagWriter(path)
    types = {"muscle_commands": "trajectory_msgs/msg/JointTrajectory",
             "predicted_mean": "trajectory_msgs/msg/JointTrajectory",
             "predicted_covariance": "std_msgs/msg/Float64MultiArray",
             "plan_status": "diagnostic_msgs/msg/DiagnosticStatus",
             "simulated/summary": "diagnostic_msgs/msg/DiagnosticStatus",
             "simulated/trial": "trajectory_msgs/msg/JointTrajectory"}
    t_ns = [10**9]

    def put(topic, msg=None, type_name=None, raw=None):
        if not w.has_topic(topic):
            w.add_topic(topic, type_name, _qos())
        t_ns[0] += 1000
        w.write(topic, raw, t_ns[0]) if raw is not None else w.write_message(topic, msg, t_ns[0])

    N, t = 4, np.linspace(0, 0.6, 5)
    rng = np.random.default_rng(0)
    for ns, stamp, n_trials in plans:
        mean = np.tile([0.06, 2.53, 0.0, 0.0], (N + 1, 1))
        cov = np.tile(np.eye(4) * 1e-4, (N + 1, 1, 1))
        put(f"{ns}/muscle_commands", trajectory(list(arm6_muscles()), t, np.full((N + 1, 6), 0.1), stamp),
            types["muscle_commands"])
        put(f"{ns}/predicted_mean", trajectory(["shoulder", "elbow"], t, mean[:, :2], stamp,
                                                velocities=mean[:, 2:]), types["predicted_mean"])
        put(f"{ns}/predicted_covariance", covariance_series(cov, stamp), types["predicted_covariance"])
        put(f"{ns}/plan_status", diagnostic("p", "OK", "solved", {"request_stamp": C.stamp_str(stamp),
                                                                  "solve_time_s": 0.05}), types["plan_status"])
        for i in range(n_trials):
            path = mean + rng.normal(0, 1e-2, mean.shape)
            put(f"{ns}/simulated/trial", trajectory(["shoulder", "elbow"], t, path[:, :2], stamp,
                                                     velocities=path[:, 2:], frame_id=f"trial_{i}"),
                types["simulated/trial"])
        if n_trials:
            put(f"{ns}/simulated/summary", diagnostic("s", "OK", f"{n_trials} trials",
                                                      {"plan_stamp": C.stamp_str(stamp), "trials": n_trials}),
                types["simulated/summary"])
    for topic, type_name, raw in extra:
        put(topic, type_name=type_name, raw=raw)
    w.close()


def arm6_muscles():
    from sooc_ros.models import arm6

    return arm6.MUSCLES


def test_analyze_keys_plans_by_namespace_and_stamp_and_skips_what_it_cannot_read(tmp_path):
    """Two arms sharing stamps stay two plans; a re-used stamp is two plans and a warning; a
    status with non-UTF-8 text and a trial whose frame_id is not trial_<i> are left out and
    listed (before: one plan lost, or exit 2 with no report at all)."""
    import json

    from rclpy.serialization import serialize_message

    st = C.diagnostic("p", "ERROR", "MARKERMARKER", {"request_stamp": "9.000000000"})
    raw = serialize_message(st).replace(b"MARKERMARKER", b"\xff\xfe\xfd" * 4)
    odd = C.trajectory(["shoulder", "elbow"], np.array([0.0, 0.1]), np.zeros((2, 2)), (1, 0), frame_id="camera")
    bag = tmp_path / "mixed.mcap"
    _plan_bag(bag, [("/arm1", (1, 0), 5), ("/arm2", (1, 0), 6), ("/arm1", (2, 0), 3), ("/arm1", (2, 0), 4)],
              extra=[("/arm1/plan_status", "diagnostic_msgs/msg/DiagnosticStatus", raw),
                     ("/arm1/simulated/trial", "trajectory_msgs/msg/JointTrajectory", serialize_message(odd))])
    out = tmp_path / "rep"
    r = subprocess.run([sooc_exe(), "analyze", str(bag), "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    report = json.loads((out / "report.json").read_text())
    got = {(p["namespace"], p["plan"]): p["trials"] for p in report["plans"]}
    assert got == {("/arm1", "arm1:1.000000000"): 5, ("/arm2", "arm2:1.000000000"): 6,
                   ("/arm1", "arm1:2.000000000"): 3, ("/arm1", "arm1:2.000000000#2"): 4}, got
    assert report["reused_stamps"] == [{"namespace": "/arm1", "stamp": "2.000000000", "plans": 2}]
    assert "re-used" not in r.stdout and "stamp 2.000000000 in /arm1 is used by 2 plans" in r.stderr
    assert report["skipped_messages"] == 2
    reasons = " ".join(s["reason"] for s in report["skipped"])
    assert "UnicodeDecodeError" in reasons and "not trial_<i>" in reasons, reasons
    assert all(Path(p["figure"]).is_file() for p in report["plans"])
    assert len({p["figure"] for p in report["plans"]}) == 4


def test_analyze_reads_the_typed_plan_as_it_reads_the_three_topics(tmp_path):
    """A bag with only the typed plan (sooc_interfaces/msg/Plan) and the trials gives the numbers
    a bag with the three plan topics and a status gives for the same plan and trials; a bag with
    both reads each stamp once, from the typed plan."""
    from sooc_ros.analysis.bagdata import read_bag_contents
    from sooc_ros.analysis.report import Analysed, plan_metrics
    from sooc_ros.core import Solver, monte_carlo
    from sooc_ros.models.tasks import load_task
    from sooc_ros.nodes.conversions import covariance_series, diagnostic, plan_message, trajectory

    spec = load_task("arm_reaching.yaml", {"N": 20})
    plan = Solver(spec.problem).solve()
    paths = monte_carlo(spec.problem.system, plan, samples=40, seed=3).paths
    stamp = (7, 5)
    u = np.vstack([plan.u, plan.u[-1:]])
    status = {"request_stamp": C.stamp_str(stamp), "solve_time_s": plan.solve_time, "cost": plan.cost,
              "iterations": plan.iterations}
    three = [("/muscle_commands", "trajectory_msgs/msg/JointTrajectory", trajectory(plan.control_names, plan.t, u, stamp)),
             ("/predicted_mean", "trajectory_msgs/msg/JointTrajectory",
              trajectory(["shoulder", "elbow"], plan.t, plan.mean[:, :2], stamp, plan.mean[:, 2:])),
             ("/predicted_covariance", "std_msgs/msg/Float64MultiArray", covariance_series(plan.cov, stamp)),
             ("/plan_status", "diagnostic_msgs/msg/DiagnosticStatus", diagnostic("p", "OK", "solved", status))]
    typed = [("/plan", "sooc_interfaces/msg/Plan", plan_message(plan, stamp, "arm6", "shoulder", {}))]
    trials = [("/simulated/trial", "trajectory_msgs/msg/JointTrajectory",
               trajectory(["shoulder", "elbow"], plan.t, x[:, :2], stamp, x[:, 2:], frame_id=f"trial_{i}"))
              for i, x in enumerate(paths)]

    def bag(name, messages):
        w = BagWriter(tmp_path / name)
        for i, (topic, type_name, msg) in enumerate(messages):
            if not w.has_topic(topic):
                w.add_topic(topic, type_name, _qos())
            w.write_message(topic, msg, 10 ** 9 + i)
        w.close()
        return read_bag_contents(tmp_path / name)

    a = Analysed()
    from_topics, from_typed, from_both = bag("three.mcap", three + trials), bag("typed.mcap", typed + trials), \
        bag("both.mcap", three + typed + trials)
    assert [p.source for p in from_topics.plans] == ["topics"] and [p.source for p in from_typed.plans] == ["plan"]
    assert [p.source for p in from_both.plans] == ["plan"] and not from_both.reused_stamps
    want, got = plan_metrics(a, from_topics.plans[0], 0.01), plan_metrics(a, from_typed.plans[0], 0.01)
    assert got["trials"] == 40 and set(got) == set(want)
    for k, v in want.items():
        if isinstance(v, str):
            assert got[k] == v, k
        else:  # the trajectories' time_from_start is rounded to 1 ns, the typed plan's t is not
            np.testing.assert_allclose(got[k], v, rtol=1e-7, atol=1e-12, err_msg=k)
    np.testing.assert_array_equal(from_typed.plans[0].cov, plan.cov)
    np.testing.assert_array_equal(from_typed.plans[0].u, plan.u)


def test_analyze_writes_the_report_before_figures_and_can_skip_them(tmp_path):
    import json

    bag = tmp_path / "many.mcap"
    _plan_bag(bag, [("", (100 + i, 0), 0) for i in range(300)])
    out = tmp_path / "nofig"
    r = subprocess.run([sooc_exe(), "analyze", str(bag), "--out", str(out),
                        "--no-figures"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    report = json.loads((out / "report.json").read_text())
    assert len(report["plans"]) == 300 and not list(out.glob("*.png"))
    out2 = tmp_path / "two"
    r = subprocess.run([sooc_exe(), "analyze", str(bag), "--out", str(out2),
                        "--max-figures", "2"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert len(list(out2.glob("*.png"))) == 2 and "figures" in r.stderr  # the progress bar
    from sooc_ros.analysis import report as R

    seen = []
    real = R.plan_figure
    R.plan_figure = lambda *a: (seen.append((tmp_path / "three" / "report.json").is_file()), real(*a))[1]
    try:
        R.analyze(bag, tmp_path / "three", max_figures=1)
    finally:
        R.plan_figure = real
    assert seen == [True]  # report.json was there before the first figure


def _small_bag(path):
    w = BagWriter(path, chunk_size=2048)
    w.add_topic("/fz/initial_state", "sensor_msgs/msg/JointState", offered_qos_yaml([qos_reliable(10)]))
    for i in range(300):
        w.write_message("/fz/initial_state", JointState(name=["q"], position=[float(i)]), 10**9 + i * 10**6)
    w.close()
    return path.read_bytes()


@pytest.mark.parametrize("kind", ["empty", "truncated", "random", "bit-flipped", "text", "missing"])
def test_offline_tools_on_a_bad_file_exit_2_with_one_line(tmp_path, kind):
    """sooc bag info / analyze / replay / bag repair on a bad file: exit 2, one line naming the
    file and the problem, no traceback, no output written (before: tracebacks such as
    RecordLengthLimitExceeded, InvalidMagic, EndOfFile)."""
    data = _small_bag(tmp_path / "good.mcap")
    bad = tmp_path / f"{kind}.mcap"
    if kind == "empty":
        bad.write_bytes(b"")
    elif kind == "truncated":
        bad.write_bytes(data[:len(data) // 2])
    elif kind == "random":
        bad.write_bytes(np.random.default_rng(0).bytes(4000))
    elif kind == "bit-flipped":  # inside the first chunk's compressed records
        b = bytearray(data)
        for k in range(200, 260):
            b[k] ^= 0x5A
        bad.write_bytes(bytes(b))
    elif kind == "text":
        bad.write_text("not a bag\n" * 50)
    sooc = sooc_exe()
    for args in (["bag", "info", str(bad)], ["analyze", str(bad), "--out", str(tmp_path / "rep")],
                 ["replay", str(bad)], ["bag", "repair", str(bad), str(tmp_path / "fixed.mcap")]):
        r = subprocess.run([sooc, *args], capture_output=True, text=True, timeout=60)
        if kind in ("truncated", "bit-flipped") and args[:2] == ["bag", "repair"]:
            assert r.returncode == 0 and '"truncated": true' in r.stdout, r.stderr  # repair is for these
            continue
        if kind == "bit-flipped" and args[:2] == ["bag", "info"]:
            assert r.returncode == 0  # info reads only the summary, which is intact
            continue
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1 and str(bad) in lines[0] and "Traceback" not in r.stderr, (args, r.stderr)
        if kind == "truncated":
            assert "sooc bag repair" in lines[0]
    assert not (tmp_path / "rep" / "report.json").exists()


@settings(max_examples=int(__import__("os").environ.get("SOOC_FUZZ_EXAMPLES", "150")), deadline=None,
          derandomize=True, suppress_health_check=list(HealthCheck))
@given(cut=st.integers(0, 10**6), flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(1, 255)),
                                                 max_size=8))
def test_fuzz_bag_readers_raise_only_bag_errors(tmp_path_factory, cut, flips):
    """Truncated and bit-flipped bags: the readers succeed or raise one BagError / ValueError."""
    from sooc_ros.analysis.bagdata import read_bag_contents
    from sooc_ros.bag.errors import read_summary
    from sooc_ros.bag.info import info

    d = tmp_path_factory.mktemp("fz")
    data = bytearray(_FUZZ_BAG.get("data") or _FUZZ_BAG.setdefault("data", _small_bag(d / "g.mcap")))
    data = data[:cut % (len(data) + 1)]
    for k, x in flips:
        if data:
            data[k % len(data)] ^= x
    path = d / "b.mcap"
    path.write_bytes(bytes(data))
    for read in (read_summary, info, read_bag_contents,
                 lambda p: repair(p, d / f"r{len(list(d.iterdir()))}.mcap")):
        try:
            read(path)
        except ValueError:
            pass


_FUZZ_BAG: dict = {}


def test_recorded_bag_passes_mcap_doctor(tmp_path):
    """`pymcap-cli doctor` (an independent checker of the mcap specification) finds no error and no
    warning in a recorded bag (before: 2 errors on every bag, SUMMARY_OFFSET_WITHOUT_GROUP for the
    empty attachment and metadata index groups, and a warning on every message whose header stamp,
    used as publish_time, was after log_time); the rosbag2 metadata record is there."""
    import json

    bag = tmp_path / "doc.mcap"
    params = tmp_path / "r.yaml"
    params.write_text(yaml.safe_dump({"/**/sooc_recorder": {"ros__parameters": {
        "output": str(bag), "topics": ["simulated/hand"]}}}))
    client = Client("doctor_test")
    pub = client.node.create_publisher(PointStamped, "/docns/simulated/hand", qos_reliable(100))
    proc = start_executable("recorder_node", params, ros_args=["-r", "__ns:=/docns"])
    try:
        assert client.wait_for(lambda: pub.get_subscription_count() >= 1, 30)
        for i in range(50):
            pt = PointStamped()
            pt.header.stamp = Time(sec=int(time.time()) + 36)  # simulated time, ahead of the clock
            pub.publish(pt)
            time.sleep(0.005)
        time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=15)
        client.close()
    r = subprocess.run([tool("pymcap-cli"), "doctor", str(bag), "--format", "jsonl"],
                       capture_output=True, text=True, timeout=120)
    findings = [json.loads(line) for line in r.stdout.splitlines() if line.strip().startswith("{")]
    bad = [f for f in findings if f.get("severity") in ("error", "warning")]
    assert findings and not bad, r.stdout[-3000:]
    from mcap.reader import make_reader

    with open(bag, "rb") as f:
        meta = list(make_reader(f).iter_metadata())
    assert [(m.name, m.metadata) for m in meta] == [("rosbag2", {"ROS_DISTRO": "jazzy"})]


def test_encode_is_rclpys_serialization():
    """bag.cdr.encode of mappings and numpy arrays is the message rclpy serialises (the same length;
    padding bytes aside, whose content CDR leaves open): rclpy's deserialize_message of the bytes
    equals the message built the usual way, for the planner's and simulator's markers (published
    as these bytes) and a covariance series, and rosbags decodes them to the same points."""
    from rclpy.serialization import deserialize_message
    from rosbags.typesys import Stores, get_typestore
    from std_msgs.msg import Float64MultiArray
    from visualization_msgs.msg import MarkerArray

    from sooc_ros.bag.cdr import encode, serialize
    from sooc_ros.nodes import conversions as C
    from sooc_ros.nodes import markers as M
    from sooc_ros.scene import BatchScene, PlanScene

    rng = np.random.default_rng(5)
    scene = PlanScene(path=rng.standard_normal((61, 2)), ellipses=[rng.standard_normal((49, 2)) for _ in range(6)],
                      target=rng.standard_normal((49, 2)), arm_start=rng.standard_normal((3, 2)),
                      arm_end=rng.standard_normal((3, 2)))
    stamp = (1797911598, 746386958)
    raw, ref = M.plan_markers_cdr(scene, stamp, frame="shoulder"), M.plan_markers(scene, stamp, frame="shoulder")
    assert len(raw) == len(serialize(ref)) and deserialize_message(raw, MarkerArray) == ref
    batch = BatchScene(endpoints=rng.standard_normal((100, 2)), paths=[rng.standard_normal((61, 2))] * 3)
    assert deserialize_message(M.batch_markers_cdr(batch, stamp, "x"), MarkerArray) == M.batch_markers(batch, stamp, "x")
    cov = rng.standard_normal((61, 4, 4))
    msg = C.covariance_series(cov, stamp)
    spec = {"layout": {"dim": [{"label": d.label, "size": d.size, "stride": d.stride} for d in msg.layout.dim]},
            "data": cov.reshape(-1)}
    enc = encode("std_msgs/msg/Float64MultiArray", spec)
    assert len(enc) == len(serialize(msg)) and deserialize_message(enc, Float64MultiArray) == msg
    ts = get_typestore(Stores.ROS2_JAZZY)
    arr = ts.deserialize_cdr(raw, "visualization_msgs/msg/MarkerArray")
    assert [m.ns for m in arr.markers][:3] == ["", "plan/path", "plan/ellipses"] and arr.markers[0].action == 3
    np.testing.assert_array_equal([[p.x, p.y, p.z] for p in arr.markers[1].points],
                                  np.column_stack([scene.path, np.zeros(61)]))
    assert arr.markers[1].pose.orientation.w == 1.0 and arr.markers[1].header.stamp.nanosec == stamp[1]
