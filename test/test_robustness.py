"""Robustness: fuzzed subscriptions, load, solver faults, crash safety, shutdown.

Fuzz sizes: SOOC_FUZZ_EXAMPLES examples per subscription (CI default 150; the full run,
`SOOC_FUZZ_EXAMPLES=1000 make test`, drives each subscription with 1,000 generated messages).
The fuzz harness calls each node's subscription callbacks with generated messages in-process;
the other tests go through real DDS with the installed executables.
"""
import math
import os
import random
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from procutil import Output, processes_naming, stop_within
from rosutil import Client, recorder_fails_cleanly, start_executable, stop
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from sooc_ros.models import arm6
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.planner import qos_latched, qos_reliable

EXAMPLES = int(os.environ.get("SOOC_FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
                suppress_health_check=list(HealthCheck))

floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.sampled_from([0.0, 1e-300, -1e-300, 1e300, -1e300, 0.0625, 2.5347, 0.5, 1.0]))
names = st.sampled_from(["shoulder", "elbow", "wrist", "", "shoulder "])
stamps = st.builds(Time, sec=st.integers(-2**31, 2**31 - 1), nanosec=st.integers(0, 2**32 - 1))


class Spy:
    """Counts what a node publishes (wraps the real publisher; the message still goes out).
    Serialised messages (bytes) are kept decoded, as a subscriber reads them."""

    def __init__(self, pub):
        self.pub, self.msgs = pub, []
        self._publish = pub.publish

    def __call__(self, msg):
        from rclpy.serialization import deserialize_message

        self.msgs.append(deserialize_message(msg, self.pub.msg_type) if isinstance(msg, bytes) else msg)
        self._publish(msg)


def spy(node, attr):
    s = Spy(getattr(node, attr))
    getattr(node, attr).publish = s
    return s


@pytest.fixture(scope="module")
def planner_node():
    import rclpy
    from rclpy.parameter import Parameter

    from sooc_ros.nodes.planner import PlannerNode

    if not rclpy.ok():
        rclpy.init()
    node = PlannerNode(parameter_overrides=[Parameter("task.N", value=10),
                                            Parameter("solver.codegen", value=False)])
    node.service.ensure_built()
    spies = {a: spy(node, a) for a in ("pub_u", "pub_mean", "pub_cov", "pub_status")}
    yield node, spies
    node.close()
    node.destroy_node()


VALID_STAMPS: set = set()  # stamps of the fuzzed requests that were valid (plans may only carry these)


def _valid_state(m: JointState) -> bool:
    n = list(m.name)
    if sorted(n) != ["elbow", "shoulder"] or len(m.position) != 2 or len(m.velocity) not in (0, 2):
        return False
    q, dq = np.asarray(m.position, float), np.asarray(m.velocity, float)
    return bool(np.all(np.isfinite(q)) and np.all(np.abs(q) <= 2 * np.pi)
                and np.all(np.isfinite(dq)) and np.all(np.abs(dq) <= 50))


@FUZZ
@given(name=st.lists(names, max_size=3), position=st.lists(floats, max_size=3),
       velocity=st.lists(floats, max_size=3), stamp=stamps)
def test_fuzz_planner_initial_state(planner_node, name, position, velocity, stamp):
    node, spies = planner_node
    msg = JointState(name=name, position=position, velocity=velocity)
    msg.header.stamp = stamp
    n_status = len(spies["pub_status"].msgs)
    node._on_state(msg)  # must not raise
    new = spies["pub_status"].msgs[n_status:]
    if not _valid_state(msg):
        assert new and new[-1].level == DiagnosticStatus.ERROR and "initial_state" in new[-1].message
        assert C.diagnostic_values(new[-1])["request_stamp"] == C.stamp_str((stamp.sec, stamp.nanosec))
    else:
        assert all(s.level != DiagnosticStatus.ERROR or "superseded" in s.message for s in new)
    if _valid_state(msg):
        VALID_STAMPS.add((stamp.sec, stamp.nanosec))


def _sym_psd(P):
    return bool(np.all(np.isfinite(P)) and np.allclose(P, P.T, atol=1e-9 * max(1, np.max(np.abs(P))))
                and np.min(np.linalg.eigvalsh(0.5 * (P + P.T))) >= -1e-9 * max(1, np.max(np.abs(P)))
                and np.max(np.abs(P)) <= 10)


@FUZZ
@given(data=st.one_of(st.lists(floats, max_size=20),
                      st.builds(lambda a, s: (np.outer(a, a) * s).ravel().tolist(),
                                st.lists(st.floats(-1, 1), min_size=4, max_size=4), st.sampled_from([1.0, -1.0, 1e-6]))),
       dims=st.lists(st.tuples(st.sampled_from(["rows", "cols", "x"]), st.integers(0, 6)), max_size=3))
def test_fuzz_planner_initial_covariance(planner_node, data, dims):
    node, spies = planner_node
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=lb, size=sz, stride=sz) for lb, sz in dims]
    before = None if node._cov is None else node._cov.copy()
    n_status = len(spies["pub_status"].msgs)
    node._on_cov(msg)
    layout = {lb: sz for lb, sz in dims}
    ok_layout = layout.get("rows", 4) == 4 and layout.get("cols", 4) == 4
    valid = len(data) == 16 and ok_layout and _sym_psd(np.asarray(data, float).reshape(4, 4))
    new = spies["pub_status"].msgs[n_status:]
    if valid:
        np.testing.assert_allclose(node._cov, 0.5 * (np.reshape(data, (4, 4)) + np.reshape(data, (4, 4)).T))
        node._cov = None  # keep later examples on the default
    else:
        assert new and new[-1].level == DiagnosticStatus.ERROR and "initial_covariance" in new[-1].message
        assert (before is None and node._cov is None) or np.array_equal(node._cov, before)


@FUZZ
@given(x=floats, y=floats, stamp=stamps)
def test_fuzz_planner_target(planner_node, x, y, stamp):
    node, spies = planner_node
    msg = PointStamped()
    msg.header.stamp = stamp
    msg.point.x, msg.point.y = x, y
    n_status = len(spies["pub_status"].msgs)
    node._on_target(msg)
    r = math.hypot(x, y) if math.isfinite(x) and math.isfinite(y) else float("nan")
    lo, hi = node.service.spec.context.reach_limits()
    if lo < r < hi:
        np.testing.assert_array_equal(node._target, [x, y])
        node._target = None
    else:
        new = spies["pub_status"].msgs[n_status:]
        assert new and new[-1].level == DiagnosticStatus.ERROR and "target" in new[-1].message


def test_planner_still_plans_after_fuzz(planner_node):
    node, spies = planner_node
    n_u = len(spies["pub_u"].msgs)
    q0 = node.service.spec.context.inverse_kinematics([0, 0.2])
    msg = JointState(name=["shoulder", "elbow"], position=q0.tolist(), velocity=[0.0, 0.0])
    msg.header.stamp = Time(sec=424242)
    node._on_state(msg)
    end = time.time() + 60
    while time.time() < end and not any(C.stamp_tuple(m.header.stamp) == (424242, 0) for m in spies["pub_u"].msgs[n_u:]):
        time.sleep(0.05)
    assert any(C.stamp_tuple(m.header.stamp) == (424242, 0) for m in spies["pub_u"].msgs[n_u:])
    assert node._jobs.thread.is_alive()
    # every plan published during the fuzzing answers a valid request
    VALID_STAMPS.add((424242, 0))
    assert {C.stamp_tuple(m.header.stamp) for m in spies["pub_u"].msgs} <= VALID_STAMPS


def _serialized_size(msg) -> int:
    from rclpy.serialization import serialize_message

    return len(serialize_message(msg))


def test_huge_inputs_give_bounded_statuses(planner_node, simulator_node):
    """A request with 1e6 names, long strings and a huge trajectory get ERROR statuses of a few kB
    that name the field and summarise the value (before: a 10.9 MB status, kept for late joiners)."""
    node, spies = planner_node
    n = len(spies["pub_status"].msgs)
    msg = JointState(name=["shoulder"] * 10**6, position=[0.0, 1.0])
    msg.header.stamp = Time(sec=5151)
    node._on_state(msg)
    msg = JointState(name=["x" * 10**6, "elbow"], position=[0.0, 1.0])
    node._on_state(msg)
    new = spies["pub_status"].msgs[n:]
    assert len(new) == 2 and all(st.level == DiagnosticStatus.ERROR for st in new)
    assert "initial_state.name" in new[0].message and "1000000 entries" in new[0].message, new[0].message
    assert "initial_state.name" in new[1].message and "characters" in new[1].message, new[1].message
    assert max(_serialized_size(st) for st in new) < 4096
    sim, sspies = simulator_node
    n = len(sspies["pub_summary"].msgs)
    cmd = JointTrajectory(joint_names=[f"m{i}" for i in range(10**5)],
                          points=[_point([0.1] * 6, 0, 0), _point([0.1] * 6, 1, 0)])
    sim._on_commands(cmd)
    st = sspies["pub_summary"].msgs[n]
    assert st.level == DiagnosticStatus.ERROR and "muscle_commands" in st.message
    assert _serialized_size(st) < 4096


def test_diagnostic_is_bounded_whatever_it_is_given():
    st = C.diagnostic("n" * 10**5, "ERROR", "m" * 10**6, {f"k{i}": "v" * 10**4 for i in range(1000)}, "h" * 10**5)
    assert _serialized_size(st) < 64 * 1024
    assert C.diagnostic_values(st)["values_left_out"] == str(1000 - C.VALUES_LIMIT)
    assert st.message.endswith("(1000000 characters)")


@pytest.fixture(scope="module")
def simulator_node():
    import rclpy
    from rclpy.parameter import Parameter

    from sooc_ros.nodes.plant_simulator import PlantSimulatorNode

    if not rclpy.ok():
        rclpy.init()
    node = PlantSimulatorNode(parameter_overrides=[Parameter("trials", value=5)])
    spies = {a: spy(node, a) for a in ("pub_trial", "pub_summary")}
    yield node, spies
    node.close()
    node.destroy_node()


def _point(pos, sec, nsec):
    return JointTrajectoryPoint(positions=pos, time_from_start=Duration(sec=sec, nanosec=nsec))


@FUZZ
@given(jn=st.one_of(st.just(list(arm6.MUSCLES)), st.lists(st.sampled_from(list(arm6.MUSCLES) + ["triceps", ""]), max_size=7)),
       pts=st.lists(st.tuples(st.lists(st.one_of(floats, st.floats(0, 1)), min_size=0, max_size=7),
                              st.integers(-3, 3), st.integers(0, 2 * 10**9)), max_size=5),
       stamp=stamps)
def test_fuzz_simulator_muscle_commands(simulator_node, jn, pts, stamp):
    node, spies = simulator_node
    msg = JointTrajectory(joint_names=jn, points=[_point(p, s, ns) for p, s, ns in pts])
    msg.header.stamp = stamp
    n_sum, n_trial = len(spies["pub_summary"].msgs), len(spies["pub_trial"].msgs)
    node._on_commands(msg)
    t = [s + ns * 1e-9 for _, s, ns in pts]
    U = [p for p, _, _ in pts]
    valid = (sorted(jn) == sorted(arm6.MUSCLES) and len(set(jn)) == 6 and len(pts) >= 2
             and all(len(p) == 6 for p in U) and all(np.all(np.isfinite(p)) and np.all((np.asarray(p) >= 0) & (np.asarray(p) <= 1)) for p in U)
             and abs(t[0]) < 1e-9 and all(b > a for a, b in zip(t, t[1:])))
    new = spies["pub_summary"].msgs[n_sum:]
    if not valid:
        assert new and new[-1].level == DiagnosticStatus.ERROR
        assert C.diagnostic_values(new[-1])["trials"] == "0"
    assert len(spies["pub_trial"].msgs) == n_trial  # never trials without a complete, valid plan


def _cov_valid(data, dims) -> bool:
    d = {lb: sz for lb, sz in dims}
    stamps = [lb for lb, _ in dims if lb.startswith("stamp:")]
    if not {"time", "rows", "cols"} <= set(d) or d["rows"] != 4 or d["cols"] != 4 or d["time"] < 2:
        return False
    if len(data) != d["time"] * 16 or not stamps or stamps[-1] != "stamp:1.000000000":
        return False
    P = np.asarray(data, float).reshape(-1, 4, 4)
    return bool(np.all(np.isfinite(P))) and _psd_any_scale(P[0])


def _psd_any_scale(P):
    scale = max(1.0, float(np.max(np.abs(P))))
    return bool(np.max(np.abs(P - P.T)) <= 1e-9 * scale and np.min(np.linalg.eigvalsh(0.5 * (P + P.T))) >= -1e-9 * scale)


@FUZZ
@given(data=st.one_of(st.lists(floats, max_size=40),
                      st.builds(lambda k, a: np.tile(np.outer(a, a).ravel(), k).tolist(), st.integers(0, 3),
                                st.lists(st.floats(-1, 1), min_size=4, max_size=4))),
       dims=st.one_of(st.just([("time", 2), ("rows", 4), ("cols", 4), ("stamp:1.000000000", 1)]),
                      st.lists(st.tuples(st.sampled_from(["time", "rows", "cols", "stamp:1.000000000", "stamp:x"]),
                                         st.integers(0, 5)), max_size=4)))
def test_fuzz_simulator_predicted_covariance(simulator_node, data, dims):
    node, spies = simulator_node
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=lb, size=sz, stride=sz) for lb, sz in dims]
    n_sum, n_trial = len(spies["pub_summary"].msgs), len(spies["pub_trial"].msgs)
    node._on_cov(msg)  # must not raise
    new = spies["pub_summary"].msgs[n_sum:]
    if _cov_valid(data, dims):
        assert not [m for m in new if m.level == DiagnosticStatus.ERROR]
    else:
        assert new and new[-1].level == DiagnosticStatus.ERROR and "predicted_covariance" in new[-1].message
    assert len(spies["pub_trial"].msgs) == n_trial


@FUZZ
@given(jn=st.one_of(st.just(["shoulder", "elbow"]), st.lists(names, max_size=3)),
       pts=st.lists(st.tuples(st.lists(floats, min_size=0, max_size=3), st.lists(floats, max_size=3)), max_size=4),
       stamp=stamps)
def test_fuzz_simulator_predicted_mean(simulator_node, jn, pts, stamp):
    node, spies = simulator_node
    msg = JointTrajectory(joint_names=jn, points=[JointTrajectoryPoint(positions=p, velocities=v) for p, v in pts])
    msg.header.stamp = stamp
    n_sum, n_trial = len(spies["pub_summary"].msgs), len(spies["pub_trial"].msgs)
    node._on_mean(msg)
    valid = (sorted(jn) == ["elbow", "shoulder"] and len(pts) >= 2
             and all(len(p) == 2 and len(v) == 2 and np.all(np.isfinite(p + v)) for p, v in pts))
    new = spies["pub_summary"].msgs[n_sum:]
    if valid:
        assert not [m for m in new if m.level == DiagnosticStatus.ERROR]
    else:
        assert new and new[-1].level == DiagnosticStatus.ERROR and "predicted_mean" in new[-1].message
    assert len(spies["pub_trial"].msgs) == n_trial


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


def test_load_200_requests_at_50hz(tmp_path):
    pp = tmp_path / "p.yaml"
    pp.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {"task": {"N": 20}}}}))
    proc = start_executable("planner_node", pp, ros_args=["-r", "__ns:=/load"])
    c = Client("load_client")
    c.subscribe(DiagnosticStatus, "/load/plan_status", qos_latched(10))
    statuses = {}
    c.node.create_subscription(DiagnosticStatus, "/load/plan_status",
                               lambda m: statuses.setdefault(C.diagnostic_values(m)["request_stamp"], []).append(m),
                               qos_reliable(1000))
    pub = c.node.create_publisher(JointState, "/load/initial_state", qos_reliable(1000))
    try:
        assert c.wait_for(lambda: pub.get_subscription_count() >= 1, 30)
        q0 = np.array([0.0625, 2.5347])
        warm = JointState(name=["shoulder", "elbow"], position=q0.tolist(), velocity=[0.0, 0.0])
        warm.header.stamp = Time(sec=1)
        pub.publish(warm)  # the first solve builds / loads the NLP
        assert c.wait_for(lambda: "1.000000000" in statuses, 180)
        rss0 = _rss_kb(proc.pid)
        rng = np.random.default_rng(0)
        keys = []
        for i in range(200):
            m = JointState(name=["shoulder", "elbow"], position=(q0 + rng.normal(0, 0.02, 2)).tolist(), velocity=[0.0, 0.0])
            m.header.stamp = Time(sec=10 + i)
            keys.append(C.stamp_str((10 + i, 0)))
            pub.publish(m)
            time.sleep(0.02)
        assert c.wait_for(lambda: all(k in statuses for k in keys), 120), \
            f"{sum(k not in statuses for k in keys)} requests without a status"
        final = {k: statuses[k][-1] for k in keys}
        assert all(s.level == DiagnosticStatus.OK or s.message == "superseded" for s in final.values()), \
            [s.message for s in final.values() if s.level != DiagnosticStatus.OK and s.message != "superseded"]
        assert final[keys[-1]].level == DiagnosticStatus.OK
        solved = sum(s.level == DiagnosticStatus.OK for s in final.values())
        assert solved >= 10
        growth_mb = (_rss_kb(proc.pid) - rss0) / 1024
        assert growth_mb < 100, growth_mb
    finally:
        c.close()
        out = stop(proc)
    assert "Traceback" not in out


def test_simulator_plan_every_100ms(tmp_path):
    from sooc_ros.core import Solver
    from sooc_ros.models.tasks import load_arm

    arm = load_arm("arm6.yaml")
    plan = Solver(arm6.reaching_problem(arm, arm6.ReachingTask(N=20))).solve()
    sp = tmp_path / "s.yaml"
    sp.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {"trials": 50}}}))
    proc = start_executable("plant_simulator_node", sp, ros_args=["-r", "__ns:=/simload"])
    c = Client("simload_client")
    summaries = {}
    c.node.create_subscription(DiagnosticStatus, "/simload/simulated/summary",
                               lambda m: summaries.setdefault(C.diagnostic_values(m)["plan_stamp"], []).append(m),
                               qos_reliable(1000))
    pu = c.node.create_publisher(JointTrajectory, "/simload/muscle_commands", qos_latched(1))
    pm = c.node.create_publisher(JointTrajectory, "/simload/predicted_mean", qos_latched(1))
    pc = c.node.create_publisher(Float64MultiArray, "/simload/predicted_covariance", qos_latched(1))
    try:
        assert c.wait_for(lambda: pu.get_subscription_count() >= 1, 30)
        keys = []
        u = np.vstack([plan.u, plan.u[-1:]])
        for i in range(30):
            stamp = (100 + i, 0)
            keys.append(C.stamp_str(stamp))
            pc.publish(C.covariance_series(plan.cov, stamp))
            pm.publish(C.trajectory(["shoulder", "elbow"], plan.t, plan.mean[:, :2], stamp, plan.mean[:, 2:]))
            pu.publish(C.trajectory(list(arm6.MUSCLES), plan.t, u, stamp))
            time.sleep(0.1)
        assert c.wait_for(lambda: keys[-1] in summaries, 60)
        done = [k for k in keys if k in summaries]
        bad = [(k, summaries[k][-1].message) for k in done
               if not (summaries[k][-1].level == DiagnosticStatus.OK or summaries[k][-1].message == "superseded")]
        assert not bad, bad
        assert summaries[keys[-1]][-1].level == DiagnosticStatus.OK
    finally:
        c.close()
        out = stop(proc)
    assert "Traceback" not in out


def test_infeasible_target_is_named(tmp_path):
    pp = tmp_path / "p.yaml"
    # activations capped at 0.02 cannot move the arm 20 cm in 0.6 s
    pp.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {"task": {"N": 20, "u_max": 0.02},
                                                                           "solver": {"max_iter": 300}}}}))
    proc = start_executable("planner_node", pp, ros_args=["-r", "__ns:=/infeas"])
    c = Client("infeas_client")
    c.subscribe(DiagnosticStatus, "/infeas/plan_status", qos_latched(10))
    pub = c.node.create_publisher(JointState, "/infeas/initial_state", qos_reliable(10))
    try:
        assert c.wait_for(lambda: pub.get_subscription_count() >= 1, 30)
        m = JointState(name=["shoulder", "elbow"], position=[0.0625, 2.5347], velocity=[0.0, 0.0])
        m.header.stamp = Time(sec=3)
        pub.publish(m)
        assert c.wait_for(lambda: bool(c.messages("/infeas/plan_status")), 180)
        st_ = c.messages("/infeas/plan_status")[-1]
        assert st_.level == DiagnosticStatus.ERROR
        assert C.diagnostic_values(st_)["error_code"] in ("INFEASIBLE", "ITERATION_LIMIT"), st_.message
    finally:
        c.close()
        stop(proc)


def written(status) -> int:
    """How many messages a recorder's status says it has written."""
    return int(C.diagnostic_values(status)["messages"])


def test_recorder_kill9_twenty_times_then_repair(tmp_path):
    import rclpy
    from rosbags.highlevel import AnyReader

    from sooc_ros.bag.repair import repair

    rnd = random.Random(7)
    for trial in range(20):
        # a fresh DDS participant per trial: one that knew the killed recorder can take seconds to
        # match its successor (stale discovery data until the lease expires)
        ctx = rclpy.Context()
        rclpy.init(context=ctx)
        node = rclpy.create_node(f"k9_pub_{trial}", context=ctx)
        ns = f"/k9_{trial}"
        status = []
        node.create_subscription(DiagnosticStatus, f"{ns}/recorder/status",
                                 lambda m: status.append((time.monotonic(), m)), qos_latched(10))
        from rclpy.executors import SingleThreadedExecutor

        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        spin = threading.Thread(target=ex.spin, daemon=True)
        spin.start()
        bag = tmp_path / f"k{trial}.mcap"
        params = tmp_path / f"r{trial}.yaml"
        params.write_text(yaml.safe_dump({"/**/sooc_recorder": {"ros__parameters": {
            "output": str(bag), "topics": ["seq"], "chunk_size": 2048, "flush_interval": 0.1,
            "status_period": 0.05}}}))
        pub = node.create_publisher(JointState, f"{ns}/seq", qos_reliable(1000))
        proc = start_executable("recorder_node", params, ros_args=["-r", f"__ns:={ns}"])
        try:
            end = time.time() + 30
            while time.time() < end and pub.get_subscription_count() < 1:
                time.sleep(0.01)
            i = 0
            receiving_from = None
            t0 = time.monotonic()
            kill_after = rnd.uniform(0.6, 1.5)
            while True:
                pub.publish(JointState(name=["seq"], position=[float(i)]))
                i += 1
                if receiving_from is None and any(written(m) > 0 for _, m in status):
                    receiving_from, t_recv = i, time.monotonic()
                if receiving_from is not None and time.monotonic() - t_recv > kill_after:
                    break
                assert time.monotonic() - t0 < 30, "the recorder never reported receiving"
                time.sleep(0.001)
            killed_at = time.monotonic()
            proc.kill()
            proc.wait()
        finally:
            ex.shutdown(timeout_sec=1.0)
            spin.join(timeout=2.0)
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)
        fixed = tmp_path / f"f{trial}.mcap"
        res = repair(bag, fixed)
        with AnyReader([fixed]) as reader:  # the repaired file opens in an independent reader
            got = [int(reader.deserialize(raw, cn.msgtype).position[0])
                   for cn, _, raw in reader.messages(connections=reader.connections)]
        assert got, (trial, res)
        assert got == list(range(got[0], got[0] + len(got))), f"trial {trial}: gap or reorder"
        assert got[0] <= receiving_from
        # every message the recorder had written flush_interval (+0.3 s for scheduling) before the
        # kill survived. Its status says how many it had written; send times cannot: DDS repairs a
        # lost sample at the next heartbeat (3 s) and reliable delivery holds the later ones until then
        reported = [written(m) for t, m in status if t < killed_at - 0.4]
        assert reported and max(reported) > 0, (trial, "no count before the kill", res)
        assert len(got) >= max(reported), (trial, len(got), max(reported), res)


def test_recorder_full_disk_is_clear_error(tmp_path):
    recorder_fails_cleanly(tmp_path, "/dev/full", "/fulldisk", "No space left")


def _ended_cleanly(proc, out: str) -> bool:
    return proc.returncode == 0 and "Traceback" not in out and "terminate called" not in out


@pytest.mark.parametrize("exe", ["planner_node", "plant_simulator_node", "recorder_node"])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_shutdown_within_2s(tmp_path, exe, sig):
    ros_args = ["-p", f"output:={tmp_path / 'sd.mcap'}"] if exe == "recorder_node" else []
    if exe == "planner_node":
        ros_args += ["-p", "task.N:=20"]
    proc = start_executable(exe, ros_args=ros_args + ["-r", f"__ns:=/sd_{exe}_{int(sig)}"])
    out = Output(proc)
    ready = {"planner_node": "NLP built", "plant_simulator_node": "ready", "recorder_node": "writing "}[exe]
    # the planner's first NLP build may compile (~20 s, more on a busy machine)
    assert out.wait_for(ready, 180), f"{exe} never printed {ready!r}: {out.text()}"
    elapsed = stop_within(proc, sig, 2.0)
    assert elapsed is not None, f"{exe} did not stop within 2 s of signal {sig}"
    assert _ended_cleanly(proc, out.text()), out.text()
    if exe == "recorder_node":
        from mcap.reader import make_reader

        with open(tmp_path / "sd.mcap", "rb") as f:
            assert make_reader(f).get_summary() is not None  # closed with its summary


STOPPED_WHILE_MADE = r"""
import sys
import rclpy
from rclpy.parameter import Parameter
from sooc_ros.bag import writer as W
from sooc_ros.nodes import recorder as R, spin as S

where, out = sys.argv[1], sys.argv[2]


def stopped(*_a, **_k):
    raise S._Stopped()  # what spin._construct's handler raises when SIGTERM comes


if where == "discover":  # after the bag is open: the node's first discovery
    R.RecorderNode._discover = stopped
else:  # inside the bag's own opening, after the file exists
    W.BagWriter._write_metadata = stopped
rclpy.init(args=[])
node = S._construct(lambda: R.RecorderNode(parameter_overrides=[Parameter("output", value=out)]),
                    __import__("threading").Event())
print("made" if node is not None else "stopped")
"""


@pytest.mark.parametrize("where", ["discover", "opening"])
@pytest.mark.parametrize("layout", ["file.mcap", "folder"])
def test_a_recorder_stopped_while_it_is_made_leaves_a_whole_bag_or_none(tmp_path, where, layout):
    """SIGTERM right after the recorder says `writing` (a shutdown test's flake under load: exit 0
    but a file without its summary): the node being made is closed as it unwinds, its bag
    whole and readable; stopped while the bag itself opens, no half-begun file stays."""
    import subprocess
    import sys

    from mcap.reader import make_reader

    out = tmp_path / layout
    r = subprocess.run([sys.executable, "-c", STOPPED_WHILE_MADE, where, str(out)], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == "stopped", (r.stdout, r.stderr[-2000:])
    mcap = out if layout.endswith(".mcap") else out / f"{layout}_0.mcap"
    if where == "opening":
        assert not mcap.exists() and not (out / "metadata.yaml").exists()
        return
    with open(mcap, "rb") as f:
        assert make_reader(f).get_summary() is not None
    if layout == "folder":
        from rosbags.rosbag2 import Reader

        with Reader(out) as reader:
            assert reader.message_count == 0


def test_planner_stops_mid_build():
    """SIGTERM while the solver thread is still building the NLP, at offsets across the build:
    exit 0 within 2 s each time, no abort from C++ state torn down under the build (before the fix
    3 of 9 offsets aborted with "terminate called"). N = 240, so that the build with the compile
    cache warm (NLP assembly and the thread count's timed solves) lasts past the offsets."""
    mid = 0
    for k, offset in enumerate([0.0, 0.2, 0.4, 0.6, 0.8, 1.0]):
        proc = start_executable("planner_node", ros_args=["-r", f"__ns:=/midbuild_{k}", "-p", "task.N:=240"])
        out = Output(proc)
        assert out.wait_for("sooc_planner ready", 60, poll=0.005), out.text()
        time.sleep(offset)
        mid += not out.has("NLP built")
        elapsed = stop_within(proc, signal.SIGTERM, 2.0)
        assert elapsed is not None, f"planner did not stop within 2 s of SIGTERM {offset} s into its build"
        assert _ended_cleanly(proc, out.text()), (offset, proc.returncode, out.text())
    assert mid >= 3, f"only {mid} of the signals came before the build ended: the test needs them during it"


def test_planner_stopped_mid_compile_leaves_no_compiler_or_files(tmp_path, monkeypatch):
    """SIGTERM during the first (cold-cache) compile: exit 0 within 2 s; no compiler runs on,
    no partial library or generated source is left behind."""
    cache, tmp = tmp_path / "cache", tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setenv("SOOC_CACHE_DIR", str(cache))
    monkeypatch.setenv("TMPDIR", str(tmp))
    proc = start_executable("planner_node", ros_args=["-r", "__ns:=/midcompile"])
    out = Output(proc)
    end = time.time() + 120
    while time.time() < end and not processes_naming(str(cache)) and proc.poll() is None:
        time.sleep(0.05)
    assert processes_naming(str(cache)), f"no compiler started: {out.text()}"
    time.sleep(0.5)
    elapsed = stop_within(proc, signal.SIGTERM, 2.0)
    assert elapsed is not None, "planner did not stop within 2 s of SIGTERM during its compile"
    assert _ended_cleanly(proc, out.text()), out.text()
    time.sleep(0.2)
    assert processes_naming(str(cache)) == [], "compilers outlived the planner"
    assert [p.name for p in cache.glob("*.tmp")] == []
    assert [p.name for p in tmp.iterdir()] == []  # the generated C sources are gone
