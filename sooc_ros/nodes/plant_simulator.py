"""plant_simulator_node (node name sooc_plant_simulator): runs published plans on the noisy plant.

``model`` (read-only, set at start) is any model of models.base, as the planner's. The plant is
the model's first problem: ``task.<field>`` and the model's file keys as the planner's (the
arm's model_parameters, sigma, noise level, activation bounds), ``system.<name>`` for each of its
system parameters (defaults: the task file's: set them apart from the planner's for model
mismatch); initial_state / initial_covariance are sized by the model. simulated/hand carries the
model's end point (the arm's hand; none for a model without an end point).

Batches: one plan = one batch of `trials` trials, run on a worker thread. A plan that arrives
mid-batch waits until the batch has finished (batches never mix plans); if several arrive, the
newest wins and each dropped one gets a WARN summary "superseded".
"""
from __future__ import annotations

import time
from collections import OrderedDict
from typing import Optional

import numpy as np

from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import ParameterType as PT
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray
from sooc_interfaces.msg import Plan as PlanMsg

from ..core.codegen import abort_compiles
from ..core.montecarlo import Cancelled
from ..models.base import DEFAULT, get_model
from ..simulation import NoReplanner, PlanMessageSet, PlantSimulator, SimulatorConfig, config_from_values, simulator_settings
from . import conversions as C
from . import markers as M
from .cli import parse_cli
from .managed import ManagedNode
from .pacing import AckPacer
from .params import check_parameter, choices_of, declare_parameters, parameter_table
from .spin import spin_node
from .workers import LatestWins, OwnSubscriptions, take, wait_on
from .qos import qos_latched, topic_qos
from .. import contract as T

NODE_NAME = "sooc_plant_simulator"
PLAN_QUEUE = T.PLAN_QUEUE  # reader depth of the three plan topics
ACK_TIMEOUT = 5.0  # s a batch waits for its readers' acknowledgements of a window (AckPacer)
PENDING_SETS = 16  # incomplete plan sets kept while their partner messages are awaited
HEAD = {  # declared first: they decide the rest of the table
    "model": (DEFAULT, PT.PARAMETER_STRING, "the plant's model (as the planner's model); set at start",
              None, None),
    "task_file": ("", PT.PARAMETER_STRING, "task file whose values are the task.*, system.*, "
                  "initial_state and initial_covariance defaults (empty: the model's own); set at start",
                  None, None),
}


def model_table(model, task_file: str = "") -> tuple[dict, dict]:
    """(parameters, choices) of the simulator for a model: HEAD, then simulation.simulator_settings
    (task.<field>, file keys, initial state and covariance, batch settings, system.<name>)."""
    specs = simulator_settings(model, task_file)
    table = {"model": (model.name, *HEAD["model"][1:]), "task_file": (task_file, *HEAD["task_file"][1:]),
             **parameter_table(specs)}
    return table, choices_of(specs)


PARAMETERS, CHOICES = model_table(get_model(DEFAULT))  # the default model's table (docs, simulator.yaml)


class PlantSimulatorNode(ManagedNode):
    """The plant simulator as a managed node (managed.ManagedNode): configure makes the plant,
    its topics and its batch worker; it runs batches while active."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        declare_parameters(self, HEAD, read_only=tuple(HEAD))
        model = get_model(self.get_parameter("model").value)  # ValueError: one line, exit 2
        self.model, self.model_name = model, model.name
        self.table, self.choices = model_table(model, self.get_parameter("task_file").value)
        declare_parameters(self, {k: v for k, v in self.table.items() if k not in HEAD}, self.choices)
        self.sim = None  # configure makes it
        self.add_on_set_parameters_callback(self._on_set)
        self.start()

    def make(self) -> None:
        self.sim = PlantSimulator(self._config())
        self.frame = self.sim.frame
        self._sets: dict[tuple, PlanMessageSet] = {}
        self._done: OrderedDict = OrderedDict()  # stamps already queued (bounded: a long run must not grow)
        pub, sub = self.publisher, self.subscription
        self.pub_js = pub(JointState, T.SIM_JOINT_STATES, topic_qos(T.SIM_JOINT_STATES))
        self.pub_hand = pub(PointStamped, T.SIM_HAND, topic_qos(T.SIM_HAND))
        self.pub_trial = pub(JointTrajectory, T.SIM_TRIAL, topic_qos(T.SIM_TRIAL))
        self.pub_summary = pub(DiagnosticStatus, T.SIM_SUMMARY, topic_qos(T.SIM_SUMMARY))
        self.pub_markers = pub(MarkerArray, T.SIM_MARKERS, topic_qos(T.SIM_MARKERS))
        # deeper reader queues than the planner's depth-1 writers: plans every few ms wait here
        # for the executor instead of overwriting each other unseen (3 of 250 plans at 20 ms got
        # no summary); a late joiner still gets only the latched last plan
        sub(JointTrajectory, T.MUSCLE_COMMANDS, self._on_commands, qos_latched(PLAN_QUEUE))
        sub(JointTrajectory, T.PREDICTED_MEAN, self._on_mean, qos_latched(PLAN_QUEUE))
        sub(Float64MultiArray, T.PREDICTED_COVARIANCE, self._on_cov, qos_latched(PLAN_QUEUE))
        # or the whole plan in one typed message: a stamp is simulated once, from whichever of
        # the two (the typed plan, or the three topics paired by stamp) completes it first
        sub(PlanMsg, T.PLAN, self._on_plan, qos_latched(PLAN_QUEUE))
        # closed-loop mode: the re-planning planner's replies to the measured states, taken by the
        # batch's own thread from a subscription of the node's own that its executor does not wait on
        # (workers.OwnSubscriptions): at each interval boundary a trial sees every reply DDS has received by then,
        # and a reply's arrival time is its DDS reception time (an executor callback added about
        # 1 ms, and a reply received but not yet dispatched missed its boundary)
        self._io = OwnSubscriptions(self)
        self._reply_sub = self._io.create_subscription(
            JointTrajectory, self.resolve_topic_name(T.REPLANNED_COMMANDS), lambda _: None,
            topic_qos(T.REPLANNED_COMMANDS))
        # the batch thread's alone (it takes the replies itself, _take_replies)
        self._cl_batch = None  # (plan stamp, h, N) of the closed-loop batch running
        self._cl_replies: dict = {}  # trial -> {k: (controls (K, m), arrival time.monotonic())}
        self._acks = AckPacer(ACK_TIMEOUT)  # the batch thread's own, new per batch (_publish_batch)
        self._jobs = LatestWins("sooc_simulator", self._batch,
                                lambda job: self._summary(job[0], "WARN", "superseded", {"category": "SUPERSEDED"}))
        self.get_logger().info("sooc_plant_simulator ready")

    def unmake(self) -> bool:
        """Stop the batch worker (a compile it runs is stopped); True if it ended."""
        jobs = getattr(self, "_jobs", None)
        if jobs is not None and not jobs.close():
            abort_compiles()
            return False
        if getattr(self, "_io", None) is not None:
            self._io.destroy()
            self._io = None
        self._jobs, self.sim = None, None
        return True

    def _config(self, overrides: Optional[dict] = None) -> SimulatorConfig:
        v = {n: self.get_parameter(n).value for n in self.table}
        v.update(overrides or {})
        return config_from_values(v, self.model)

    def _on_set(self, params) -> SetParametersResult:
        changes = {}
        for p in params:
            if p.name in self.table:
                reason = check_parameter(self.table, p.name, p.value, self.choices)
                if reason:
                    return SetParametersResult(successful=False, reason=reason)
                changes[p.name] = p.value
        try:
            sim = PlantSimulator(self._config(changes))
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if self.sim is not None:  # configured (else configure makes it from the values)
            self.sim = sim
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- inputs
    def _slot(self, stamp: tuple) -> PlanMessageSet:
        if self._done.get(stamp) == "plan":  # the typed plan of this stamp came first: its topics
            return PlanMessageSet(stamp)      # are the same plan (a slot nobody keeps)
        if stamp not in self._sets:
            self._sets[stamp] = PlanMessageSet(stamp)
            while len(self._sets) > PENDING_SETS:  # plans whose partners never came: said, not dropped
                self._incomplete(next(iter(self._sets)), f"{PENDING_SETS} newer plans are waiting")
        return self._sets[stamp]

    def _incomplete(self, stamp: tuple, why: str) -> None:
        old = self._sets.pop(stamp)
        missing = [n for n, v in ((T.MUSCLE_COMMANDS, old.u), (T.PREDICTED_MEAN, old.q),
                                  (T.PREDICTED_COVARIANCE, old.cov)) if v is None] \
            or [f"{T.PLAN} (feedback simulates the typed plan, which carries the gains)"]
        self._summary(old.stamp, "WARN", f"incomplete plan: {', '.join(missing)} never came ({why})",
                      {"trials": 0, "category": "INCOMPLETE"})

    def _on_commands(self, msg: JointTrajectory) -> None:
        stamp = C.stamp_tuple(msg.header.stamp)
        try:
            try:
                t, U, _ = C.trajectory_arrays(msg)
            except ValueError as exc:
                raise ValueError(f"muscle_commands: {exc}") from None
            pm = PlanMessageSet(stamp, muscle_names=list(msg.joint_names), t_u=t, u=U)
            self.sim.check_commands(pm)
        except ValueError as exc:
            self._error(stamp, str(exc))
            return
        slot = self._slot(stamp)
        slot.muscle_names, slot.t_u, slot.u = pm.muscle_names, t, U
        self._maybe_queue(stamp)

    def _on_mean(self, msg: JointTrajectory) -> None:
        stamp = C.stamp_tuple(msg.header.stamp)
        try:
            t, q, dq = C.trajectory_arrays(msg)
            self.sim.check_mean(msg.joint_names, q, dq)
        except ValueError as exc:
            self._error(stamp, f"predicted_mean: {exc}")
            return
        slot = self._slot(stamp)
        slot.joint_names, slot.t_m, slot.q, slot.dq = list(msg.joint_names), t, q, dq
        self._maybe_queue(stamp)

    def _on_cov(self, msg: Float64MultiArray) -> None:
        try:
            cov, stamp = C.covariance_series_arrays(msg)
        except ValueError as exc:
            self._error((0, 0), str(exc))
            return
        if stamp is None:
            self._error((0, 0), "predicted_covariance carries no stamp dimension")
            return
        try:
            self.sim.check_cov(cov)
        except ValueError as exc:
            self._error(stamp, str(exc))
            return
        self._slot(stamp).cov = cov
        self._maybe_queue(stamp)

    def _on_plan(self, msg) -> None:
        """A typed plan (sooc_interfaces/msg/Plan): the three topics' content in one message."""
        stamp = C.stamp_tuple(msg.header.stamp)
        if self._done.get(stamp) == "topics":  # the same plan, already complete from its topics
            return
        try:
            a = C.plan_arrays(msg)
            q, dq = self.sim.io.split(a["mean"])
            pm = PlanMessageSet(stamp, muscle_names=list(msg.control_names), t_u=a["t"],
                                u=np.vstack([a["controls"], a["controls"][-1:]]),
                                joint_names=list(self.sim.io.position_names), t_m=a["t"], q=q, dq=dq,
                                cov=a["covariance"], gains=a.get("gains"),
                                closed_loop_cov=a.get("closed_loop_covariance"))
            if list(msg.state_names) != list(self.sim.io.state_names):
                raise ValueError(f"state_names must be {list(self.sim.io.state_names)}, got {list(msg.state_names)}")
            self.sim.check_commands(pm)
            self.sim.check_cov(pm.cov)
        except ValueError as exc:
            self._error(stamp, f"plan: {exc}")
            return
        self._sets.pop(stamp, None)  # its topics' partial set: the same plan
        self._sets[stamp] = pm
        self._maybe_queue(stamp, source="plan")

    def _maybe_queue(self, stamp: tuple, source: str = "topics") -> None:
        slot = self._sets.get(stamp)
        if slot is None or not slot.complete(self.sim.config.use_plan_initial_state):
            return
        if source == "topics" and self.sim.config.feedback:  # the gains come with the typed plan only
            return
        for older in list(self._sets):  # begun before this one, complete after it: never (each
            if older == stamp:             # topic arrives in order; a depth-1 writer may drop one)
                break
            self._incomplete(older, f"the newer plan {C.stamp_str(stamp)} is complete")
        self._sets.pop(stamp)
        # a second plan with this stamp from the same source: simulated too, with a WARN
        reused = self._done.get(stamp, source) == source and stamp in self._done
        self._done[stamp] = source
        self._done.move_to_end(stamp)
        while len(self._done) > 1024:
            self._done.popitem(last=False)
        try:
            plan = self.sim.plan_from_messages(slot)
        except ValueError as exc:
            self._error(stamp, str(exc))
            return
        if reused:
            self.get_logger().warning(f"plan stamp {C.stamp_str(stamp)} re-used: a second plan with it "
                                      "is simulated too (its summary is a WARN)")
        if not self.serving:  # a managed simulator that is not active (its publishers are off)
            self.get_logger().warning(f"plan {C.stamp_str(stamp)} not simulated: the simulator is not active "
                                      "(`ros2 lifecycle set <node> activate`)")
            return
        self._jobs.submit((stamp, plan, self.sim, reused))

    # ---------------------------------------------------------------- closed loop
    def _take_replies(self, keep: bool = True) -> None:
        """Every reply waiting in the subscription, each stamped with its DDS reception time (on
        time.monotonic()'s clock); keep False: dropped."""
        while True:
            got = take(self._reply_sub)
            if got is None:
                return
            msg, info = got
            if not keep:
                continue
            received = (info or {}).get("received_timestamp") or 0
            arrived = time.monotonic()
            if received > 0:  # the system clock's ns: as long ago on the monotonic clock
                arrived -= min(max(0.0, (time.time_ns() - received) * 1e-9), 1.0)
            self._on_replanned(msg, arrived)

    def _on_replanned(self, msg: JointTrajectory, arrived: float) -> None:
        batch = self._cl_batch
        if batch is None or not msg.header.frame_id.startswith("trial_"):
            return
        S, h, N = batch
        stamp = C.stamp_tuple(msg.header.stamp)
        try:
            i = int(msg.header.frame_id[6:])
            t_rel = C.stamp_to_seconds(stamp) - C.stamp_to_seconds(S)
            k = int(round(t_rel / h))
            t, U, _ = C.trajectory_arrays(msg)
            if not len(t):  # the re-plan failed: the trial keeps its commands
                t = np.array([k * h])
            if not 0 < k < N or abs(t_rel - k * h) > 1e-6 or abs(t[0] - k * h) > 1e-6:
                raise ValueError(f"stamp / first time_from_start ({t_rel:.6f} / {t[0] if len(t) else None} s) "
                                 f"are not the node of a measured state of this batch")
            U = self.sim.io.controls(msg.joint_names, U, T.REPLANNED_COMMANDS)
            if not np.all(np.isfinite(U)) or np.any(U < self.sim.u_lo - 1e-9) or np.any(U > self.sim.u_hi + 1e-9):
                raise ValueError("controls are not finite or outside the model's bounds")
        except ValueError as exc:
            self.get_logger().warning(f"{T.REPLANNED_COMMANDS} {msg.header.frame_id} refused: {exc}")
            return
        self._cl_replies.setdefault(i, {})[k] = (U, arrived)

    def _run_closed_loop(self, stamp, plan, sim):
        h = float(plan.t[1] - plan.t[0])
        self._take_replies(keep=False)  # late replies to an earlier batch's states
        self._cl_batch, self._cl_replies = (stamp, h, plan.N), {}
        q_names = list(sim.io.position_names)

        def send(i, k, y):
            q, dq = sim.io.split(y)
            js = JointState(name=q_names, position=q.tolist(), velocity=[] if dq is None else dq.tolist())
            js.header.stamp, js.header.frame_id = C.to_time(C.add_seconds(stamp, k * h)), f"trial_{i}"
            self.pub_js.publish(js)  # paced by the loop itself: a wait for acknowledgements would delay it

        def wait(i, k, timeout):
            end = time.monotonic() + timeout
            while self._jobs.running:
                self._take_replies()
                if k in self._cl_replies.get(i, {}):
                    return self._cl_replies[i][k][0]
                if self._reply_sub.get_publisher_count() == 0:  # the planner is gone (or never came)
                    self.get_logger().warning(f"closed loop: no publisher of {T.REPLANNED_COMMANDS} (the "
                                              "re-planner) is matched; the batch goes on open loop")
                    raise NoReplanner()
                left = end - time.monotonic()
                if left <= 0:
                    return None
                wait_on(self.context, [self._reply_sub], [], min(left, 0.1))
            return None

        def replies(i):
            self._take_replies()
            return dict(self._cl_replies.get(i, {}))

        try:
            return sim.run_closed_loop(stamp, plan, send, wait, replies,
                                       cancelled=lambda: not self._jobs.running)
        finally:
            self._cl_batch = None

    # ---------------------------------------------------------------- batches
    def _batch(self, job) -> None:
        stamp, plan, sim, reused = job
        try:
            stream = bool(self.get_parameter("publish_stream").value)
            if sim.config.closed_loop:
                result = self._run_closed_loop(stamp, plan, sim)
                self._publish_batch(result, sim, False, reused)
                return
            result = sim.run(stamp, plan, fine=stream, cancelled=lambda: not self._jobs.running)
            self._publish_batch(result, sim, stream, reused)
        except Cancelled:  # the node is stopping
            pass
        except ValueError as exc:  # e.g. a stream too large for memory
            self._error(stamp, str(exc))
        except Exception as exc:  # noqa: BLE001 - a failed batch is reported, node stays up
            self._error(stamp, f"simulation failed: {exc}")

    def _publish_batch(self, result, sim: PlantSimulator, stream: bool, reused: bool = False) -> None:
        stamp, plan, mc = result.stamp, result.plan, result.mc
        joints = list(sim.io.position_names)
        rtf = float(self.get_parameter("real_time_factor").value)
        period = plan.T + sim.config.dt  # trial i runs in simulated time [i*period, i*period + T]
        # a burst longer than a writer's depth would overwrite messages its readers have not yet
        # received: each window (the writer's depth) waits for their acknowledgements. The last, partial
        # window is not waited for: without a full history Fast DDS asks for acknowledgements only
        # with its periodic heartbeat, and the summary would come up to 3 s later
        self._acks = AckPacer(ACK_TIMEOUT, cancelled=lambda: not self._jobs.running)
        for i in range(mc.samples):
            if not self._jobs.running:
                return
            path = mc.paths[i]
            if stream:
                self._stream_trial(i, stamp, i * period, mc.fine_t, mc.fine_paths[i], joints, sim, rtf)
            elif sim.model.endpoint is not None:  # without the stream, simulated/hand: each trial's end point
                end = sim.endpoint(path[-1])
                if end is not None:
                    self._publish_hand(C.add_seconds(stamp, i * period + plan.T), end)
            q, dq = sim.io.split(path)
            self._publish(self.pub_trial, C.trajectory_cdr(joints, plan.t, q, stamp, velocities=dq,
                                                           frame_id=f"trial_{i}"))
        if result.open_loop_paths is not None:  # closed loop: the same noise under the open-loop plan
            for i, path in enumerate(result.open_loop_paths):
                if not self._jobs.running:
                    return
                q, dq = sim.io.split(path)
                self._publish(self.pub_trial, C.trajectory_cdr(joints, plan.t, q, stamp, velocities=dq,
                                                               frame_id=f"open_loop_{i}"))
        self.pub_markers.publish(M.batch_markers_cdr(result.scene, stamp, frame=self.frame))
        summary = dict(result.summary)
        if self._acks.undelivered:
            summary["undelivered_messages"] = self._acks.undelivered
        if reused:
            self._summary(stamp, "WARN", f"{mc.samples} trials; plan stamp re-used: an earlier plan "
                          "with this stamp was simulated too", {**summary, "reused_stamp": True})
        elif "replans_unasked_no_replanner" in summary:
            self._summary(stamp, "WARN", f"{mc.samples} trials; the re-planner went away: "
                          f"{summary['replies_missing']} of {summary['replans']} re-plans missing "
                          f"({summary['replans_unasked_no_replanner']} not asked), those trials finished "
                          "open loop", summary)
        elif self._acks.undelivered:
            self._summary(stamp, "WARN", f"{mc.samples} trials; {self._acks.undelivered} messages were "
                          f"not acknowledged by every reliable subscriber within {ACK_TIMEOUT:g} s", summary)
        else:
            self._summary(stamp, "OK", f"{mc.samples} trials", summary)

    def _publish(self, pub, msg) -> None:
        pub.publish(msg)
        self._acks.published(pub)

    def _stream_trial(self, i, stamp, t0, t, X, joints, sim, rtf) -> None:
        hand = sim.endpoint(X)  # the model's end point, if it has one
        Q, DQ = sim.io.split(X)
        wall0 = time.monotonic()
        for j in range(t.shape[0]):
            if rtf > 0:
                delay = (t[j] / rtf) - (time.monotonic() - wall0)
                if delay > 0:
                    time.sleep(delay)
            st = C.to_time(C.add_seconds(stamp, t0 + float(t[j])))
            js = JointState(name=joints, position=Q[j].tolist(), velocity=[] if DQ is None else DQ[j].tolist())
            js.header.stamp, js.header.frame_id = st, f"trial_{i}"
            self._publish(self.pub_js, js)
            if hand is not None:
                self._publish_hand(st, hand[j])

    def _publish_hand(self, stamp, xy) -> None:
        pt = PointStamped()
        pt.header.stamp = stamp if not isinstance(stamp, tuple) else C.to_time(stamp)
        pt.header.frame_id = self.frame
        xyz = [float(x) for x in xy] + [0.0] * (3 - len(xy))
        pt.point.x, pt.point.y, pt.point.z = xyz
        self._publish(self.pub_hand, pt)

    def _error(self, stamp: tuple, message: str) -> None:
        self._summary(stamp, "ERROR", message, {"trials": 0})

    def _summary(self, stamp: tuple, level: str, message: str, values: dict) -> None:
        self.pub_summary.publish(C.diagnostic(f"{self.get_name()}: batch", level, message,
                                              {"plan_stamp": C.stamp_str(stamp), **values},
                                              hardware_id=self.model_name))
        text = f"batch of plan {C.stamp_str(stamp)}: {level} {message}"
        if level == "OK":  # (one severity per call site: rclpy refuses a call that changes it)
            self.get_logger().info(text)
        else:  # the summary itself says ERROR where it is one
            self.get_logger().warning(text)

def main(argv=None) -> int:
    argv = parse_cli("plant_simulator_node", "Runs published SOOC plans on the model's stochastic plant "
                     "and reports Monte Carlo statistics against the prediction.", argv,
                     example="--params-file config/simulator.yaml -r __ns:=/arm1")
    return spin_node(PlantSimulatorNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
