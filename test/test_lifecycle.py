"""The planner and the plant simulator as managed (lifecycle) nodes, over DDS with the lifecycle
services `ros2 lifecycle` calls (lifecycle_msgs ChangeState / GetState): with autostart false a
node waits unconfigured; configure builds (the planner: its NLP), activate serves, deactivate
refuses, cleanup frees what configure made, configure again serves again, shutdown finalizes; the
plain start (autostart, the default) is active at once."""
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.msg import Log
from rclpy.action import ActionClient
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosutil import Client, start_executable, stop
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from sooc_ros.models.tasks import load_arm
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.planner import qos_latched, qos_reliable

Q0 = load_arm("arm6.yaml").inverse_kinematics([0.0, 0.2])
NS = "/managed"
PLANNER = f"{NS}/sooc_planner"


def _call(client, srv, request, timeout=180.0):
    fut = srv.call_async(request)
    assert client.wait_for(fut.done, timeout), f"no answer from {srv.srv_name}"
    return fut.result()


def _state(client, name) -> str:
    """The node's lifecycle state. GetState is asked again if no answer came in 10 s (three
    tries): a service found by wait_for_service may not have matched the client's response
    reader yet, and a response sent before that match is lost (Fast DDS; a clean CI run lost
    one under load); asking again changes nothing."""
    srv = client.lifecycle[name][1]
    for _ in range(2):
        fut = srv.call_async(GetState.Request())
        if client.wait_for(fut.done, 10):
            return fut.result().current_state.label
    return _call(client, srv, GetState.Request(), 10).current_state.label


def _transition(client, name, label) -> bool:
    req = ChangeState.Request()
    req.transition = Transition(label=label)
    return _call(client, client.lifecycle[name][0], req).success


def _lifecycle(client, name):
    change = client.node.create_client(ChangeState, f"{name}/change_state")
    get = client.node.create_client(GetState, f"{name}/get_state")
    assert change.wait_for_service(timeout_sec=60) and get.wait_for_service(timeout_sec=60)
    client.lifecycle[name] = (change, get)


@pytest.fixture(scope="module")
def managed(tmp_path_factory):
    path = tmp_path_factory.mktemp("lifecycle") / "p.yaml"
    path.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {
        "autostart": False, "task": {"N": 20}}}}))
    proc = start_executable("planner_node", path, ros_args=["-r", f"__ns:={NS}"])
    client = Client("lifecycle_test_client")
    client.lifecycle = {}
    client.subscribe(DiagnosticStatus, f"{NS}/plan_status", qos_latched(10))
    client.subscribe(JointTrajectory, f"{NS}/muscle_commands", qos_latched(1))
    client.subscribe(Log, "/rosout", QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                                                durability=DurabilityPolicy.TRANSIENT_LOCAL))
    client.pub_state = client.node.create_publisher(JointState, f"{NS}/initial_state", qos_reliable(10))
    _lifecycle(client, PLANNER)
    yield client, proc
    client.close()
    out = stop(proc, 15)
    assert "Traceback" not in out, out


def _request(client, sec, q=Q0):
    msg = JointState(name=["shoulder", "elbow"], position=[float(v) for v in q], velocity=[0.0, 0.0])
    msg.header.stamp.sec = sec
    client.pub_state.publish(msg)
    return C.stamp_str((sec, 0))


def _answered(client, key, timeout):
    return client.wait_for(lambda: any(C.diagnostic_values(s).get("request_stamp") == key
                                       for s in client.messages(f"{NS}/plan_status")), timeout)


def _logged(client, *words):
    return any(all(w in m.msg for w in words) and m.name.endswith("sooc_planner")
               for m in client.messages("/rosout"))


def _own_topics(client):
    node = client.node
    # the graph lists a node once its discovery data arrives, which may be after its services
    # answer: until then the by-node queries raise NodeNameNonExistentError
    assert client.wait_for(lambda: ("sooc_planner", NS) in node.get_node_names_and_namespaces(), 30)
    return {t for t, _ in node.get_publisher_names_and_types_by_node("sooc_planner", NS)} | \
        {t for t, _ in node.get_subscriber_names_and_types_by_node("sooc_planner", NS)}


def _get_plan(client, sec):
    from sooc_interfaces.srv import GetPlan

    cli = client.node.create_client(GetPlan, f"{NS}/get_plan")
    assert cli.wait_for_service(timeout_sec=30)
    req = GetPlan.Request()
    req.initial_state = JointState(name=["shoulder", "elbow"], position=[float(v) for v in Q0])
    req.initial_state.header.stamp.sec = sec
    resp = _call(client, cli, req)
    client.node.destroy_client(cli)
    return resp


def test_a_managed_planner_goes_through_its_lifecycle_and_serves_only_while_active(managed):
    from sooc_interfaces.action import PlanMotion
    from sooc_interfaces.msg import PlanStatus

    client, proc = managed
    # unconfigured: parameters there (and settable), nothing planned, no planning topics
    assert _state(client, PLANNER) == "unconfigured"
    assert f"{NS}/muscle_commands" not in _own_topics(client)
    assert f"{NS}/initial_state" not in _own_topics(client)
    # configure: the NLP is built before it answers (a first build compiles: minutes on a cold cache)
    assert _transition(client, PLANNER, "configure")
    assert _state(client, PLANNER) == "inactive"
    assert _logged(client, "NLP built") or client.wait_for(lambda: _logged(client, "NLP built"), 10), \
        [m.msg for m in client.messages("/rosout")][-10:]
    assert {f"{NS}/muscle_commands", f"{NS}/initial_state", f"{NS}/plan"} <= _own_topics(client)
    # inactive: a topic request is refused in the log, get_plan answers INACTIVE, a goal is rejected
    assert client.wait_for_subscriber(client.pub_state)
    key = _request(client, 11)
    assert client.wait_for(lambda: _logged(client, key, "INACTIVE"), 10)
    assert not _answered(client, key, 1.0)
    resp = _get_plan(client, 12)
    assert resp.error_code == PlanStatus.INACTIVE and "activate" in resp.error_msg
    action = ActionClient(client.node, PlanMotion, f"{NS}/plan_motion")
    assert action.wait_for_server(timeout_sec=30)
    goal = PlanMotion.Goal()
    goal.initial_state = JointState(name=["shoulder", "elbow"], position=[float(v) for v in Q0])
    fut = action.send_goal_async(goal)
    assert client.wait_for(fut.done, 30) and not fut.result().accepted
    # activate: requests planned; the first is quick (the NLP was built by configure)
    assert _transition(client, PLANNER, "activate") and _state(client, PLANNER) == "active"
    key = _request(client, 13)
    assert _answered(client, key, 60)
    assert _get_plan(client, 14).error_code == PlanStatus.NONE
    # deactivate: refused again, and nothing is published
    assert _transition(client, PLANNER, "deactivate") and _state(client, PLANNER) == "inactive"
    before = len(client.messages(f"{NS}/muscle_commands"))
    key = _request(client, 15)
    assert client.wait_for(lambda: _logged(client, key, "INACTIVE"), 10)
    assert not _answered(client, key, 1.0) and len(client.messages(f"{NS}/muscle_commands")) == before
    # cleanup: what configure made is gone (topics, action, service), the node is unconfigured
    assert _transition(client, PLANNER, "cleanup") and _state(client, PLANNER) == "unconfigured"
    assert client.wait_for(lambda: f"{NS}/muscle_commands" not in _own_topics(client)
                           and f"{NS}/initial_state" not in _own_topics(client), 10), _own_topics(client)
    assert client.wait_for(lambda: not client.node.get_service_names_and_types_by_node("sooc_planner", NS)
                           or f"{NS}/get_plan" not in dict(client.node.get_service_names_and_types_by_node(
                               "sooc_planner", NS)), 10)
    # configure again with a changed parameter (the compile cache: no compile), activate, serve
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    setp = client.node.create_client(SetParameters, f"{PLANNER}/set_parameters")
    assert setp.wait_for_service(timeout_sec=30)
    req = SetParameters.Request()
    req.parameters = [Parameter("task.q_var", value=5000.0).to_parameter_msg()]
    assert _call(client, setp, req, 30).results[0].successful
    assert _transition(client, PLANNER, "configure") and _transition(client, PLANNER, "activate")
    key = _request(client, 16)
    assert _answered(client, key, 60)
    st = [s for s in client.messages(f"{NS}/plan_status") if C.diagnostic_values(s).get("request_stamp") == key][-1]
    assert st.level == DiagnosticStatus.OK, st.message
    # shutdown: finalized, the process still answers its lifecycle service, then stops on SIGINT
    assert _transition(client, PLANNER, "shutdown") and _state(client, PLANNER) == "finalized"
    assert proc.poll() is None
    action.destroy()


def test_the_plain_start_is_active_at_once_and_a_failed_configure_keeps_the_node_unconfigured(tmp_path):
    """autostart (the default): active without a transition. A managed planner whose configure
    fails (here: a task file that does not load) says why, stays unconfigured and configures once
    the parameter is right."""
    client = Client("lifecycle_plain_client")
    client.lifecycle = {}
    procs = []
    try:
        procs.append(start_executable("planner_node", ros_args=["-r", "__ns:=/plain"]))
        _lifecycle(client, "/plain/sooc_planner")
        assert _state(client, "/plain/sooc_planner") == "active"
        bad = tmp_path / "p.yaml"
        bad.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {
            "autostart": False, "task": {"N": 20, "P0": [1.0, 2.0, 3.0]}}}}))  # the arm's n is 4
        procs.append(start_executable("planner_node", bad, ros_args=["-r", "__ns:=/bad"]))
        name = "/bad/sooc_planner"
        _lifecycle(client, name)
        assert _state(client, name) == "unconfigured"
        assert not _transition(client, name, "configure") and _state(client, name) == "unconfigured"
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        setp = client.node.create_client(SetParameters, f"{name}/set_parameters")
        assert setp.wait_for_service(timeout_sec=30)
        req = SetParameters.Request()
        req.parameters = [Parameter("task.P0", value=[0.0]).to_parameter_msg()]
        assert _call(client, setp, req, 30).results[0].successful
        assert _transition(client, name, "configure") and _state(client, name) == "inactive"
    finally:
        client.close()
        outs = [stop(p, 15) for p in procs]
    assert all("Traceback" not in o for o in outs), outs
    assert "configure failed: task.P0 must have shape (4, 4)" in outs[1], outs[1]


def test_a_managed_simulator_runs_batches_only_while_active(tmp_path):
    """The plant simulator, managed: inactive it simulates nothing of a plan it receives; active,
    the next plan gets its batch summary; cleanup removes its topics."""
    from sooc_ros.nodes.planner import PlannerNode  # noqa: F401 - the plan published by a planner

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {
        "autostart": False, "trials": 5}},
        "/**/sooc_planner": {"ros__parameters": {"task": {"N": 20}}}}))
    ns = "/managed_sim"
    sim = start_executable("plant_simulator_node", path, ros_args=["-r", f"__ns:={ns}"])
    planner = start_executable("planner_node", path, ros_args=["-r", f"__ns:={ns}"])
    client = Client("lifecycle_sim_client")
    client.lifecycle = {}
    try:
        client.subscribe(DiagnosticStatus, f"{ns}/simulated/summary", qos_latched(10))
        client.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
        pub = client.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
        _lifecycle(client, f"{ns}/sooc_plant_simulator")
        name = f"{ns}/sooc_plant_simulator"
        assert _state(client, name) == "unconfigured"
        assert _transition(client, name, "configure") and _state(client, name) == "inactive"
        assert client.wait_for_subscriber(pub, 60)

        def plan(sec):
            msg = JointState(name=["shoulder", "elbow"], position=[float(v) for v in Q0], velocity=[0.0, 0.0])
            msg.header.stamp.sec = sec
            pub.publish(msg)
            key = C.stamp_str((sec, 0))
            assert client.wait_for(lambda: any(C.diagnostic_values(s).get("request_stamp") == key
                                               for s in client.messages(f"{ns}/plan_status")), 180)
            return key

        def simulated(key, timeout):
            return client.wait_for(lambda: any(C.diagnostic_values(s).get("plan_stamp") == key
                                               for s in client.messages(f"{ns}/simulated/summary")), timeout)

        key = plan(21)
        assert not simulated(key, 3.0)  # inactive: the plan is not run
        assert _transition(client, name, "activate")
        key = plan(22)
        assert simulated(key, 60)
        assert _transition(client, name, "deactivate") and _transition(client, name, "cleanup")
        topics = lambda: {t for t, _ in client.node.get_subscriber_names_and_types_by_node(  # noqa: E731
            "sooc_plant_simulator", ns)}
        assert client.wait_for(lambda: f"{ns}/muscle_commands" not in topics(), 10), topics()
    finally:
        client.close()
        outs = [stop(p, 15) for p in (sim, planner)]
    assert all("Traceback" not in o for o in outs), outs


def test_with_autostart_what_configure_starts_is_served_and_published_before_activate():
    """A request taken, and a message published, by a worker that configure started, before
    activate has run: with autostart neither is refused or dropped (the planner's first request,
    sent as soon as its initial_state reader matched, once got no answer); without autostart the
    same node is inactive then and publishes nothing."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from sooc_ros.nodes.managed import SUCCESS, ManagedNode

    class Probe(ManagedNode):
        def __init__(self, name, **kw):
            super().__init__(name, **kw)
            self.start()

        def make(self):
            self.pub = self.publisher(String, "lifecycle_probe_out", qos_latched(5))
            self.seen_serving = self.serving
            self.pub.publish(String(data="from configure"))

    if not rclpy.ok():
        rclpy.init()
    client = Client("lifecycle_probe_client")
    client.subscribe(String, "lifecycle_probe_out", qos_latched(5))
    try:
        plain = Probe("lifecycle_probe_plain")
        assert plain.seen_serving and plain.serving
        ex = SingleThreadedExecutor()
        ex.add_node(plain)
        assert client.wait_for(lambda: (ex.spin_once(timeout_sec=0.01), bool(client.messages("lifecycle_probe_out")))[1], 10)
        plain.destroy_node()
        client.inbox["lifecycle_probe_out"].clear()
        managed = Probe("lifecycle_probe_managed", parameter_overrides=[Parameter("autostart", value=False)])
        assert managed.trigger_configure() == SUCCESS and not managed.seen_serving
        time.sleep(1.0)
        assert not client.messages("lifecycle_probe_out") and not managed.serving
        assert managed.trigger_activate() == SUCCESS and managed.serving
        managed.pub.publish(String(data="active"))
        assert client.wait_for(lambda: [m.data for m in client.messages("lifecycle_probe_out")] == ["active"], 10)
        managed.destroy_node()
        ex.shutdown()
    finally:
        client.close()
