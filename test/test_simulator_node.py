"""plant_simulator_node over real DDS."""
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from rosutil import Client, start_executable, stop
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from sooc_ros.core import Plan, Solver, monte_carlo
from sooc_ros.models import arm6
from sooc_ros.models.tasks import load_arm
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.planner import qos_latched, qos_reliable

N = 20
TRIALS = 60
SEED = 11
ARM = load_arm("arm6.yaml")


@pytest.fixture(scope="module")
def plan():
    return Solver(arm6.reaching_problem(ARM, arm6.ReachingTask(N=N, q_var=1e4))).solve()


def _client(ns, name):
    c = Client(name)
    c.subscribe(JointTrajectory, f"{ns}/simulated/trial", qos_reliable(1000))
    c.subscribe(DiagnosticStatus, f"{ns}/simulated/summary", qos_latched(10))
    return c


def _plan_publishers(c, ns):
    """The planner's three plan topics, published by the test client (publish_plan)."""
    c.pub_u = c.node.create_publisher(JointTrajectory, f"{ns}/muscle_commands", qos_latched(1))
    c.pub_m = c.node.create_publisher(JointTrajectory, f"{ns}/predicted_mean", qos_latched(1))
    c.pub_c = c.node.create_publisher(Float64MultiArray, f"{ns}/predicted_covariance", qos_latched(1))


@pytest.fixture(scope="module")
def simulator(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "sim.yaml"
    path.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {
        "trials": TRIALS, "seed": SEED, "dt": 1e-3}}}))
    proc = start_executable("plant_simulator_node", path, ros_args=["-r", "__ns:=/simtest"])
    c = _client("/simtest", "sim_test_client")
    _plan_publishers(c, "/simtest")
    assert c.wait_for_subscriber(c.pub_u), stop(proc)
    # trials are volatile: our subscription must be matched before any plan goes out
    assert c.wait_for_publisher("/simtest/simulated/trial"), stop(proc)
    yield c, proc
    c.close()
    out = stop(proc)
    assert "Traceback" not in out, out


_stamp = [500]


def publish_plan(c, plan, u=None, t=None, names=None):
    _stamp[0] += 1
    stamp = (_stamp[0], 0)
    u = np.vstack([plan.u, plan.u[-1:]]) if u is None else u
    t = plan.t if t is None else t
    c.pub_c.publish(C.covariance_series(plan.cov, stamp))
    c.pub_m.publish(C.trajectory(["shoulder", "elbow"], plan.t, plan.mean[:, :2], stamp,
                                 velocities=plan.mean[:, 2:4]))
    msg = C.trajectory(names or list(arm6.MUSCLES), t, u, stamp)
    c.pub_u.publish(msg)
    return stamp, msg


def summary_for(c, ns, stamp, timeout=120):
    key = C.stamp_str(stamp)
    topic = f"{ns}/simulated/summary"
    find = lambda: [s for s in c.messages(topic) if C.diagnostic_values(s).get("plan_stamp") == key]
    assert c.wait_for(lambda: bool(find()), timeout), f"no summary for {key}"
    return find()[-1]


def trials_for(c, ns, stamp):
    return [m for m in c.messages(f"{ns}/simulated/trial") if C.stamp_tuple(m.header.stamp) == stamp]


def test_batch_equals_core_monte_carlo_for_same_seed(simulator, plan):
    from geometry_msgs.msg import PointStamped

    c, _ = simulator
    hands = []
    reader = c.node.create_subscription(PointStamped, "/simtest/simulated/hand", hands.append, qos_reliable(1000))
    assert c.wait_for_publisher(reader)
    time.sleep(0.5)
    stamp, msg = publish_plan(c, plan)
    st = summary_for(c, "/simtest", stamp)
    assert st.level == DiagnosticStatus.OK, st.message
    vals = C.diagnostic_values(st)
    assert c.wait_for(lambda: len(trials_for(c, "/simtest", stamp)) == TRIALS, 10), len(trials_for(c, "/simtest", stamp))
    # reference: the core engine on the same plan (times as they travel in the message)
    t, U, _ = C.trajectory_arrays(msg)
    ref_plan = Plan(t=t, u=U[:-1], mean=plan.mean, cov=plan.cov, cost=0, cost_terms={}, success=True,
                    status="", iterations=0, solve_time=0)
    mc = monte_carlo(ARM.system(), ref_plan, samples=TRIALS, dt=1e-3, seed=SEED)
    ends = ARM.hand_np(mc.paths[:, -1, :2])
    np.testing.assert_allclose(yaml.safe_load(vals["endpoint_std_mc_m"]), ends.std(0, ddof=1), rtol=1e-9)
    np.testing.assert_allclose(yaml.safe_load(vals["endpoint_mean_m"]), ends.mean(0), rtol=1e-9)
    # without the stream, simulated/hand has each trial's end point, stamped at its T
    assert c.wait_for(lambda: len(hands) >= TRIALS, 10)
    np.testing.assert_allclose([[h.point.x, h.point.y] for h in hands[:TRIALS]], ends, atol=1e-12)
    np.testing.assert_allclose(C.stamp_to_seconds(C.stamp_tuple(hands[0].header.stamp)) - stamp[0], plan.T, atol=1e-6)
    trial = sorted(trials_for(c, "/simtest", stamp), key=lambda m: int(m.header.frame_id.split("_")[1]))
    _, q0, dq0 = C.trajectory_arrays(trial[0])
    np.testing.assert_allclose(q0, mc.paths[0, :, :2], atol=1e-12)
    np.testing.assert_allclose(dq0, mc.paths[0, :, 2:], atol=1e-12)


def _malformed(plan):
    u = np.vstack([plan.u, plan.u[-1:]])
    nan = u.copy()
    nan[3, 2] = np.nan
    big = u.copy()
    big[5, 0] = 1.5
    neg = u.copy()
    neg[1, 4] = -0.2
    t_rev = plan.t.copy()
    t_rev[4] = t_rev[3]
    t_neg = plan.t - 0.01
    names = list(arm6.MUSCLES)
    return [
        (dict(names=names[:5] + ["triceps"]), "unknown: ['triceps']"),
        (dict(u=u[:0], t=plan.t[:0]), "at least 2 points"),
        (dict(u=nan), "NaN"),
        (dict(t=t_neg), "time_from_start"),
        (dict(t=t_rev), "must increase"),
        (dict(u=big), "outside the model's bounds"),
        (dict(u=neg), "outside the model's bounds"),
    ]


@pytest.mark.parametrize("case", range(7))
def test_malformed_commands_error_and_no_trials(simulator, plan, case):
    c, _ = simulator
    kw, text = _malformed(plan)[case]
    stamp, _ = publish_plan(c, plan, **kw)
    st = summary_for(c, "/simtest", stamp, timeout=20)
    assert st.level == DiagnosticStatus.ERROR and text in st.message, st.message
    assert C.diagnostic_values(st)["trials"] == "0"
    assert trials_for(c, "/simtest", stamp) == []
    good, _ = publish_plan(c, plan)  # still alive and working
    assert summary_for(c, "/simtest", good).level == DiagnosticStatus.OK


def test_with_planner_trials_and_std_agree_with_prediction(tmp_path):
    trials = 200
    pp = tmp_path / "p.yaml"
    pp.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {"task": {"N": N}}}}))
    sp = tmp_path / "s.yaml"
    sp.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {"trials": trials,
                                                                                "seed": 5}}}))
    ns = "/loop"
    planner = start_executable("planner_node", pp, ros_args=["-r", f"__ns:={ns}"])
    sim = start_executable("plant_simulator_node", sp, ros_args=["-r", f"__ns:={ns}"])
    c = _client(ns, "loop_client")
    c.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    from visualization_msgs.msg import MarkerArray

    c.subscribe(MarkerArray, f"{ns}/simulated/markers", qos_latched(1))
    pub = c.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    try:
        assert c.wait_for_subscriber(pub)
        assert c.wait_for_publisher(f"{ns}/simulated/trial", 60)
        msg = JointState(name=["shoulder", "elbow"], position=ARM.inverse_kinematics([0, 0.2]).tolist(),
                         velocity=[0.0, 0.0])
        # trials are volatile, and seeing the simulator's writer here does not mean it has matched
        # our reader yet: batches from stamp 70 on are the handshake, until one arrives whole
        for sec in range(70, 75):
            msg.header.stamp.sec = sec
            pub.publish(msg)
            assert summary_for(c, ns, (sec, 0), timeout=180).level == DiagnosticStatus.OK
            if c.wait_for(lambda: len(trials_for(c, ns, (sec, 0))) == trials, 5):
                break
        else:
            raise AssertionError(f"no batch arrived whole: {len(trials_for(c, ns, (sec, 0)))} of {trials} trials")
        msg.header.stamp.sec = 77
        pub.publish(msg)
        st = summary_for(c, ns, (77, 0), timeout=180)
        assert st.level == DiagnosticStatus.OK, st.message
        assert c.wait_for(lambda: len(trials_for(c, ns, (77, 0))) == trials, 20), len(trials_for(c, ns, (77, 0)))
        vals = C.diagnostic_values(st)
        mc_std = np.array(yaml.safe_load(vals["endpoint_std_mc_m"]))
        pred = np.array(yaml.safe_load(vals["endpoint_std_pred_m"]))
        # 200 trials: the sample std has ~5% standard error; the first-order prediction itself was
        # within ~15% of a 2000-sample Monte Carlo on this task, so 25% is the honest bound here
        np.testing.assert_allclose(mc_std, pred, rtol=0.25)
        # simulated/markers: the batch's end points are the trials' final hand positions
        ends = ARM.hand_np(np.array([C.trajectory_arrays(m)[1][-1] for m in trials_for(c, ns, (77, 0))]))
        assert c.wait_for(lambda: bool(c.messages(f"{ns}/simulated/markers")), 10)
        arr = c.messages(f"{ns}/simulated/markers")[-1]
        pts = next(m for m in arr.markers if m.ns == "batch/endpoints").points
        got = np.array([[p.x, p.y] for p in pts])
        np.testing.assert_allclose(np.sort(got, axis=0), np.sort(ends, axis=0), atol=1e-9)
    finally:
        c.close()
        assert "Traceback" not in stop(planner)
        assert "Traceback" not in stop(sim)


@pytest.mark.parametrize("rtf", [0.0, 1.0])
def test_stream_counts_stamps_and_real_time_pacing(tmp_path, plan, rtf):
    from geometry_msgs.msg import PointStamped

    # dt 10 ms (3 steps an interval): unpaced, the stream's wall time is its publishing cost, about
    # 1 ms a step on a loaded 2-core CI machine, so at 2 ms steps it came within 0.5 x the
    # simulated time (0.76 s for 0.96 s); at 10 ms steps it is 5x further from the paced stream
    dt, trials = 0.01, 2
    sp = tmp_path / "s.yaml"
    sp.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {
        "trials": trials, "seed": 1, "dt": dt, "publish_stream": True, "real_time_factor": rtf}}}))
    ns = f"/stream{int(rtf)}"
    proc = start_executable("plant_simulator_node", sp, ros_args=["-r", f"__ns:={ns}"])
    c = _client(ns, f"stream_client_{int(rtf)}")
    js, hand = [], []
    readers = [c.node.create_subscription(JointState, f"{ns}/simulated/joint_states",
                                          lambda m: js.append((time.monotonic(), m)), qos_reliable(1000)),
               c.node.create_subscription(PointStamped, f"{ns}/simulated/hand", hand.append, qos_reliable(1000))]
    _plan_publishers(c, ns)
    try:
        assert c.wait_for_subscriber(c.pub_u)
        assert all(c.wait_for_publisher(r, 60) for r in readers)
        time.sleep(0.5)
        stamp, _ = publish_plan(c, plan)
        assert summary_for(c, ns, stamp, timeout=60).level == DiagnosticStatus.OK
        steps = int(round(plan.T / dt)) + 1  # per trial, t = 0 included
        assert c.wait_for(lambda: len(js) == trials * steps and len(hand) == trials * steps, 10), (len(js), len(hand))
        t_sim = np.array([C.stamp_to_seconds(C.stamp_tuple(m.header.stamp)) for _, m in js]) - stamp[0]
        assert np.all(np.diff(t_sim) > 0)  # simulated time, trial after trial
        assert js[0][1].header.frame_id == "trial_0" and js[-1][1].header.frame_id == f"trial_{trials - 1}"
        np.testing.assert_allclose(t_sim[steps], plan.T + dt, atol=1e-6)  # trial 1 starts at T + dt
        # the pace from the middle 80 % of the stream: its arrival times against its simulated
        # times (first to last arrival counted a late first sample, a DDS repair, as a fast pace:
        # 0.97 s for 1.2 s once in a CI run)
        arrival = np.array([t for t, _ in js])
        lo, hi = int(0.1 * arrival.size), int(0.9 * arrival.size)
        wall, sim = arrival[hi] - arrival[lo], t_sim[hi] - t_sim[lo]
        if rtf == 1.0:
            assert wall == pytest.approx(sim, rel=0.15)
        else:
            assert wall < 0.5 * sim
    finally:
        c.close()
        assert "Traceback" not in stop(proc)


def test_a_stream_longer_than_the_writers_depth_arrives_whole(tmp_path, plan):
    """At real_time_factor 0 a batch's stream is a burst of trials x steps messages, many times the
    writers' depth (contract.BURST_DEPTH); a keep-all reliable reader must get every one of them,
    in order (with depth-1000 writers and no pacing, 6,834 of 9,608 joint states arrived)."""
    from geometry_msgs.msg import PointStamped
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

    from sooc_ros import contract

    trials, dt = 8, 5e-4
    steps = int(round(plan.T / dt)) + 1
    assert trials * steps > 50 * contract.BURST_DEPTH
    sp = tmp_path / "s.yaml"
    sp.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {
        "trials": trials, "seed": 2, "dt": dt, "publish_stream": True, "real_time_factor": 0.0}}}))
    ns = "/burst"
    proc = start_executable("plant_simulator_node", sp, ros_args=["-r", f"__ns:={ns}"])
    c = _client(ns, "burst_client")
    js, hand = [], []
    keep_all = QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=ReliabilityPolicy.RELIABLE)
    readers = [c.node.create_subscription(JointState, f"{ns}/simulated/joint_states", js.append, keep_all),
               c.node.create_subscription(PointStamped, f"{ns}/simulated/hand", hand.append, keep_all)]
    _plan_publishers(c, ns)
    try:
        assert c.wait_for_subscriber(c.pub_u)
        assert all(c.wait_for_publisher(r, 60) for r in readers)
        time.sleep(1.0)  # volatile: our readers have matched; let the simulator's writers match them
        stamp, _ = publish_plan(c, plan)
        # 256 paced windows: each is acknowledged in milliseconds, or on a loaded machine at the
        # 3 s heartbeat; the bound is for a hang, the assertions are that every message came
        st = summary_for(c, ns, stamp, timeout=240)
        assert st.level == DiagnosticStatus.OK, st.message
        assert "undelivered_messages" not in C.diagnostic_values(st)
        assert c.wait_for(lambda: len(js) == trials * steps and len(hand) == trials * steps, 10), (len(js), len(hand))
        t_sim = np.array([C.stamp_to_seconds(C.stamp_tuple(m.header.stamp)) for m in js])
        assert np.all(np.diff(t_sim) > 0)  # none lost, none twice, in order
    finally:
        c.close()
        assert "Traceback" not in stop(proc)


@pytest.mark.parametrize("filtered", [False, True])
def test_a_planner_with_gains_and_a_simulator_with_feedback_close_the_loop(tmp_path, filtered):
    """planner gains:=true publishes the typed plan with its LQG gains and closed-loop covariance
    (N x m x n and (N + 1) x n x n values); simulator feedback:=true waits for that typed plan and
    applies the gains: its summary says so, no control was clipped on the planar arm (torques
    within 5 N m), and the hand's spread is a fraction of the open loop's prediction and within
    25 % of the closed loop's (200 trials: the sample std's SE is 5 %; the rest is the
    linearisation). filtered (feedback_filter:=true): the gains act on a Kalman filter's estimate
    of states measured at every node with a noise far below the process noise, which holds the
    same prediction; the open-loop trials' spread under the same noise is reported beside."""
    from sooc_interfaces.msg import Plan as PlanMsg

    common = {"model": "urdf", "task_file": "planar2.yaml"}
    pp, sp = tmp_path / "p.yaml", tmp_path / "s.yaml"
    pp.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {"gains": True}}}))
    sp.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {
        "trials": 200, "seed": 3, "feedback": True, "feedback_filter": filtered, "replan_period": 0.01,
        "measurement_covariance": [1e-10]}}}))
    ns = "/gains_filtered" if filtered else "/gains"
    extra = [a for k, v in common.items() for a in ("-p", f"{k}:={v}")]
    planner = start_executable("planner_node", pp, ros_args=["-r", f"__ns:={ns}", *extra])
    sim = start_executable("plant_simulator_node", sp, ros_args=["-r", f"__ns:={ns}", *extra])
    c = _client(ns, "gains_client")
    c.subscribe(PlanMsg, f"{ns}/plan", qos_latched(1))
    pub = c.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    try:
        assert c.wait_for_subscriber(pub, 60)
        assert c.wait_for(lambda: c.node.count_subscribers(f"{ns}/plan") >= 2, 60)  # the simulator, us
        msg = JointState(name=["shoulder", "elbow"], position=[0.3, 1.2], velocity=[0.0, 0.0])
        msg.header.stamp.sec = 90
        pub.publish(msg)
        st = summary_for(c, ns, (90, 0), timeout=300)
        assert st.level == DiagnosticStatus.OK, st.message
        typed = c.messages(f"{ns}/plan")[-1]
        N, n, m = len(typed.t) - 1, len(typed.state_names), len(typed.control_names)
        assert len(typed.gains) == N * m * n and len(typed.closed_loop_covariance) == (N + 1) * n * n
        vals = {k: yaml.safe_load(v) for k, v in C.diagnostic_values(st).items()}
        assert vals["feedback"] == ("applied on the Kalman filter's estimate" if filtered else "applied")
        assert vals["feedback_clipped_fraction"] == 0.0
        mc = np.array(vals["endpoint_std_mc_m"])[:2]
        open_, closed = np.array(vals["endpoint_std_pred_m"])[:2], np.array(vals["endpoint_std_pred_closed_loop_m"])[:2]
        assert np.all(mc < 0.2 * open_), (mc, open_)
        np.testing.assert_allclose(mc, closed, rtol=0.25)
        if filtered:
            assert np.all(np.array(vals["endpoint_std_mc_open_loop_m"])[:2] > 0.5 * open_)
    finally:
        c.close()
        assert "Traceback" not in stop(planner)
        assert "Traceback" not in stop(sim)
