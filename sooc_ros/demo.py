"""`sooc demo`: planner, simulator and recorder as real nodes over DDS; one plan; analysis."""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import yaml


def _executable(name: str) -> list:
    try:
        from ament_index_python.packages import get_package_prefix

        path = Path(get_package_prefix("sooc_ros")) / "lib" / "sooc_ros" / name
        if path.is_file():
            return [str(path)]
    except Exception:  # noqa: BLE001 - not installed with data files: run the module
        pass
    module = {"planner_node": "planner", "plant_simulator_node": "plant_simulator",
              "recorder_node": "recorder"}[name]
    return [sys.executable, "-m", f"sooc_ros.nodes.{module}"]


class _Proc:
    """A node subprocess whose output lines are kept (and searched) as they arrive."""

    def __init__(self, name: str, params: Path, log: Path) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
        self.name, self.lines, self._log = name, [], open(log, "w")  # noqa: SIM115
        self.p = subprocess.Popen(_executable(name) + ["--ros-args", "--params-file", str(params)],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self.p.stdout:
            self.lines.append(line)
            self._log.write(line)
            self._log.flush()

    def stop(self, timeout: float = 10.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(2)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
        return self.p.returncode


def _wait(pred, timeout: float, what: str, procs=()) -> None:
    end = time.time() + timeout
    while time.time() < end:
        if pred():
            return
        for pr in procs:
            if pr.p.poll() is not None:
                raise RuntimeError(f"{pr.name} exited ({pr.p.returncode}) while waiting for {what}:\n"
                                   + "".join(pr.lines[-20:]))
        time.sleep(0.05)
    raise RuntimeError(f"timed out after {timeout:.0f} s waiting for {what}")


def _task_start() -> tuple:
    """(position names, positions) of the default model's task start: what the demo requests."""
    from .models.base import DEFAULT, get_model
    from .models.io import StateIO
    from .models.tasks import load_task

    spec = load_task(get_model(DEFAULT).task_file)
    io = StateIO.of(spec.model_def, spec.problem.system)
    return io.position_names, spec.problem.m0[list(io.positions)]


class _Session:
    """The demos' DDS side: a client node (plan_status, simulated/summary and simulated/trial
    collected, an initial_state publisher), then planner and simulator, then the recorder once
    they are up, each a subprocess with its log in the output folder. close() stops them all."""

    NEEDED = ["/initial_state", "/muscle_commands", "/predicted_mean", "/predicted_covariance",
              "/plan_status", "/simulated/trial", "/simulated/summary"]

    def __init__(self, name: str, params: Path, out: Path, ready=lambda node: True) -> None:
        import rclpy
        from diagnostic_msgs.msg import DiagnosticStatus
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from . import contract as T
        from .nodes.qos import qos_reliable, reader_qos, topic_qos

        rclpy.init()
        self.node = node = Node(name)
        self.trials, self.statuses, self.summaries = [], [], []
        node.create_subscription(JointTrajectory, T.SIM_TRIAL, self.trials.append, reader_qos(T.SIM_TRIAL))
        node.create_subscription(DiagnosticStatus, T.PLAN_STATUS, self.statuses.append, topic_qos(T.PLAN_STATUS))
        node.create_subscription(DiagnosticStatus, T.SIM_SUMMARY, self.summaries.append, topic_qos(T.SIM_SUMMARY))
        self.pub = pub = node.create_publisher(JointState, T.INITIAL_STATE, qos_reliable(10))
        self._ex = SingleThreadedExecutor()
        self._ex.add_node(node)
        self._spin = threading.Thread(target=self._ex.spin, daemon=True)
        self._spin.start()
        self.procs = []
        try:
            self.procs = [_Proc("planner_node", params, out / "planner.log"),
                          _Proc("plant_simulator_node", params, out / "simulator.log")]
            _wait(lambda: pub.get_subscription_count() >= 1 and node.count_publishers(T.SIM_SUMMARY) >= 1
                  and node.count_publishers(T.SIM_TRIAL) >= 1 and ready(node),  # volatile trials: match first
                  60, "planner and simulator", self.procs)
            self.recorder = _Proc("recorder_node", params, out / "recorder.log")
            self.procs.append(self.recorder)
            _wait(lambda: all(any(f"recording {t} " in ln for ln in self.recorder.lines) for t in self.NEEDED),
                  60, "the recorder to subscribe", self.procs)
            _wait(lambda: pub.get_subscription_count() >= 2, 30, "the recorder on initial_state", self.procs)
        except BaseException:
            self.close()
            raise

    def request(self, start: tuple, timeout: float) -> tuple:
        """Publish a plan request from start = (position names, positions), at rest; (its stamp,
        its plan_status)."""
        from diagnostic_msgs.msg import DiagnosticStatus
        from sensor_msgs.msg import JointState

        from .nodes import conversions as C

        names, q0 = start
        msg = JointState(name=list(names), position=list(map(float, q0)), velocity=[0.0] * len(names))
        msg.header.stamp = self.node.get_clock().now().to_msg()
        stamp = C.stamp_tuple(msg.header.stamp)
        self.pub.publish(msg)
        st = self.wait_for(self.statuses, "request_stamp", stamp, timeout, "the plan")
        if st.level != DiagnosticStatus.OK:
            raise RuntimeError(f"planning failed: {st.message}")
        return stamp, st

    def wait_for(self, inbox: list, key: str, stamp: tuple, timeout: float, what: str):
        """The last status of inbox whose value `key` is stamp, waited for."""
        from .nodes import conversions as C

        text = C.stamp_str(stamp)
        mine = lambda: [s for s in inbox if C.diagnostic_values(s).get(key) == text]  # noqa: E731
        _wait(lambda: bool(mine()), timeout, what, self.procs)
        return mine()[-1]

    def close(self) -> None:
        import rclpy

        for pr in reversed(self.procs):
            pr.stop()
        self._ex.shutdown(timeout_sec=1.0)
        self._spin.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown()


def run_demo(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .analysis.report import analyze
    from .nodes import conversions as C

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "run"  # a rosbag2 folder: run/run_0.mcap, run/metadata.yaml
    params = out / "params.yaml"
    params.write_text(yaml.safe_dump({
        "/**/sooc_planner": {"ros__parameters": {"task": {"q_var": float(args.qvar), "N": int(args.N)}}},
        "/**/sooc_plant_simulator": {"ros__parameters": {"trials": int(args.trials), "seed": int(args.seed)}},
        "/**/sooc_recorder": {"ros__parameters": {"output": str(bag)}},
    }))
    t_start = time.time()
    print(f"[demo] q_var={args.qvar:g}, N={args.N}, {args.trials} trials; logs in {out}/", flush=True)
    print("[demo] starting planner and simulator ...", flush=True)
    session = _Session("sooc_demo", params, out)
    try:
        q0 = _task_start()
        print("[demo] requesting the reaching plan; the first request builds the NLP ...", flush=True)
        stamp, st = session.request(q0, args.timeout)
        key = C.stamp_str(stamp)
        print(f"[demo] plan {key}: {st.message}", flush=True)
        with tqdm(total=args.trials, desc="[demo] trials", unit="trial") as bar:
            def count():
                n = sum(1 for m in session.trials if C.stamp_tuple(m.header.stamp) == stamp)
                bar.update(n - bar.n)
                return n >= args.trials
            _wait(count, args.timeout, "the simulated trials", session.procs)
        session.wait_for(session.summaries, "plan_stamp", stamp, args.timeout, "the batch summary")
        time.sleep(1.0)  # > flush_interval: the recorder has everything
        session.recorder.stop()
        print(f"[demo] bag closed: {bag}", flush=True)
    finally:
        session.close()
    print("[demo] analysing the bag ...", flush=True)
    report = analyze(bag, out)
    r = next(p for p in report["plans"] if p["stamp"] == key)
    (out / "summary.txt").write_text(json.dumps(r, indent=2))
    mm = lambda v: "/".join(f"{x * 1e3:.1f}" for x in v)  # noqa: E731
    print(f"[demo] done in {time.time() - t_start:.1f} s\n"
          f"  solve time            {r['solve_time_s']:.3f} s\n"
          f"  end-point std (x/y)   predicted {mm(r['endpoint_std_pred_m'])} mm, "
          f"Monte Carlo {mm(r['endpoint_std_mc_m'])} mm ({r['trials']} trials)\n"
          f"  hit rate              {r['hit_rate']:.2f} within {r['hit_radius_m'] * 1e3:.0f} mm\n"
          f"  co-contraction index  {r['cocontraction_index']:.3f}\n"
          f"  bag     {bag}\n  report  {out / 'report.json'}, {out / 'report.md'}\n"
          f"  figure  {r.get('figure')}")
    return 0


def run_replan_demo(args: argparse.Namespace) -> int:
    """`sooc demo --replan`: the planner in re-planning mode and the simulator in closed loop over
    DDS, recorded; for each q_var (0 and 1e4) one batch, whose trials are re-planned from measured
    states and whose open-loop trials see the same noise; then `sooc analyze` of the bag, side by
    side (report.md's re-planning table, a figure per q_var overlaying both hand paths)."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    from .analysis.report import in_stalls, analyze
    from .nodes import conversions as C
    from . import contract as T

    qvars = [0.0, 1e4]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = out / "replan"
    params = out / "params.yaml"
    # the re-plan worker under SCHED_FIFO where permitted, as a real-time controller would run
    planner = {"replan": True, "replan_priority": 10, "task": {"q_var": qvars[0], "N": int(args.N)}}
    for item in getattr(args, "planner_param", None) or []:  # NAME=VALUE, dotted names nest
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ValueError(f"--planner-param {item!r}: expected NAME=VALUE")
        *path, leaf = name.split(".")
        node = planner
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(value)
    params.write_text(yaml.safe_dump({
        "/**/sooc_planner": {"ros__parameters": planner},
        "/**/sooc_plant_simulator": {"ros__parameters": {
            "trials": int(args.trials), "seed": int(args.seed), "closed_loop": True,
            "replan_period": 0.02, "real_time_factor": float(args.real_time_factor)}},
        "/**/sooc_recorder": {"ros__parameters": {"output": str(bag)}},
    }))
    t_start = time.time()
    print(f"[demo --replan] q_var {qvars}, N={args.N}, {args.trials} closed-loop trials each at "
          f"real_time_factor {args.real_time_factor:g}, re-planning every 20 ms; logs in {out}/", flush=True)
    print("[demo --replan] starting planner and simulator ...", flush=True)
    session = _Session("sooc_demo_replan", params, out, ready=lambda node: (
        node.count_subscribers(T.SIM_JOINT_STATES) >= 1 and node.count_subscribers(T.REPLANNED_COMMANDS) >= 1))
    keys = []
    try:
        q0 = _task_start()
        pc = AsyncParameterClient(session.node, "sooc_planner")
        for j, qv in enumerate(qvars):
            if j:
                fut = pc.set_parameters([Parameter("task.q_var", value=float(qv))])
                _wait(fut.done, 30, "the planner's parameter service", session.procs)
                if not fut.result().results[0].successful:
                    raise RuntimeError(f"task.q_var {qv}: {fut.result().results[0].reason}")
            stamp, _ = session.request(q0, args.timeout)
            keys.append(C.stamp_str(stamp))
            print(f"[demo --replan] q_var {qv:g}: plan {keys[-1]}; {args.trials} trials re-planned ...", flush=True)
            sm = session.wait_for(session.summaries, "plan_stamp", stamp, args.timeout, "the closed-loop batch")
            if sm.level != DiagnosticStatus.OK:
                raise RuntimeError(f"closed-loop batch failed: {sm.message}")
        time.sleep(1.5)  # > flush_interval: the recorder has everything
        session.recorder.stop()
        print(f"[demo --replan] bag closed: {bag}", flush=True)
    finally:
        session.close()
    print("[demo --replan] analysing the bag ...", flush=True)
    report = analyze(bag, out)
    rows = {r["stamp"]: r for r in report["plans"]}
    side = []
    mm = lambda v: "/".join(f"{x * 1e3:.2f}" for x in v) if v else "n/a"  # noqa: E731
    for qv, key in zip(qvars, keys):
        r = rows[key]["replanning"]
        o, p, rp = r["open_loop"], r["replanned"], r["replan"]
        d = rp.get("replan_delay_s") or {}
        side.append({"q_var": qv, "stamp": key, **r})
        print(f"[demo --replan] q_var {qv:g}                 open loop        re-planned\n"
              f"  end-point std MC (mm)   {mm(o.get('endpoint_std_mc_m')):>16} {mm(p.get('endpoint_std_mc_m')):>16}\n"
              f"  end-point std pred (mm) {mm(o.get('endpoint_std_pred_m')):>16}\n"
              f"  hit rate                {o.get('hit_rate', float('nan')):>16.2f} {p.get('hit_rate') or float('nan'):>16.2f}\n"
              f"  effort                  {o.get('effort', float('nan')):>16.3f} {p.get('effort') or float('nan'):>16.3f}\n"
              f"  co-contraction index    {o.get('cocontraction_index', float('nan')):>16.3f} "
              f"{p.get('cocontraction_index') or float('nan'):>16.3f}\n"
              f"  re-plan delay           median {(d.get('median') or float('nan')) * 1e3:.1f} ms, max "
              f"{(d.get('max') or float('nan')) * 1e3:.1f} ms; {rp.get('deadline_misses')} of "
              f"{rp.get('replans')} deadlines missed{in_stalls(rp)}; figure {rows[key].get('replan_figure')}",
              flush=True)
    (out / "replan_summary.json").write_text(json.dumps(side, indent=2, default=float))
    print(f"[demo --replan] done in {time.time() - t_start:.1f} s; report {out / 'report.md'}")
    return 0
