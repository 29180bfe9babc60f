"""Re-planning from measured states over DDS: plant_simulator_node in closed_loop mode
publishes each trial's measured state on simulated/joint_states every replan_period, the planner
in replan mode answers on replanned_commands with the remaining horizon's commands, and the
simulator applies them. Without measurement noise the re-planned end-point spread must be far
below the open-loop plan's (the same noise in both, seeded), and every re-plan is accounted for."""
from __future__ import annotations

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from rosutil import Client, start_executable, stop
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from sooc_ros.models.tasks import load_arm
from sooc_ros.nodes import conversions as C
from sooc_ros.nodes.qos import qos_latched, qos_reliable

ARM = load_arm("arm6.yaml")
N = 60  # 10 ms intervals; re-plans every 20 ms at nodes 2, 4, ..., 58
REPLANS_PER_TRIAL = len(range(2, N - 1, 2))



def _batch_of(c, ns: str, pub, names, position, sec: int):
    """Request a plan from the state (names, position, at rest) stamped sec; (the simulator's
    summary of its batch, its values parsed)."""
    msg = JointState(name=list(names), position=list(position), velocity=[0.0] * len(names))
    msg.header.stamp.sec = sec
    pub.publish(msg)
    key = C.stamp_str((sec, 0))
    find = lambda: [s for s in c.messages(f"{ns}/simulated/summary")  # noqa: E731
                    if C.diagnostic_values(s).get("plan_stamp") == key]
    assert c.wait_for(lambda: bool(find()), 300), [s.message for s in c.messages(f"{ns}/plan_status")]
    st = find()[-1]
    return st, {k: yaml.safe_load(v) for k, v in C.diagnostic_values(st).items()}

def _run(tmp_path, ns: str, trials: int, rtf: float, q_var: float, planner=None, simulator=None):
    pp, sp = tmp_path / "p.yaml", tmp_path / "s.yaml"
    pp.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {
        "replan": True, "task": {"N": N, "q_var": q_var}, **(planner or {})}}}))
    sp.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {
        "trials": trials, "seed": 4, "closed_loop": True, "replan_period": 0.02,
        "real_time_factor": rtf, **(simulator or {})}}}))
    planner = start_executable("planner_node", pp, ros_args=["-r", f"__ns:={ns}"])
    sim = start_executable("plant_simulator_node", sp, ros_args=["-r", f"__ns:={ns}"])
    c = Client(f"{ns.strip('/')}_client")
    c.subscribe(DiagnosticStatus, f"{ns}/simulated/summary", qos_latched(10))
    c.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    c.subscribe(JointTrajectory, f"{ns}/replanned_commands", qos_reliable(1000))
    pub = c.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    try:
        assert c.wait_for_subscriber(pub)
        assert c.wait_for(lambda: c.node.count_publishers(f"{ns}/simulated/joint_states") >= 1, 30)
        assert c.wait_for(lambda: c.node.count_subscribers(f"{ns}/simulated/joint_states") >= 1, 30)  # the planner
        assert c.wait_for(lambda: c.node.count_subscribers(f"{ns}/replanned_commands") >= 2, 30)  # simulator, us
        st, vals = _batch_of(c, ns, pub, ["shoulder", "elbow"], ARM.inverse_kinematics([0, 0.2]).tolist(), 40)
        assert st.level == DiagnosticStatus.OK, st.message

        return vals, c.messages(f"{ns}/replanned_commands")
    finally:
        c.close()
        out = stop(planner) + stop(sim)
        assert "Traceback" not in out, out[-3000:]


def test_replanning_shrinks_the_spread_with_rtf_0(tmp_path):
    trials = 30
    vals, replies = _run(tmp_path, "/cl0", trials, 0.0, 1e4)
    assert vals["closed_loop"] is True and vals["trials"] == trials
    # real_time_factor 0: the simulator waits for each re-plan, so every one is answered: applied,
    # or an empty reply when the re-plan failed (then the trial keeps its commands)
    assert vals["replans"] == trials * REPLANS_PER_TRIAL
    assert vals["replies_missing"] == 0
    assert vals["replans_applied"] + vals["replans_failed"] == vals["replans"]
    assert vals["replans_failed"] <= 0.02 * vals["replans"]
    d = vals["replan_delay_s"]
    assert 0 < d["min"] <= d["median"] <= d["max"]
    closed, open_ = np.array(vals["endpoint_std_mc_m"]), np.array(vals["endpoint_std_mc_open_loop_m"])
    # the same noise: re-planning from the true state removes most of the spread (0.4 against 13 mm
    # here); the sample std's standard error (~13 % at 30 trials) is far below this margin
    assert np.all(closed < 0.25 * open_), (closed, open_)
    # each reply: the trial's remaining commands, starting at its measured node
    r = replies[0]
    t, U, _ = C.trajectory_arrays(r)
    k = int(round((C.stamp_to_seconds(C.stamp_tuple(r.header.stamp)) - 40.0) / 0.01))
    assert r.header.frame_id.startswith("trial_") and abs(t[0] - k * 0.01) < 1e-9 and U.shape[0] == N - k + 1


def test_replanning_in_real_time_counts_delays_and_misses(tmp_path):
    trials = 8
    vals, _ = _run(tmp_path, "/cl1", trials, 1.0, 0.0)
    assert vals["replans"] == trials * REPLANS_PER_TRIAL
    assert 0 < vals["replans_applied"] + vals["replans_failed"] <= vals["replans"]
    assert 0 <= vals["deadline_misses"] <= vals["replans"]
    assert vals["replies_missing"] <= vals["deadline_misses"]
    closed, open_ = np.array(vals["endpoint_std_mc_m"]), np.array(vals["endpoint_std_mc_open_loop_m"])
    assert np.all(closed < 0.5 * open_), (closed, open_)  # commands take effect after they arrive


@pytest.mark.parametrize("filtered", [False, True])
def test_delayed_noisy_replanning_over_dds_is_the_ros_free_loop(tmp_path, filtered):
    """The simulator measures each state 50 ms late with noise (std 0.01 per state entry), and its
    replies take effect 20 ms after they come (real_time_factor 0); the planner re-plans with the
    measurement's covariance as P0 from the state it predicts 7 intervals on (the two delays).
    The batch's re-planned end-point spread and effort are those of the ROS-free
    closed_loop(delay_in=5, delay_out=2) for the same seed and plan (neither gives a re-plan a
    wall-clock limit, so a loaded machine changes neither). filtered: the planner's replan_filter
    and closed_loop(estimate=True), each trial's states through the same Kalman filter. Both keep
    the hard terminal constraint in every re-plan (soft_terminal 0), so that the same re-plans
    fail in both: with the soft last re-plans the two spreads differed by 0.7 % (seed 4, 8
    trials), a difference not explained yet (issue 40's note)."""
    from sooc_ros.models.tasks import load_task
    from sooc_ros.replanning import ShrinkingHorizon, closed_loop, compare

    trials, v = 8, 1e-4
    vals, _ = _run(tmp_path, "/cldelay_kf" if filtered else "/cldelay", trials, 0.0, 0.0,
                   planner={"replan_lookahead": 7, "replan_measurement_covariance": [v],
                            "replan_filter": filtered,
                            "replan_soft_terminal": 0,
                            "replan_give_up": 0.0},  # no wall-clock limit, as the ROS-free loop's
                   simulator={"sensory_delay": 0.05, "command_delay": 0.02, "measurement_covariance": [v]})
    assert vals["sensory_delay_s"] == 0.05 and vals["command_delay_s"] == 0.02
    # measured at nodes 6, 8, ... (node 0 at 5 intervals' age), none answered with < 2 intervals left
    per_trial = len([k for k in range(2, N - 2 - 1, 2) if k - 5 >= 0])
    assert vals["replans"] == trials * per_trial and vals["replies_missing"] == 0
    spec = load_task("arm_reaching.yaml", {"N": N, "q_var": 0.0})
    ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=v * np.eye(4), soft_terminal=0)
    m0 = np.concatenate([ARM.inverse_kinematics([0, 0.2]), [0.0, 0.0]])
    plan = ctrl.plan(m0, P0=spec.problem.P0)
    res = closed_loop(ctrl, plan, trials, every=2, seed=4, measurement_noise=v * np.eye(4), delay_in=5, delay_out=2,
                      estimate=filtered)
    ref = compare(ctrl, plan, res)
    # the planner's plan (its predicted end-point spread), simulated with the same noise
    np.testing.assert_allclose(vals["endpoint_std_pred_m"], ref["open_loop"]["endpoint_std_pred_m"], rtol=1e-6)
    # the same re-plans fail (none converges from a noisy state near the end: the trial keeps its commands)
    assert vals["replans_failed"] == res.failures < 0.1 * vals["replans"]
    assert vals["replans_applied"] == vals["replans"] - res.failures
    np.testing.assert_allclose(vals["endpoint_std_mc_m"], ref["replanned"]["endpoint_std_mc_m"], rtol=1e-5)
    np.testing.assert_allclose(vals["effort_replanned"], ref["replanned"]["effort"], rtol=1e-6)
    np.testing.assert_allclose(vals["endpoint_std_mc_open_loop_m"], ref["open_loop"]["endpoint_std_mc_m"], rtol=1e-9)


def test_hostile_measured_states_are_refused_and_the_planner_goes_on(tmp_path):
    """A re-planning planner fed bad measured states (NaN, unknown names, wrong lengths, a stamp
    off the plan's grid or outside every plan, a far-out but finite state) answers each with a
    WARN naming the reason (REPLAN_REFUSED) or an empty reply and REPLAN_FAILED, never crashes,
    and then answers a good one with the remaining horizon's commands."""

    ns = "/clhostile"
    pp = tmp_path / "p.yaml"
    pp.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {
        "replan": True, "task": {"N": N, "q_var": 0.0}}}}))
    planner = start_executable("planner_node", pp, ros_args=["-r", f"__ns:={ns}"])
    c = Client("clhostile_client")
    c.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    c.subscribe(JointTrajectory, f"{ns}/replanned_commands", qos_reliable(1000))
    c.subscribe(JointTrajectory, f"{ns}/predicted_mean", qos_latched(10))
    pub = c.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    meas = c.node.create_publisher(JointState, f"{ns}/simulated/joint_states", qos_reliable(1000))
    h = 0.6 / N

    def measured(k, names=("shoulder", "elbow"), position=None, velocity=(0.0, 0.0), dt=0.0, frame="trial_0"):
        m = JointState(name=list(names), position=[float(v) for v in position], velocity=list(velocity))
        sec, nsec = divmod(round((40 + k * h + dt) * 1e9), 1_000_000_000)
        m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = int(sec), int(nsec), frame
        return m

    def statuses(cat):
        return [s for s in c.messages(f"{ns}/plan_status") if C.diagnostic_values(s).get("error_code") == cat]
    try:
        assert c.wait_for_subscriber(pub) and c.wait_for_subscriber(meas)
        q0 = ARM.inverse_kinematics([0, 0.2])
        start = JointState(name=["shoulder", "elbow"], position=q0.tolist(), velocity=[0.0, 0.0])
        start.header.stamp.sec = 40
        pub.publish(start)
        assert c.wait_for(lambda: bool(c.messages(f"{ns}/predicted_mean")), 300)
        _, q, _ = C.trajectory_arrays(c.messages(f"{ns}/predicted_mean")[-1])
        bad = [measured(2, position=[float("nan"), 0.1]),
               measured(2, names=("shoulder", "wrist"), position=q[2]),
               measured(2, names=("shoulder",), position=q[2][:1]),
               measured(2, position=q[2], velocity=(0.0,)),
               measured(2, position=q[2], dt=0.003),  # between grid nodes
               measured(2, position=q[2], dt=5.0)]  # after the plan's end
        for i, m in enumerate(bad):  # one at a time: a newer one would supersede a pending one
            meas.publish(m)
            assert c.wait_for(lambda: len(statuses("REPLAN_REFUSED")) >= i + 1, 60), \
                [s.message for s in c.messages(f"{ns}/plan_status")]
        assert all(s.level == DiagnosticStatus.WARN for s in statuses("REPLAN_REFUSED"))
        meas.publish(measured(4, position=[3.0, -2.5], velocity=(40.0, -40.0)))  # finite, far out
        assert c.wait_for(lambda: len(statuses("REPLAN_FAILED")) >= 1, 60)
        empty = [r for r in c.messages(f"{ns}/replanned_commands") if not r.points]
        assert len(empty) == 1
        meas.publish(measured(6, position=q[6]))  # a good one: the remaining horizon's commands
        good = lambda: [r for r in c.messages(f"{ns}/replanned_commands") if r.points]  # noqa: E731
        assert c.wait_for(lambda: bool(good()), 60)
        t, U, _ = C.trajectory_arrays(good()[-1])
        assert np.isclose(t[0], 6 * h) and len(t) == N - 6 + 1 and np.isclose(t[-1], 0.6)
    finally:
        c.close()
        out = stop(planner)
        assert "Traceback" not in out, out[-3000:]


def test_any_model_replans_over_dds():
    """planner_node -p model:=antagonist -p replan:=true with the simulator's closed loop
    (real_time_factor 0): every re-plan of the example plug-in's trials is answered (applied, or an
    empty reply that keeps the trial's commands), and the final joint angle's Monte Carlo std is
    below the open loop's under the same noise (F test on the variances, 1 % level at 20 trials
    each: ratio < 0.34)."""
    from procutil import install_example

    install_example()
    ns, trials = "/clmodel", 20
    model = ["-p", "model:=antagonist"]
    planner = start_executable("planner_node", ros_args=["-r", f"__ns:={ns}", *model, "-p", "replan:=true",
                                                         "-p", "solver.nlp_scaling:=none"])
    sim = start_executable("plant_simulator_node", ros_args=[
        "-r", f"__ns:={ns}", *model, "-p", f"trials:={trials}", "-p", "seed:=3", "-p", "closed_loop:=true",
        "-p", "replan_period:=0.02", "-p", "real_time_factor:=0.0"])
    c = Client("clmodel_client")
    c.subscribe(DiagnosticStatus, f"{ns}/simulated/summary", qos_latched(10))
    c.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    pub = c.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    try:
        assert c.wait_for_subscriber(pub)
        assert c.wait_for(lambda: c.node.count_subscribers(f"{ns}/simulated/joint_states") >= 1, 60)  # the planner
        assert c.wait_for(lambda: c.node.count_subscribers(f"{ns}/replanned_commands") >= 1, 60)  # the simulator
        st, vals = _batch_of(c, ns, pub, ["q"], [0.0], 50)
        assert vals.get("closed_loop") is True and vals["trials"] == trials, (st.message, vals)
        assert vals["replans"] > 0 and vals["replies_missing"] == 0
        assert vals["replans_applied"] + vals["replans_failed"] == vals["replans"]
        assert vals["replans_applied"] >= 0.5 * vals["replans"]
        closed, open_ = vals["endpoint_std_mc"][0], vals["endpoint_std_mc_open_loop"][0]
        assert (closed / open_) ** 2 < 0.34, (closed, open_)
    finally:
        c.close()
        out = stop(planner) + stop(sim)
        assert "Traceback" not in out, out[-3000:]
