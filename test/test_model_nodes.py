"""planner_node and plant_simulator_node on models other than the arm, over real DDS:
the spider, stiffness1d and the example plug-in (installed from examples/, found by its entry
point) are chosen with `--ros-args -p model:=...`, topics are named and sized by the model, the
published plan is the one `sooc plan` computes for the same task file, and the simulator runs it
(for the two models whose SDE is linear in the state the predicted end-point std is exact, so the
Monte Carlo std must match it within its standard error)."""
from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped
from procutil import install_example
from rosutil import Client, start_executable, stop
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from sooc_ros.core import Solver
from sooc_ros.models.base import get_model
from sooc_ros.models.io import StateIO
from sooc_ros.models.tasks import load_task
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.qos import qos_latched, qos_reliable

# model: (simulator trials, integration dt, whether the predicted moments are exact)
CASES = {"spider": (200, 1e-3, False), "stiffness1d": (1000, 1e-3, True), "antagonist": (1000, 1e-4, True)}


def _values(st) -> dict:
    return {k: yaml.safe_load(v) for k, v in C.diagnostic_values(st).items()}


class Rig:
    """Planner + simulator of one model in their own namespace, and a client."""

    def __init__(self, model: str, trials: int, dt: float, task_file: str = "") -> None:
        self.ns = f"/m_{model}"
        ros = ["-r", f"__ns:={self.ns}", "-p", f"model:={model}"] + (["-p", f"task_file:={task_file}"] if task_file else [])
        # closed_loop.launch.py's parameter file for such a model (settings every model has)
        params = Path(__file__).resolve().parents[1] / "config" / "model_nodes.yaml"
        self.planner = start_executable("planner_node", params, ros_args=ros)
        cfg = yaml.safe_load(params.read_text())
        cfg["/**/sooc_plant_simulator"]["ros__parameters"].update(trials=trials, dt=dt, seed=3)
        self._tmp = tempfile.TemporaryDirectory()
        sim_params = Path(self._tmp.name) / "sim.yaml"
        sim_params.write_text(yaml.safe_dump(cfg))
        self.sim = start_executable("plant_simulator_node", sim_params, ros_args=ros)
        c = self.client = Client(f"m_{model}_client")
        for kind, topic, qos in ((DiagnosticStatus, "plan_status", qos_latched(10)),
                                 (JointTrajectory, "muscle_commands", qos_latched(1)),
                                 (JointTrajectory, "predicted_mean", qos_latched(1)),
                                 (Float64MultiArray, "predicted_covariance", qos_latched(1)),
                                 (DiagnosticStatus, "simulated/summary", qos_latched(10)),
                                 (JointTrajectory, "simulated/trial", qos_reliable(2000))):
            c.subscribe(kind, f"{self.ns}/{topic}", qos)
        self.pub = c.node.create_publisher(JointState, f"{self.ns}/initial_state", qos_reliable(10))
        self.pub_target = c.node.create_publisher(PointStamped, f"{self.ns}/target", qos_latched(1))
        assert c.wait_for_subscriber(self.pub), self.close()
        assert c.wait_for_publisher(f"{self.ns}/simulated/trial", 60), self.close()

    def msgs(self, topic: str) -> list:
        return self.client.messages(f"{self.ns}/{topic}")

    def request(self, sec: int, names, position, velocity=()) -> None:
        msg = JointState(name=list(names), position=[float(x) for x in position],
                         velocity=[float(x) for x in velocity])
        msg.header.stamp.sec = sec
        self.pub.publish(msg)

    def status(self, sec: int, timeout: float = 180.0):
        key = C.stamp_str((sec, 0))
        find = lambda: [s for s in self.msgs("plan_status") if C.diagnostic_values(s).get("request_stamp") == key]  # noqa: E731
        assert self.client.wait_for(lambda: bool(find()), timeout), f"no plan_status for {key}"
        return find()[-1]

    def summary(self, sec: int, timeout: float = 180.0):
        key = C.stamp_str((sec, 0))
        find = lambda: [s for s in self.msgs("simulated/summary") if C.diagnostic_values(s).get("plan_stamp") == key]  # noqa: E731
        assert self.client.wait_for(lambda: bool(find()), timeout), f"no simulated/summary for {key}"
        return find()[-1]

    def close(self) -> str:
        self.client.close()
        out = stop(self.planner) + stop(self.sim)
        self._tmp.cleanup()
        assert "Traceback" not in out and "[ERROR]" not in out, out[-3000:]
        assert "NLP built in" in out, out[-3000:]  # the start-up build, logged
        return out


@pytest.fixture(scope="module", params=list(CASES))
def rig(request):
    name = request.param
    if name == "antagonist":
        install_example()
    trials, dt, exact = CASES[name]
    r = Rig(name, trials, dt)
    model = get_model(name)
    spec = load_task(model.task_file)
    r.io, r.spec, r.trials, r.exact = StateIO.of(model, spec.problem.system), spec, trials, exact
    yield r
    r.close()


def test_plan_is_sized_by_the_model_and_equals_sooc_plan(rig):
    io, spec = rig.io, rig.spec
    m0 = spec.problem.m0

    def batch(sec):
        return [m for m in rig.msgs("simulated/trial") if C.stamp_tuple(m.header.stamp) == (sec, 0)]

    # trials are volatile: our reader has matched the simulator's writer (Rig), but the writer may
    # match our reader later (a writer's match is not the reader's) and a batch before that is not
    # ours; so requests from stamp 11 on are the handshake, until one batch arrives whole
    for sec in (11, 12, 13):
        rig.request(sec, io.position_names, m0[list(io.positions)],
                    m0[list(io.velocities)] if io.velocities else ())
        st = rig.status(sec)
        assert st.level == DiagnosticStatus.OK, st.message
        sm = rig.summary(sec)
        assert sm.level == DiagnosticStatus.OK, sm.message
        if rig.client.wait_for(lambda: len(batch(sec)) == rig.trials, 30):
            break
    else:
        raise AssertionError(f"no batch arrived whole: {len(batch(sec))} of {rig.trials} trials")
    assert st.hardware_id == io.model
    vals = _values(st)
    # the task file solved ROS-free (as `sooc plan` does): the cheapest alternative, same cost
    direct = {label: Solver(pb, **spec.solver).solve() for label, pb in spec.problems.items()}
    best = min(direct, key=lambda k: direct[k].cost)
    assert vals["problem"] == best
    np.testing.assert_allclose(vals["cost"], direct[best].cost, rtol=1e-6)
    key = C.stamp_str((sec, 0))
    u = next(m for m in rig.msgs("muscle_commands") if C.stamp_str(C.stamp_tuple(m.header.stamp)) == key)
    mean = next(m for m in rig.msgs("predicted_mean") if C.stamp_str(C.stamp_tuple(m.header.stamp)) == key)
    N = direct[best].u.shape[0]
    assert list(u.joint_names) == list(io.control_names) and len(u.points) == N + 1
    assert list(mean.joint_names) == list(io.position_names) and len(mean.points) == N + 1
    assert all(len(p.velocities) == len(io.velocities) for p in mean.points)
    t, U, _ = C.trajectory_arrays(u)
    np.testing.assert_allclose(U[:-1], direct[best].u, atol=1e-5 * max(1.0, np.abs(direct[best].u).max()))
    cov = [C.covariance_series_arrays(m) for m in rig.msgs("predicted_covariance")]
    P = next(c for c, s in cov if s == (sec, 0))
    assert P.shape == (N + 1, io.n, io.n)

    # the simulator ran it: every trial named by the model, the summary against the prediction
    trials = batch(sec)
    assert all(list(m.joint_names) == list(io.position_names) for m in trials)
    sv = _values(sm)
    assert sv["trials"] == rig.trials and sv["positions"] == list(io.position_names)
    if rig.exact:  # linear SDE: the moments are exact up to the integrators' O(h), O(dt) errors
        mc, pred = np.array(sv["endpoint_std_mc"]), np.array(sv["endpoint_std_pred"])
        se = pred / np.sqrt(2 * (rig.trials - 1))  # standard error of a sample std
        assert np.all(np.abs(mc - pred) < 4 * se + 0.01 * pred), (mc, pred)
        ends = np.array([C.trajectory_arrays(m)[1][-1] for m in trials])
        np.testing.assert_allclose(ends.std(0, ddof=1), mc, rtol=1e-9)  # the summary is of these trials


def test_bad_requests_name_the_field(rig):
    io = rig.io
    rig.request(21, [f"nope{i}" for i in io.positions], [0.0] * len(io.positions))
    st = rig.status(21, 30)
    assert st.level == DiagnosticStatus.ERROR and "initial_state.name" in st.message
    assert str(list(io.position_names)) in st.message, st.message
    if not io.velocities:
        rig.request(22, io.position_names, [0.0] * len(io.positions), [1.0] * len(io.positions))
        st = rig.status(22, 30)
        assert st.level == DiagnosticStatus.ERROR and "velocity must be empty" in st.message, st.message


def test_target_fills_the_models_target_parameter(rig):
    io, spec = rig.io, rig.spec
    has_target = "target" in spec.problem.parameters
    rig.pub_target.publish(PointStamped())  # (0, 0, 0)
    m0 = spec.problem.m0
    if not has_target:  # the spider's and stiffness1d's problems take none: said, and planning goes on
        assert rig.client.wait_for(lambda: any("takes no target" in s.message for s in rig.msgs("plan_status")), 30)
        rig.request(31, io.position_names, m0[list(io.positions)])
        assert rig.status(31).level == DiagnosticStatus.OK
        return
    msg = PointStamped()
    msg.point.x = 0.3
    rig.pub_target.publish(msg)
    import time

    time.sleep(1.0)  # the latched target reaches the planner before the request
    rig.request(31, io.position_names, m0[list(io.positions)], m0[list(io.velocities)])
    st = rig.status(31)
    assert st.level == DiagnosticStatus.OK, st.message
    np.testing.assert_allclose(_values(st)["endpoint_mean"], [0.3], atol=1e-6)
