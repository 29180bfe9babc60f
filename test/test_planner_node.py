"""planner_node over real DDS: the installed executable in a subprocess, a test node in-process."""
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rclpy.parameter import Parameter
from rosutil import Client, start_executable, stop
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from sooc_ros.core import Solver
from sooc_ros.models import arm6
from sooc_ros.models.tasks import load_arm
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.planner import qos_latched, qos_reliable

N = 20  # small grid: the node behaviour does not depend on N


@pytest.fixture(scope="module")
def params_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("planner") / "planner.yaml"
    path.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {
        "task": {"N": N, "q_var": 10000}, "max_solve_time": 20}}}))  # integers for doubles, as users write them
    return path


@pytest.fixture(scope="module")
def planner(params_file):
    from procutil import Output

    proc = start_executable("planner_node", params_file)
    client = Client("planner_test_client")
    client.out = Output(proc)
    for topic, typ in (("muscle_commands", JointTrajectory), ("predicted_mean", JointTrajectory),
                       ("predicted_covariance", Float64MultiArray), ("predicted_stiffness", Float64MultiArray),
                       ("predicted_hand_stiffness", Float64MultiArray)):
        client.subscribe(typ, topic, qos_latched(1))
    client.subscribe(DiagnosticStatus, "plan_status", qos_latched(10))
    from visualization_msgs.msg import MarkerArray

    client.subscribe(MarkerArray, "plan_markers", qos_latched(1))
    client.pub_state = client.node.create_publisher(JointState, "initial_state", qos_reliable(10))
    client.pub_cov = client.node.create_publisher(Float64MultiArray, "initial_covariance", qos_latched(1))
    client.pub_target = client.node.create_publisher(PointStamped, "target", qos_latched(1))
    assert client.wait_for_subscriber(client.pub_state), stop(proc)
    yield client, proc
    client.close()
    proc.send_signal(2)
    proc.wait(timeout=15)
    out = client.out.text()
    assert "Traceback" not in out, out
    assert "building the arm6 NLP (first build" in out, out  # each build is logged with its reason


ARM = load_arm("arm6.yaml")
Q0 = ARM.inverse_kinematics([0.0, 0.2])
_stamp = [100]


def request(client, q=Q0, dq=(0.0, 0.0), names=("shoulder", "elbow"), stamp=None):
    _stamp[0] += 1
    msg = JointState(name=list(names), position=[float(v) for v in q], velocity=[float(v) for v in dq])
    msg.header.stamp.sec = stamp if stamp is not None else _stamp[0]
    client.pub_state.publish(msg)
    return (msg.header.stamp.sec, 0)


def status_for(client, stamp, timeout=180.0):  # a cold compile cache adds ~20 s to the first
    key = C.stamp_str(stamp)

    def find():
        return [s for s in client.messages("plan_status")
                if C.diagnostic_values(s).get("request_stamp") == key]

    assert client.wait_for(lambda: bool(find()), timeout), f"no status for {key}"
    return find()[-1]


def latest(client, topic, stamp, timeout=10.0):
    def find():
        for m in reversed(client.messages(topic)):
            if topic.startswith("predicted_") and topic != "predicted_mean":  # Float64MultiArray: stamp dim
                if C.covariance_series_arrays(m)[1] == stamp:
                    return m
            elif C.stamp_tuple(m.header.stamp) == stamp:
                return m
        return None

    assert client.wait_for(lambda: find() is not None, timeout), topic
    return find()


def test_plan_messages_match_stamp_shapes_and_direct_solve(planner):
    client, _ = planner
    stamp = request(client)
    st = status_for(client, stamp)
    assert st.level == DiagnosticStatus.OK, st.message
    vals = C.diagnostic_values(st)
    for key in ("success", "solver_status", "method", "iterations", "solve_time_s", "cost.effort",
                "cost.smoothness", "cost.variance", "endpoint_std_pred_m", "wait_s"):
        assert key in vals
    assert float(vals["wait_s"]) >= float(vals["solve_time_s"])  # received -> published, solve included
    u_msg = latest(client, "muscle_commands", stamp)
    m_msg = latest(client, "predicted_mean", stamp)
    c_msg = latest(client, "predicted_covariance", stamp)
    assert list(u_msg.joint_names) == list(arm6.MUSCLES)
    assert list(m_msg.joint_names) == ["shoulder", "elbow"]
    t, U, _ = C.trajectory_arrays(u_msg)
    tm, q, dq = C.trajectory_arrays(m_msg)
    cov, cstamp = C.covariance_series_arrays(c_msg)
    assert U.shape == (N + 1, 6) and q.shape == (N + 1, 2) and dq.shape == (N + 1, 2)
    assert cov.shape == (N + 1, 4, 4) and cstamp == stamp
    assert [d.label for d in c_msg.layout.dim][:3] == ["time", "rows", "cols"]
    np.testing.assert_allclose(t, np.linspace(0, 0.6, N + 1), atol=1e-9)
    np.testing.assert_allclose(cov[0], np.zeros((4, 4)))  # the configured default
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2))
    # the same request solved directly on the engine
    pb = arm6.reaching_problem(ARM, arm6.ReachingTask(N=N, q_var=1e4))
    direct = Solver(pb, ipopt={"nlp_scaling_method": "none", "barrier_tol_factor": 100.0}).solve()  # the node's default
    np.testing.assert_allclose(U[:-1], direct.u, atol=2e-4)
    np.testing.assert_allclose(q, direct.mean[:, :2], atol=1e-5)
    np.testing.assert_allclose(cov, direct.cov, atol=1e-7)
    assert float(vals["cost"]) == pytest.approx(direct.cost, rel=1e-5)
    # predicted_stiffness: R = -dtau/dq at the predicted mean and the planned activations
    s_msg = latest(client, "predicted_stiffness", stamp)
    R, sstamp = C.covariance_series_arrays(s_msg)
    assert sstamp == stamp and R.shape == (N + 1, 2, 2)
    np.testing.assert_allclose(R, arm6.impedance(ARM, direct.mean, direct.u).joint_stiffness, rtol=1e-3)
    K, _ = C.covariance_series_arrays(latest(client, "predicted_hand_stiffness", stamp))
    assert K.shape == (N + 1, 2, 2) and np.all(np.linalg.eigvalsh(K) > 0)
    # plan_markers (RViz / Foxglove): the predicted hand path of this plan, in the shoulder frame
    assert client.wait_for(lambda: any(C.stamp_tuple(m.markers[-1].header.stamp) == stamp
                                       for m in client.messages("plan_markers")), 10)
    arr = [m for m in client.messages("plan_markers") if C.stamp_tuple(m.markers[-1].header.stamp) == stamp][-1]
    assert arr.markers[0].action == arr.markers[0].DELETEALL
    path = next(m for m in arr.markers if m.ns == "plan/path")
    assert path.header.frame_id == "shoulder"
    np.testing.assert_allclose([[p.x, p.y] for p in path.points], ARM.hand_np(q), atol=1e-9)
    assert {m.ns for m in arr.markers} >= {"plan/path", "plan/ellipses", "plan/target", "plan/arm_start", "plan/arm_end"}


def test_replan_is_warm_started_by_newton(planner):
    client, _ = planner
    status_for(client, request(client))  # a previous good plan to start from
    st = status_for(client, request(client, q=Q0 + np.deg2rad([2.0, -2.0])))
    assert st.level == DiagnosticStatus.OK, st.message
    vals = C.diagnostic_values(st)
    assert vals["method"] == "newton" and vals["solver_status"] == "Newton_Converged"
    assert vals["warm_started"] == "True" and int(vals["iterations"]) <= 12


def test_covariance_override_is_used(planner):
    client, _ = planner
    P = np.diag([1e-4, 2e-4, 1e-3, 1e-3])
    P[0, 1] = P[1, 0] = 5e-5
    client.pub_cov.publish(C.matrix_msg(P))
    time.sleep(0.5)
    stamp = request(client)
    assert status_for(client, stamp).level == DiagnosticStatus.OK
    cov, _ = C.covariance_series_arrays(latest(client, "predicted_covariance", stamp))
    np.testing.assert_allclose(cov[0], P, atol=1e-12)
    client.pub_cov.publish(C.matrix_msg(np.zeros((4, 4))))
    time.sleep(0.5)


def test_target_override_moves_the_end_point(planner):
    client, _ = planner
    target = PointStamped()
    target.point.x, target.point.y = 0.05, 0.38
    client.pub_target.publish(target)
    time.sleep(0.5)
    stamp = request(client)
    st = status_for(client, stamp)
    assert st.level == DiagnosticStatus.OK, st.message
    _, q, _ = C.trajectory_arrays(latest(client, "predicted_mean", stamp))
    np.testing.assert_allclose(ARM.hand_np(q[-1]), [0.05, 0.38], atol=1e-6)
    target.point.x, target.point.y = 0.0, 0.4
    client.pub_target.publish(target)
    time.sleep(0.5)


def test_burst_latest_wins(planner):
    client, _ = planner
    stamps = [request(client, q=Q0 + np.deg2rad([i * 0.5, -i * 0.5])) for i in range(6)]
    statuses = [status_for(client, s, timeout=120) for s in stamps]
    levels = [s.level for s in statuses]
    assert levels[-1] == DiagnosticStatus.OK
    assert all(lv in (DiagnosticStatus.OK, DiagnosticStatus.WARN) for lv in levels), \
        [s.message for s in statuses]
    superseded = [s for s in statuses if s.level == DiagnosticStatus.WARN]
    assert superseded and all(s.message == "superseded" for s in superseded)
    latest(client, "muscle_commands", stamps[-1])


BAD_REQUESTS = [
    (dict(names=("shoulder",), q=[0.1]), "initial_state.name"),
    (dict(names=("shoulder", "wrist")), "initial_state.name"),
    (dict(names=("shoulder", "shoulder")), "duplicates"),
    (dict(q=[float("nan"), 1.0]), "initial_state.position"),
    (dict(q=[0.1, float("inf")]), "initial_state.position"),
    (dict(dq=[0.0, float("nan")]), "initial_state.velocity"),
    (dict(dq=[0.0]), "initial_state.velocity"),
]


@pytest.mark.parametrize("kw,field", BAD_REQUESTS)
def test_bad_request_gets_error_and_no_plan(planner, kw, field):
    client, _ = planner
    n_before = len(client.messages("muscle_commands"))
    stamp = request(client, **kw)
    st = status_for(client, stamp, timeout=10)
    assert st.level == DiagnosticStatus.ERROR and field in st.message
    time.sleep(0.2)
    assert len(client.messages("muscle_commands")) == n_before


@pytest.mark.parametrize("P,field", [
    (np.array([[1e-3, 1e-4, 0, 0], [0, 1e-3, 0, 0], [0, 0, 1e-3, 0], [0, 0, 0, 1e-3]]), "not symmetric"),
    (np.diag([1e-3, -1e-2, 0, 0]), "not positive semi-definite"),
    (np.full((3, 3), 0.0), "initial_covariance"),
])
def test_bad_covariance_is_refused_and_default_kept(planner, P, field):
    client, _ = planner
    n = len(client.messages("plan_status"))
    client.pub_cov.publish(C.matrix_msg(P))
    assert client.wait_for(lambda: any(field in s.message for s in client.messages("plan_status")[n:]), 10)
    stamp = request(client)
    assert status_for(client, stamp).level == DiagnosticStatus.OK
    cov, _ = C.covariance_series_arrays(latest(client, "predicted_covariance", stamp))
    np.testing.assert_allclose(cov[0], np.zeros((4, 4)))


def test_target_outside_reach_is_refused(planner):
    client, _ = planner
    n = len(client.messages("plan_status"))
    target = PointStamped()
    target.point.x, target.point.y = 0.0, 0.9
    client.pub_target.publish(target)
    assert client.wait_for(lambda: any("outside the arm's reach" in s.message
                                       for s in client.messages("plan_status")[n:]), 10)
    stamp = request(client)
    assert status_for(client, stamp).level == DiagnosticStatus.OK


def _set(client, **values):
    from rclpy.parameter_client import AsyncParameterClient

    pc = AsyncParameterClient(client.node, "sooc_planner")
    assert pc.wait_for_services(10.0)
    fut = pc.set_parameters([Parameter(k.replace("__", "."), value=v) for k, v in values.items()])
    assert client.wait_for(fut.done, 10)
    return fut.result().results


def test_invalid_parameter_is_refused_with_reason(planner):
    client, _ = planner
    res = _set(client, task__N=-5)
    assert not res[0].successful and "task.N" in res[0].reason
    res = _set(client, propagation="magic")
    assert not res[0].successful and "propagation" in res[0].reason
    res = _set(client, task__u_min=2.0)
    assert not res[0].successful and "u_min" in res[0].reason
    from sooc_ros.nodes.planner import CORES

    res = _set(client, solver__threads=CORES + 1)  # more threads than cores
    assert not res[0].successful and "solver.threads" in res[0].reason and f"Max: {CORES}" in res[0].reason
    res = _set(client, task__P0=[-1.0] + [0.0] * 15)  # not positive semi-definite
    assert not res[0].successful and "task.P0" in res[0].reason, res[0].reason
    assert "initial_covariance" not in res[0].reason
    assert _set(client, max_solve_time=30)[0].successful  # an integer for a double: 30.0
    assert _set(client, task__sigma=[1, 1])[0].successful and _set(client, task__sigma=[0.5, 0.5])[0].successful
    assert _set(client, max_solve_time=20.0)[0].successful


@pytest.mark.parametrize("param,category", [("solver__max_iter", "ITERATION_LIMIT"),
                                            ("max_solve_time", "TIMEOUT")])
def test_solver_fault_keeps_last_good_plan(planner, param, category):
    client, _ = planner
    good = request(client)
    assert status_for(client, good).level == DiagnosticStatus.OK
    assert _set(client, **{param: 2 if param == "solver__max_iter" else 0.002})[0].successful
    old = {"solver__max_iter": "500", "max_solve_time": "20.0"}[param]
    new = {"solver__max_iter": "2", "max_solve_time": "0.002"}[param]
    n_u = len(client.messages("muscle_commands"))
    bad = request(client, q=Q0 + np.deg2rad([3.0, -3.0]))
    st = status_for(client, bad, timeout=120)
    assert st.level == DiagnosticStatus.ERROR and category in st.message, st.message
    # the rebuild this change caused is logged with its reason
    assert client.out.wait_for(f"building the arm6 NLP ({param.replace('__', '.')} {old} -> {new})", 10), \
        client.out.text()[-2000:]
    assert len(client.messages("muscle_commands")) == n_u
    assert _set(client, **{param: 500 if param == "solver__max_iter" else 20.0})[0].successful
    # a late joiner still gets the last good plan (transient local)
    late = Client("late_joiner")
    late.subscribe(JointTrajectory, "muscle_commands", qos_latched(1))
    assert late.wait_for(lambda: bool(late.messages("muscle_commands")), 10)
    assert C.stamp_tuple(late.messages("muscle_commands")[-1].header.stamp) == good
    late.close()
    again = request(client)
    assert status_for(client, again, timeout=120).level == DiagnosticStatus.OK


def test_the_planner_reads_measured_states_only_in_replanning_mode(planner):
    """With replan false the planner has no subscription on simulated/joint_states (nothing a
    simulator's stream must be delivered to); setting replan true subscribes."""
    client, _ = planner
    topic = "/simulated/joint_states"
    time.sleep(0.5)  # (discovery: a subscription made at start would be seen by now)
    assert client.node.count_subscribers(topic) == 0
    assert _set(client, replan=True)[0].successful
    assert client.wait_for(lambda: client.node.count_subscribers(topic) >= 1, 20)
    assert _set(client, replan=False)[0].successful


def test_a_namespaced_planner_started_as_its_launch_file_does_answers_every_request():
    """planner.launch.py with namespace:=arm1 runs `planner_node --ros-args -r __node:=sooc_planner
    -r __ns:=/arm1 --params-file <share>/config/planner.yaml` (the real ros2 launch's command line):
    every topic under /arm1, and 20 requests 0.3 s apart each answered (one such run once left a
    request unanswered for 22 s on a loaded machine)."""
    import ast
    from pathlib import Path

    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory("sooc_ros"))
    tree = ast.parse((share / "launch" / "planner.launch.py").read_text())
    node = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "Node")
    kw = {k.arg: k.value for k in node.keywords}
    assert kw["name"].value == "sooc_planner" and ast.unparse(kw["namespace"]) == "LaunchConfiguration('namespace')"
    proc = start_executable("planner_node", share / "config" / "planner.yaml",
                            ros_args=["-r", "__node:=sooc_planner", "-r", "__ns:=/arm1"])
    c = Client("arm1_probe")
    try:
        c.subscribe(DiagnosticStatus, "/arm1/plan_status", qos_latched(10))
        pub = c.node.create_publisher(JointState, "/arm1/initial_state", qos_reliable(10))
        assert c.wait_for_subscriber(pub, 120), stop(proc)
        assert c.wait_for(lambda: ("sooc_planner", "/arm1") in c.node.get_node_names_and_namespaces(), 10)
        waited = []
        for i in range(20):
            msg = JointState(name=["shoulder", "elbow"], position=[0.0625 + 0.01 * (i % 3), 1.26],
                             velocity=[0.0, 0.0])
            msg.header.stamp.sec = 500 + i
            key = C.stamp_str((500 + i, 0))
            t0 = time.time()
            pub.publish(msg)
            # the first request builds the NLP; a lost sample is repaired at the 3 s heartbeat
            assert c.wait_for(lambda: any(C.diagnostic_values(s).get("request_stamp") == key
                                          for s in c.messages("/arm1/plan_status")), 120 if i == 0 else 10), \
                (i, waited)
            waited.append(time.time() - t0)
            time.sleep(0.3)
        # the planner's own topics (this module's root-namespace planner and clients share the graph)
        own = {t for t, _ in c.node.get_publisher_names_and_types_by_node("sooc_planner", "/arm1")}
        own |= {t for t, _ in c.node.get_subscriber_names_and_types_by_node("sooc_planner", "/arm1")}
        assert {"/arm1/plan", "/arm1/muscle_commands", "/arm1/predicted_mean", "/arm1/initial_state"} <= own
        assert not [t for t in own if not t.startswith("/arm1/") and t not in ("/rosout", "/parameter_events", "/diagnostics")], own
    finally:
        c.close()
        stop(proc)
