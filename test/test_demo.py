"""The demo end to end at a small size, and the analysis against the core Monte Carlo."""
import json
import subprocess
from pathlib import Path

import numpy as np
from procutil import sooc_exe, tool
import pytest

from sooc_ros.analysis.bagdata import read_bag
from sooc_ros.core import Plan, monte_carlo
from sooc_ros.models.tasks import load_arm

TRIALS = 30


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    r = subprocess.run([sooc_exe(), "demo", "--N", "20", "--trials",
                        str(TRIALS), "--seed", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return out, r.stdout


def test_demo_writes_bag_report_and_figure(demo_out):
    out, stdout = demo_out
    assert "hit rate" in stdout and "end-point std" in stdout
    report = json.loads((out / "report.json").read_text())
    assert len(report["plans"]) == 1
    plan = report["plans"][0]
    for key in ("stamp", "solve_time_s", "trials", "endpoint_std_pred_m", "endpoint_std_mc_m", "hit_rate"):
        assert key in plan, key
    assert plan["trials"] == TRIALS and 0.0 <= plan["hit_rate"] <= 1.0
    assert Path(plan["figure"]).is_file() and (out / "report.md").is_file()
    from rosbags.highlevel import AnyReader

    with AnyReader([out / "run"]) as reader:
        topics = {c.topic for c in reader.connections}
        n = sum(1 for _ in reader.messages(connections=reader.connections))
    assert {"/initial_state", "/muscle_commands", "/predicted_mean", "/predicted_covariance",
            "/plan_status", "/simulated/trial", "/simulated/summary"} <= topics
    assert n >= TRIALS + 5


def test_analysis_equals_core_monte_carlo_for_same_seed(demo_out):
    out, _ = demo_out
    report = json.loads((out / "report.json").read_text())["plans"][0]
    (rec,) = read_bag(out / "run")
    arm = load_arm("arm6.yaml")
    plan = Plan(t=rec.t, u=rec.u, mean=rec.mean, cov=rec.cov, cost=0.0, cost_terms={}, success=True,
                status="", iterations=0, solve_time=0.0)
    mc = monte_carlo(arm.system(), plan, samples=TRIALS, dt=1e-3, seed=4)
    ends = arm.hand_np(mc.paths[:, -1, :2])
    np.testing.assert_allclose(report["endpoint_std_mc_m"], ends.std(0, ddof=1), rtol=1e-9)
    target = np.array(report["target_m"])
    hit = np.mean(np.linalg.norm(ends - target, axis=1) <= report["hit_radius_m"])
    assert report["hit_rate"] == pytest.approx(hit)
    pred = np.sqrt(np.diag(arm.hand_covariance(rec.mean[-1, :2], rec.cov[-1][:2, :2])))
    np.testing.assert_allclose(report["endpoint_std_pred_m"], pred, rtol=1e-12)


def test_sooc_analyze_cli_on_the_demo_bag(demo_out, tmp_path):
    out, _ = demo_out
    r = subprocess.run([sooc_exe(), "analyze", str(out / "run"),
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "report.json").read_text())["plans"][0]["trials"] == TRIALS


def test_demo_bag_passes_mcap_doctor(demo_out):
    """The demo bag has no error and no warning under `pymcap-cli doctor`."""
    out, _ = demo_out
    r = subprocess.run([tool("pymcap-cli"), "doctor", str(out / "run" / "run_0.mcap"),
                        "--format", "jsonl"], capture_output=True, text=True, timeout=120)
    findings = [json.loads(line) for line in r.stdout.splitlines() if line.strip().startswith("{")]
    assert findings, r.stdout + r.stderr
    bad = [f for f in findings if f.get("severity") in ("error", "warning")]
    assert not bad, bad


def test_markers_drawn_from_the_demo_bag(demo_out, tmp_path):
    """plan_markers and simulated/markers are in the demo bag and `sooc bag markers` draws them."""
    from sooc_ros.analysis.markers_figure import last_marker_arrays

    out, _ = demo_out
    arrays = last_marker_arrays(out / "run")
    assert set(arrays) == {"/plan_markers", "/simulated/markers"}
    ends = next(m for m in arrays["/simulated/markers"].markers if m.ns == "batch/endpoints")
    assert len(ends.points) == TRIALS
    r = subprocess.run([sooc_exe(), "bag", "markers", str(out / "run"),
                        str(tmp_path / "m.png")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and (tmp_path / "m.png").stat().st_size > 10000, r.stderr


def test_demo_replan_side_by_side_from_the_bag(tmp_path):
    """`sooc demo --replan` (closed loop over DDS, both q_var): the analysis of its bag reports
    open loop and re-planned side by side, with the re-planned trials' statistics recomputed here
    from the recorded trials, and draws the overlay figure."""
    out = tmp_path / "replan"
    # real_time_factor 0 (each re-plan waited for): the comparison does not depend on how busy
    # the machine is; the paced mode is tested in test_closed_loop_nodes. A 3 ms re-plan deadline:
    # some re-plans are published as the iterate at it (counted from the bag below)
    r = subprocess.run([sooc_exe(), "demo", "--replan", "--trials", "6",
                        "--seed", "2", "--real-time-factor", "0", "--out", str(out),
                        "--planner-param", "replan_time_limit=0.003"],
                       capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "open loop" in r.stdout and "re-planned" in r.stdout and "deadlines missed" in r.stdout
    side = json.loads((out / "replan_summary.json").read_text())
    assert [s["q_var"] for s in side] == [0.0, 1e4]
    arm = load_arm("arm6.yaml")
    plans = {f"{p.stamp[0]}.{p.stamp[1]:09d}": p for p in read_bag(out / "replan")}
    for s in side:
        p = plans[s["stamp"]]
        assert len(p.trials) == 6 and len(p.open_loop_trials) == 6  # closed loop and open loop, same noise
        ends = arm.hand_np(np.stack([p.trials[i] for i in sorted(p.trials)])[:, -1, :2])
        np.testing.assert_allclose(s["replanned"]["endpoint_std_mc_m"], ends.std(0, ddof=1), rtol=1e-9)
        assert s["replan"]["replans"] == 6 * 29 and Path(out / "report.md").read_text().count("re-planned") >= 2
        assert np.hypot(*s["replanned"]["endpoint_std_mc_m"]) < np.hypot(*s["open_loop"]["endpoint_std_mc_m"])
    figs = sorted(out.glob("replan_plan_*.png"))
    assert len(figs) == 2 and all(f.stat().st_size > 10_000 for f in figs)
    # the planner's REPLAN_DEADLINE statuses, read by mcap-ros2-support (not the analysis' reader),
    # counted per batch as report.json does: stamped within [plan stamp, plan stamp + T)
    from mcap_ros2.reader import read_ros2_messages

    stamps = []
    for m in read_ros2_messages(str(out / "replan" / "replan_0.mcap"), topics=["/plan_status"]):
        values = {kv.key: kv.value for kv in m.ros_msg.values}
        if values.get("error_code") == "REPLAN_DEADLINE":
            sec, _, nsec = values["request_stamp"].partition(".")
            stamps.append(int(sec) * 1_000_000_000 + int(nsec))
    report = {r["stamp"]: r for r in json.loads((out / "report.json").read_text())["plans"]}
    for s in side:
        sec, _, nsec = s["stamp"].partition(".")
        s0 = int(sec) * 1_000_000_000 + int(nsec)
        expected = sum(s0 <= d < s0 + 600_000_000 for d in stamps)
        assert report[s["stamp"]]["replanning"]["replan"]["replans_at_deadline"] == expected
    assert stamps, "a 3 ms deadline published no iterate at it"
