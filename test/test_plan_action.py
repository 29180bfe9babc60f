"""The planner's action plan_motion (sooc_interfaces/action/PlanMotion), its service get_plan and
its typed Plan, over DDS with rclpy's ActionClient and a service client: feedback while it
solves, a result equal to the topic path's plan, cancel between iterations, a newer goal
preempting a running one, calls in the latest-wins queue; the typed plan on the
`plan` topic decodes in an independent reader (rosbags) from a recorded bag."""
from __future__ import annotations

import subprocess
import time

import numpy as np
from procutil import sooc_exe
import pytest
import yaml
from action_msgs.msg import GoalStatus
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import Log
from rclpy.action import ActionClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import Client, start_executable, stop
from sensor_msgs.msg import JointState

from sooc_ros.models.tasks import load_arm
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.planner import qos_latched, qos_reliable
from sooc_interfaces.msg import PlanStatus

N = 200  # a cold solve of ~0.1-0.2 s: long enough to cancel and preempt between its iterations
Q0 = load_arm("arm6.yaml").inverse_kinematics([0.0, 0.2])
NS = "/action"


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    from sooc_interfaces.action import PlanMotion
    from sooc_interfaces.msg import Plan

    path = tmp_path_factory.mktemp("action") / "p.yaml"
    # cold solves (no warm start): the action's plan and the topic path's are the same computation
    path.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {
        "task": {"N": N}, "warm_start": False, "solver": {"threads": 1}}}}))
    proc = start_executable("planner_node", path, ros_args=["-r", f"__ns:={NS}"])
    client = Client("action_test_client")
    client.subscribe(DiagnosticStatus, f"{NS}/plan_status", qos_latched(10))
    client.subscribe(Plan, f"{NS}/plan", qos_latched(1))
    # the node's log as ROS carries it (every node publishes its log lines on /rosout)
    client.subscribe(Log, "/rosout", QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                                durability=DurabilityPolicy.TRANSIENT_LOCAL))
    client.pub_state = client.node.create_publisher(JointState, f"{NS}/initial_state", qos_reliable(10))
    client.action = ActionClient(client.node, PlanMotion, f"{NS}/plan_motion")
    assert client.action.wait_for_server(timeout_sec=60), stop(proc)
    assert client.wait_for_subscriber(client.pub_state), stop(proc)
    yield client, PlanMotion
    client.close()
    out = stop(proc)
    assert "Traceback" not in out, out


def _goal(PlanMotion, sec: int, q=Q0):
    g = PlanMotion.Goal()
    g.initial_state = JointState(name=["shoulder", "elbow"], position=[float(v) for v in q])
    g.initial_state.header.stamp.sec = sec
    return g


def _send(client, goal, feedback: list):
    # asked again once after 30 s without an answer: Fast DDS loses a goal response sent before the
    # client's response reader matched (a clean CI run's one failure; test_lifecycle does the same)
    for _ in range(2):
        fut = client.action.send_goal_async(goal, feedback_callback=lambda m: feedback.append((time.monotonic(), m.feedback)))
        if client.wait_for(fut.done, 30):
            break
    assert fut.done(), "no answer to the goal in 2 x 30 s"
    handle = fut.result()
    assert handle.accepted
    return handle, handle.get_result_async()


def test_a_goal_gets_feedback_and_the_topic_paths_plan(planner):
    client, PlanMotion = planner
    feedback = []
    handle, result = _send(client, _goal(PlanMotion, 11), feedback)
    assert client.wait_for(result.done, 180)
    res = result.result()
    assert res.status == GoalStatus.STATUS_SUCCEEDED, res.result.status.message
    plan = C.plan_arrays(res.result.plan)
    assert res.result.status.error_code == PlanStatus.NONE and res.result.plan.model == "arm6"
    assert (res.result.error_code, res.result.error_msg, res.result.status.error_msg) == (PlanStatus.NONE, "", "")
    assert plan["controls"].shape == (N, 6) and plan["covariance"].shape == (N + 1, 4, 4)
    assert set(res.result.plan.output_names) == {"stiffness", "hand_stiffness"}
    assert plan["outputs"]["hand_stiffness"].shape == (N + 1, 2, 2)
    assert len(feedback) >= 1 and feedback[-1][1].method in ("riccati_ipm", "ipopt", "newton")
    its = [f.iteration for _, f in feedback]
    assert its == sorted(its) and feedback[-1][1].primal_infeasibility < 1e-6
    # the same request on the topic path: the same plan (cold solves), status and typed plan
    msg = JointState(name=["shoulder", "elbow"], position=[float(v) for v in Q0])
    msg.header.stamp.sec = 12
    client.pub_state.publish(msg)
    key = C.stamp_str((12, 0))

    def status():
        return [s for s in client.messages(f"{NS}/plan_status") if C.diagnostic_values(s).get("request_stamp") == key]
    assert client.wait_for(lambda: bool(status()), 120)
    topic_cost = float(C.diagnostic_values(status()[-1])["cost"])
    assert abs(res.result.plan.cost - topic_cost) <= 1e-8 * abs(topic_cost)
    assert client.wait_for(lambda: any(C.stamp_tuple(p.header.stamp) == (12, 0) for p in client.messages(f"{NS}/plan")), 10)
    typed = next(p for p in client.messages(f"{NS}/plan") if C.stamp_tuple(p.header.stamp) == (12, 0))
    np.testing.assert_allclose(C.plan_arrays(typed)["controls"], plan["controls"], atol=1e-9)


def test_cancel_stops_the_solve_between_iterations(planner):
    client, PlanMotion = planner
    feedback = []
    handle, result = _send(client, _goal(PlanMotion, 21, Q0 + np.deg2rad([2.0, -2.0])), feedback)
    assert client.wait_for(lambda: bool(feedback), 60)  # solving
    t0 = time.monotonic()
    cancel = handle.cancel_goal_async()
    assert client.wait_for(result.done, 10)
    waited = time.monotonic() - t0
    res = result.result()
    assert res.status == GoalStatus.STATUS_CANCELED, (res.status, res.result.status.message)
    assert res.result.status.error_code == res.result.error_code == PlanStatus.CANCELED and waited < 0.5, waited
    assert res.result.error_msg.startswith("CANCELED")
    assert client.wait_for(cancel.done, 5) and len(res.result.plan.controls) == 0


def test_a_newer_goal_preempts_the_running_one(planner):
    client, PlanMotion = planner
    first, second = [], []
    h1, r1 = _send(client, _goal(PlanMotion, 31, Q0 + np.deg2rad([3.0, -1.0])), first)
    assert client.wait_for(lambda: bool(first), 60)
    h2, r2 = _send(client, _goal(PlanMotion, 32), second)
    assert client.wait_for(r1.done, 10) and client.wait_for(r2.done, 120)
    a, b = r1.result(), r2.result()
    assert a.status == GoalStatus.STATUS_ABORTED and "preempted" in a.result.status.message, a.result.status.message
    assert a.result.error_code == a.result.status.error_code == PlanStatus.PREEMPTED, a.result.error_code
    assert b.status == GoalStatus.STATUS_SUCCEEDED and b.result.error_code == PlanStatus.NONE
    # a target of the wrong size is refused, not padded or cut (issue 43 item 3)
    for sec, target in ((34, [0.1]), (36, [0.0, 0.4, 0.0, 0.0])):
        g = _goal(PlanMotion, sec)
        g.target = target
        _, rt = _send(client, g, [])
        assert client.wait_for(rt.done, 30)
        res = rt.result()
        assert res.status == GoalStatus.STATUS_ABORTED and "target must be a point (x, y, z)" in res.result.status.message
        assert res.result.error_code == PlanStatus.INVALID_TARGET and res.result.error_msg == res.result.status.message
    # an invalid goal is refused with the field named, the server stays up
    bad, rb = _send(client, _goal(PlanMotion, 33, [0.0, 9.0]), [])
    assert client.wait_for(rb.done, 30)
    res = rb.result()
    assert res.status == GoalStatus.STATUS_ABORTED and res.result.error_code == PlanStatus.INVALID_STATE
    assert "initial_state.position" in res.result.status.message


def test_refusals_cancels_and_preemptions_are_logged_with_the_stamp(planner):
    """What is not a plan goes to the node's log (on /rosout) with the request's stamp: a refused
    goal, a refused topic request and a refused get_plan call at WARN, a cancel and a preemption
    at INFO (issue 43 item 7)."""
    from sooc_interfaces.srv import GetPlan

    client, PlanMotion = planner
    bad = _goal(PlanMotion, 41)
    bad.initial_state.name = ["shoulder", "knee"]
    _, rb = _send(client, bad, [])
    msg = JointState(name=["shoulder"], position=[0.1])
    msg.header.stamp.sec = 42
    client.pub_state.publish(msg)
    srv = client.node.create_client(GetPlan, f"{NS}/get_plan")
    assert srv.wait_for_service(timeout_sec=30)
    req = GetPlan.Request()
    req.initial_state = JointState(name=["shoulder", "elbow"], position=[0.1, float("nan")])
    req.initial_state.header.stamp.sec = 43
    call = srv.call_async(req)
    feedback = []
    h, rc = _send(client, _goal(PlanMotion, 44, Q0 + np.deg2rad([2.5, -2.0])), feedback)
    assert client.wait_for(lambda: bool(feedback), 60)
    h.cancel_goal_async()
    first = []
    _, r1 = _send(client, _goal(PlanMotion, 45, Q0 + np.deg2rad([3.0, -1.5])), first)
    assert client.wait_for(lambda: bool(first), 60)
    _, r2 = _send(client, _goal(PlanMotion, 46), [])
    assert all(client.wait_for(f.done, 120) for f in (rb, call, rc, r1, r2))

    def logged(level, *words):
        return any(m.level == level and all(w in m.msg for w in words) and m.name.endswith("sooc_planner")
                   for m in client.messages("/rosout"))
    assert client.wait_for(lambda: logged(Log.WARN, "41.000000000", "INVALID_STATE"), 10), \
        [m.msg for m in client.messages("/rosout")][-20:]
    assert logged(Log.WARN, "42.000000000", "INVALID_STATE") and logged(Log.WARN, "43.000000000", "INVALID_STATE")
    assert logged(Log.INFO, "44.000000000", "canceled")
    assert logged(Log.INFO, "45.000000000", "preempted")
    assert not logged(Log.WARN, "46.000000000")  # its plan is logged at INFO as a plan


def test_get_plan_answers_with_the_plan_and_waits_in_the_latest_wins_queue(planner):
    """The service get_plan: the same plan as the action's for the same request (cold solves, cost
    to 1e-8); two calls made while a goal solves: the first is superseded by the second (SUPERSEDED,
    no plan), the second and the goal are answered; an invalid call answers INVALID_REQUEST."""
    from sooc_interfaces.srv import GetPlan

    client, PlanMotion = planner
    cli = client.node.create_client(GetPlan, f"{NS}/get_plan")
    assert cli.wait_for_service(timeout_sec=30)

    def request(sec, q=Q0):
        r = GetPlan.Request()
        r.initial_state = _goal(PlanMotion, sec, q).initial_state
        return r

    q = Q0 + np.deg2rad([1.0, 1.0])
    call = cli.call_async(request(61, q))
    assert client.wait_for(call.done, 120)
    got = call.result()
    assert got.status.error_code == got.error_code == PlanStatus.NONE and len(got.plan.controls) > 0, got.status.message
    _, result = _send(client, _goal(PlanMotion, 62, q), [])
    assert client.wait_for(result.done, 120)
    assert got.plan.cost == pytest.approx(result.result().result.plan.cost, rel=1e-8)
    assert (got.plan.header.stamp.sec, got.status.request_stamp.sec) == (61, 61)

    feedback = []
    _, running = _send(client, _goal(PlanMotion, 63, Q0 + np.deg2rad([-2.0, 2.0])), feedback)
    assert client.wait_for(lambda: bool(feedback), 60)  # solving
    first, second = cli.call_async(request(64)), cli.call_async(request(65, q))
    assert client.wait_for(first.done, 60) and client.wait_for(second.done, 120)
    assert first.result().error_code == PlanStatus.SUPERSEDED and len(first.result().plan.controls) == 0
    assert second.result().error_code == PlanStatus.NONE and second.result().plan.header.stamp.sec == 65
    assert client.wait_for(running.done, 60) and running.result().status == GoalStatus.STATUS_SUCCEEDED

    bad = cli.call_async(request(66, [0.0, 9.0]))
    assert client.wait_for(bad.done, 30)
    assert bad.result().error_code == PlanStatus.INVALID_STATE and "initial_state.position" in bad.result().error_msg
    client.node.destroy_client(cli)


def test_goals_and_calls_with_a_covariance_are_planned_and_checked(planner):
    """A goal's and a get_plan call's covariance is n x n row-major (issue 42 item 3: every one
    was refused as shape (16,)): 1e-4 I is planned, and its predicted initial covariance is that
    matrix; an asymmetric, a NaN and a 15-value one are refused naming the field and the bound;
    a parameter set of task.P0 and replan_measurement_covariance in the same 16-value form is
    taken, and a wrong size refused."""
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from sooc_interfaces.srv import GetPlan

    client, PlanMotion = planner
    cov = (1e-4 * np.eye(4)).ravel().tolist()
    goal = _goal(PlanMotion, 71)
    goal.covariance = cov
    _, result = _send(client, goal, [])
    assert client.wait_for(result.done, 120)
    res = result.result()
    assert res.status == GoalStatus.STATUS_SUCCEEDED, res.result.status.message
    P = np.asarray(res.result.plan.covariance, float).reshape(-1, 4, 4)
    np.testing.assert_allclose(P[0], 1e-4 * np.eye(4), atol=1e-15)
    cli = client.node.create_client(GetPlan, f"{NS}/get_plan")
    assert cli.wait_for_service(timeout_sec=30)
    asym = np.array(cov).reshape(4, 4)
    asym[0, 1] = 5e-5
    for sec, bad, words in ((72, asym.ravel().tolist(), "symmetric"), (73, [float("nan")] * 16, "NaN"),
                            (74, cov[:15], "initial_covariance")):
        r = GetPlan.Request()
        r.initial_state = _goal(PlanMotion, sec).initial_state
        r.covariance = bad
        call = cli.call_async(r)
        assert client.wait_for(call.done, 60)
        st = call.result().status
        assert st.error_code == call.result().error_code == PlanStatus.INVALID_COVARIANCE and words in st.message, \
            (sec, st.error_code, st.message)
    r = GetPlan.Request()
    r.initial_state = _goal(PlanMotion, 75).initial_state
    r.covariance = cov
    call = cli.call_async(r)
    assert client.wait_for(call.done, 120) and call.result().error_code == PlanStatus.NONE, call.result().status.message
    client.node.destroy_client(cli)
    pc = AsyncParameterClient(client.node, f"{NS}/sooc_planner")
    assert pc.wait_for_services(30.0)
    for name, value, ok in (("task.P0", cov, True), ("replan_measurement_covariance", cov, True),
                            ("replan_measurement_covariance", cov[:15], False), ("task.P0", [0.0], True)):
        fut = pc.set_parameters([Parameter(name, value=value)])
        assert client.wait_for(fut.done, 60)
        got = fut.result().results[0]
        assert got.successful == ok, (name, len(value), got.reason)
        if not ok:
            assert name in got.reason and "16" in got.reason, got.reason


def test_a_late_reader_of_the_latest_status_gets_only_the_newest(planner):
    """plan_status keeps the last 10 statuses for readers that match them by stamp; a reader
    joining late on plan_status/latest (`ros2 topic echo --once`) gets exactly one status, typed:
    the newest, equal to plan_status's newest (request stamp, error code, cost)."""
    client, _ = planner
    for sec in (71, 72):  # two statuses more, one after the other
        msg = JointState(name=["shoulder", "elbow"], position=[float(v) for v in Q0 + 0.01 * (sec - 70)])
        msg.header.stamp.sec = sec
        client.pub_state.publish(msg)
        key = C.stamp_str((sec, 0))
        assert client.wait_for(lambda: any(C.diagnostic_values(s).get("request_stamp") == key
                                           for s in client.messages(f"{NS}/plan_status")), 120)
    assert len(client.messages(f"{NS}/plan_status")) >= 3
    newest = client.messages(f"{NS}/plan_status")[-1]
    late = Client("latest_status_reader")
    try:
        late.subscribe(PlanStatus, f"{NS}/plan_status/latest", qos_latched(10))  # deeper than the writer's 1
        assert late.wait_for(lambda: bool(late.messages(f"{NS}/plan_status/latest")), 30)
        time.sleep(1.0)  # nothing older follows
        got = late.messages(f"{NS}/plan_status/latest")
        assert len(got) == 1, [(C.stamp_str(C.stamp_tuple(g.request_stamp)), g.error_code, g.message) for g in got]
        vals = C.diagnostic_values(newest)
        assert C.stamp_str(C.stamp_tuple(got[0].request_stamp)) == vals["request_stamp"] == C.stamp_str((72, 0))
        assert got[0].error_code == PlanStatus.NONE and vals["error_code"] == "NONE" and got[0].level == PlanStatus.OK
        assert abs(got[0].cost - float(vals["cost"])) <= 1e-12 * abs(got[0].cost) and got[0].model == "arm6"
        assert got[0].solve_time > 0 and got[0].message == newest.message
    finally:
        late.close()


def test_the_typed_plan_is_recorded_and_decodes_in_an_independent_reader(planner, tmp_path):
    """The recorder takes the latched typed plan (its schema from share/sooc_interfaces/msg);
    rosbags decodes it to the values the planner published."""
    import signal

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    client, _ = planner
    assert client.wait_for(lambda: bool(client.messages(f"{NS}/plan")), 30)
    sent = client.messages(f"{NS}/plan")[-1]
    bag = tmp_path / "typed.mcap"
    params = tmp_path / "r.yaml"
    params.write_text(yaml.safe_dump({"/**/sooc_recorder": {"ros__parameters": {
        "output": str(bag), "topics": ["plan"], "flush_interval": 0.1}}}))
    proc = start_executable("recorder_node", params, ros_args=["-r", f"__ns:={NS}"])
    try:
        assert client.wait_for(lambda: bag.exists() and bag.stat().st_size > 2000, 30)
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
    with AnyReader([bag], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        (conn,) = [c for c in reader.connections if c.topic == f"{NS}/plan"]
        assert conn.msgtype == "sooc_interfaces/msg/Plan"
        got = [reader.deserialize(raw, conn.msgtype) for _, _, raw in reader.messages(connections=[conn])]
    assert got and got[-1].model == "arm6" and got[-1].cost == pytest.approx(sent.cost, rel=1e-15)
    np.testing.assert_array_equal(got[-1].covariance, np.asarray(sent.covariance))
    assert list(got[-1].output_names) == list(sent.output_names)
    # and Foxglove's own readers (@mcap/core, @foxglove/rosmsg2-serialization) from the bag's schema
    fox = foxglove_read(bag, f"{NS}/plan")
    assert (fox["schema"], fox["encoding"], fox["message_encoding"]) == ("sooc_interfaces/msg/Plan", "ros2msg", "cdr")
    last = fox["messages"][-1]
    assert last["model"] == "arm6" and last["cost"] == sent.cost and last["iterations"] == sent.iterations
    assert last["header"]["stamp"] == {"sec": sent.header.stamp.sec, "nanosec": sent.header.stamp.nanosec}
    for name in ("t", "controls", "mean", "covariance", "outputs"):
        np.testing.assert_array_equal(last[name], np.asarray(getattr(sent, name)), err_msg=name)
    assert last["output_names"] == list(sent.output_names) and last["state_names"] == list(sent.state_names)


def foxglove_read(bag, topic: str) -> dict:
    """test/foxglove/read_bag.mjs: the topic's messages as Foxglove's readers decode them (node and
    the npm packages, which `make test` installs where npm is; skipped, saying why, without them)."""
    import json
    import shutil
    import subprocess
    from pathlib import Path

    here = Path(__file__).resolve().parent / "foxglove"
    if shutil.which("node") is None or not (here / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("Foxglove's readers need node and `npm ci` in test/foxglove (make test does it where npm is)")
    r = subprocess.run(["node", str(here / "read_bag.mjs"), str(bag), topic], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_simulator_runs_a_typed_plan_once_whichever_way_it_comes(planner, tmp_path):
    """The plant simulator takes the typed plan as it takes the three plan topics: a planner's
    plan (published both ways) gets one batch, and a plan published only as sooc_interfaces/Plan
    gets a batch equal to the one of the same plan on the three topics (same seed), also when
    `sooc replay` publishes it from a bag that holds only the typed plan."""
    from sooc_interfaces.msg import Plan

    client, PlanMotion = planner
    params = tmp_path / "s.yaml"
    params.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {"trials": 20, "seed": 4}}}))
    sim = start_executable("plant_simulator_node", params, ros_args=["-r", f"__ns:={NS}"])
    summaries = f"{NS}/simulated/summary"
    client.subscribe(DiagnosticStatus, summaries, qos_latched(10))
    try:
        assert client.wait_for(lambda: client.node.count_subscribers(f"{NS}/plan") >= 2, 30)  # test + simulator
        handle, result = _send(client, _goal(PlanMotion, 51), [])
        assert client.wait_for(result.done, 120) and result.result().status == GoalStatus.STATUS_SUCCEEDED
        key = C.stamp_str((51, 0))

        def of(k):
            return [s for s in client.messages(summaries) if C.diagnostic_values(s).get("plan_stamp") == k]
        assert client.wait_for(lambda: bool(of(key)), 60)
        time.sleep(1.0)
        assert len(of(key)) == 1 and of(key)[0].level == DiagnosticStatus.OK, [s.message for s in of(key)]
        both = C.diagnostic_values(of(key)[0])
        # the same plan as a typed message only, under another stamp: the same batch (seed 4)
        typed = result.result().result.plan
        typed.header.stamp.sec = 52
        pub = client.node.create_publisher(Plan, f"{NS}/plan", qos_latched(1))
        assert client.wait_for(lambda: pub.get_subscription_count() >= 1, 10)
        pub.publish(typed)
        k2 = C.stamp_str((52, 0))
        assert client.wait_for(lambda: bool(of(k2)), 60)
        only = C.diagnostic_values(of(k2)[0])
        assert of(k2)[0].level == DiagnosticStatus.OK, of(k2)[0].message
        # equal but for the trajectories' time_from_start, which a JointTrajectory rounds to 1 ns
        for k in ("endpoint_std_mc_m", "endpoint_mean_m"):
            np.testing.assert_allclose(yaml.safe_load(only[k]), yaml.safe_load(both[k]), rtol=1e-6)
        # and replayed from a bag (`sooc replay`) that holds only the typed plan: the same batch
        from sooc_ros.bag.qos import offered_qos_yaml
        from sooc_ros.bag.writer import BagWriter

        typed.header.stamp.sec = 53
        bag = tmp_path / "typed_only.mcap"
        w = BagWriter(bag)
        w.add_topic(f"{NS}/plan", "sooc_interfaces/msg/Plan", offered_qos_yaml([qos_latched(1)]))
        w.write_message(f"{NS}/plan", typed, 10**9)
        w.close()
        r = subprocess.run([sooc_exe(), "replay", str(bag)], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stdout + r.stderr
        k3 = C.stamp_str((53, 0))
        assert client.wait_for(lambda: bool(of(k3)), 60)
        replayed = C.diagnostic_values(of(k3)[0])
        for k in ("endpoint_std_mc_m", "endpoint_mean_m"):
            assert yaml.safe_load(replayed[k]) == yaml.safe_load(only[k])
    finally:
        out = stop(sim)
        assert "Traceback" not in out, out


def test_the_interfaces_are_in_the_ament_index_ros2_interface_reads():
    """What `ros2 interface list/show` reads (rosidl_runtime_py through the ament index): the
    package's rosidl_interfaces resource names Plan, PlanStatus, PlanMotion and GetPlan, and each file is
    installed under share/sooc_interfaces."""
    from ament_index_python.packages import get_package_share_directory
    from ament_index_python.resources import get_resource
    from pathlib import Path

    content, _ = get_resource("rosidl_interfaces", "sooc_interfaces")
    names = set(content.split())
    assert {"msg/Plan.msg", "msg/PlanStatus.msg", "action/PlanMotion.action", "srv/GetPlan.srv"} <= names
    share = Path(get_package_share_directory("sooc_interfaces"))
    for name in names:
        assert (share / name).is_file(), name
    text = (share / "action" / "PlanMotion.action").read_text()
    assert text.count("---") == 2 and "Plan plan" in text
    text = (share / "srv" / "GetPlan.srv").read_text()
    assert text.count("---") == 1 and "PlanStatus status" in text


def test_no_interface_comment_is_found_in_its_own_field_line():
    """Issue 43 item 4: `ros2 interface show` cut a nested Plan's `float64 solve_time  # s` to a
    bare `float64` (it looks for the comment's text in the line, and "s" is in solve_time). No
    field line of an installed interface may carry a comment whose text occurs before the '#'."""
    from ament_index_python.packages import get_package_share_directory
    from pathlib import Path

    share = Path(get_package_share_directory("sooc_interfaces"))
    bad = []
    for f in sorted([*share.glob("msg/*.msg"), *share.glob("srv/*.srv"), *share.glob("action/*.action")]):
        for line in f.read_text().splitlines():
            code, sep, comment = line.partition("#")
            if sep and code.strip() and comment.strip() and comment.strip() in code:
                bad.append(f"{f.name}: {line.strip()}")
    assert not bad, bad
