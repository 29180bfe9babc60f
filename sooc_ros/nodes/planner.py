"""planner_node (node name sooc_planner): plan requests in, open-loop commands and moments out.

``model`` (read-only, set at start) picks the model (built-in, installed entry point,
``package.module:attribute``); planning.PlanningService serves it, with ``task.<field>``
parameters generated from the model's task dataclass, a parameter per task-file key of the model,
and defaults from its task file (``task_file``). Topic names and QoS are the same for every
model; the messages are sized and named by the model (models.io.StateIO); a model's output series
(Model.outputs) are published as ``predicted_<name>``.

Request policy: latest wins. One solve runs at a time on a worker thread; a request arriving while
one is pending (not yet started) replaces it, and the replaced one gets a WARN "superseded" status.
"""
from __future__ import annotations

import gc
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from typing import Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import ParameterType as PT
from rcl_interfaces.msg import SetParametersResult
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray
from sooc_interfaces.msg import Plan as PlanMsg, PlanStatus

from ..core.codegen import abort_compiles
from ..models.base import DEFAULT, get_model
from ..planning import (CORES, PlanningService, PlanOutcome, PlanRequest, config_from_values, planner_settings,
                        refusal_code, refused_as)
from ..replanning import applicable
from . import conversions as C
from . import markers as M
from .cli import parse_cli
from .managed import ManagedNode
from .params import choices_of, declare_parameters, parameter_table
from .plan_action import INACTIVE, GetPlanServer, PlanMotionServer, log_outcome, typed_status
from .realtime import RealtimeWhileRunning
from .spin import spin_node
from .workers import Intake, LatestWins, TakingWorker, OwnSubscriptions
from .qos import qos_latched, qos_reliable  # noqa: F401 - part of this module's interface too
from .qos import reader_qos, topic_qos
from .. import contract as T
from .params import check_parameter as check_table

__all__ = ["PlannerNode", "PARAMETERS", "HEAD", "model_table", "check_parameter", "CORES", "main"]

NODE_NAME = "sooc_planner"
REQUEST_QUEUE = T.REQUEST_QUEUE  # initial_state reader depth (requests waiting for the executor)
CONFIGURE_WAIT = 1.0  # s a parameter set waits for the model's code before it is accepted unseen


HEAD = {  # declared first: they decide the rest of the table
    "model": (DEFAULT, PT.PARAMETER_STRING, "the model: a built-in one (sooc models lists them), "
              "an installed model's name (entry-point group sooc_ros.models) or "
              "package.module:attribute; set at start", None, None),
    "task_file": ("", PT.PARAMETER_STRING, "task file (the format of `sooc plan`) whose values are "
                  "the task.* defaults; empty: the model's own; set at start", None, None),
}


def model_table(model, task_file: str = "") -> tuple[dict, dict]:
    """(parameters, choices) of the planner for a model: HEAD, then planning.planner_settings
    (task.<field> from its task dataclass, its task-file keys, the solver settings; defaults:
    its task file's)."""
    specs = planner_settings(model, task_file)
    table = {"model": (model.name, *HEAD["model"][1:]), "task_file": (task_file, *HEAD["task_file"][1:]),
             **parameter_table(specs)}
    return table, choices_of(specs)


PARAMETERS, CHOICES = model_table(get_model(DEFAULT))  # the default model's table (docs, planner.yaml)


def check_parameter(name: str, value, table: Optional[dict] = None, choices: Optional[dict] = None) -> Optional[str]:
    """None if value is acceptable for name, else the reason (field and bound)."""
    return check_table(PARAMETERS if table is None else table, name, value,
                       CHOICES if choices is None else choices)


class PlannerNode(ManagedNode):
    """The planner as a managed node (managed.ManagedNode): its parameters are declared at start;
    configure makes the planning service, its topics, action and service and builds the NLP (with
    autostart the build runs in the background and the first requests wait for it); it serves
    while active."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        declare_parameters(self, HEAD, read_only=tuple(HEAD))
        model = get_model(self.get_parameter("model").value)  # ValueError: one line, exit 2
        self.model = model
        self.model_name = model.name
        self.table, self.choices = model_table(model, self.get_parameter("task_file").value)
        declare_parameters(self, {k: v for k, v in self.table.items() if k not in HEAD},
                           self.choices)
        self.service = None  # configure makes it
        self._restoring = None  # the thread setting parameters back (a set from any other is checked)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.start()

    def make(self) -> None:
        """configure: the planning service, topics, workers, action and service (the NLP build
        starts on the solver thread; without autostart configure waits for it)."""
        self.service = PlanningService(self._config_from_parameters())
        self.io, self.frame = self.service.io, self.service.frame
        self.service.on_build = self._on_build
        self.service.cache.progress = lambda text: self.get_logger().info(text)  # a long build's phases
        self._configurer = ThreadPoolExecutor(1, thread_name_prefix="sooc_planner_configure")
        self._configuring = threading.Event()  # set while it runs (close: a busy thread ends the process)
        # the parameter values of the configuration in effect: a change that fails after it was
        # accepted is set back to these (otherwise it stays shown, and every later rebuild reads it)
        self._good = {n: self.get_parameter(n).value for n in self.table}

        self._shed = 0  # requests superseded so far (each got its WARN status)
        self._cov: Optional[np.ndarray] = None
        self._target: Optional[np.ndarray] = None

        pub = self.publisher
        self.pub_u = pub(JointTrajectory, T.MUSCLE_COMMANDS, topic_qos(T.MUSCLE_COMMANDS))
        self.pub_mean = pub(JointTrajectory, T.PREDICTED_MEAN, topic_qos(T.PREDICTED_MEAN))
        self.pub_cov = pub(Float64MultiArray, T.PREDICTED_COVARIANCE, topic_qos(T.PREDICTED_COVARIANCE))
        self.pub_markers = pub(MarkerArray, T.PLAN_MARKERS, topic_qos(T.PLAN_MARKERS))
        self.pub_plan = pub(PlanMsg, T.PLAN, topic_qos(T.PLAN))  # the typed plan
        self.pub_outputs = {name: pub(Float64MultiArray, T.output_topic(name), topic_qos(T.output_topic(name)))
                            for name in self.service.output_names}  # the model's series (Model.outputs)
        self.pub_status = pub(DiagnosticStatus, T.PLAN_STATUS, topic_qos(T.PLAN_STATUS))
        self.pub_latest = pub(PlanStatus, T.LATEST_STATUS, topic_qos(T.LATEST_STATUS))
        self.pub_diag = pub(DiagnosticArray, T.DIAGNOSTICS, topic_qos(T.DIAGNOSTICS))
        self.subscription(Float64MultiArray, T.INITIAL_COVARIANCE, self._on_cov, topic_qos(T.INITIAL_COVARIANCE))
        self.subscription(PointStamped, T.TARGET, self._on_target, topic_qos(T.TARGET))
        # re-planning mode: measured states of simulated trials in, a trial's commands out
        self._replans = None
        self.pub_replanned = pub(JointTrajectory, T.REPLANNED_COMMANDS, topic_qos(T.REPLANNED_COMMANDS))
        self._new_plans: list = []  # (stamp ns, plan) published, for the re-plan worker
        self._replan_shed = 0
        # replan_priority (SCHED_FIFO) while the worker re-plans, normal scheduling for its
        # spin, predictions and references: kept real-time throughout, Linux's real-time
        # throttling stopped it for 45-50 ms every second (two or three misses each)
        self._realtime = RealtimeWhileRunning(
            lambda: self.service.config.replan_priority,
            lambda level, text: getattr(self.get_logger(), level)(f"re-plan worker (replan_priority): {text}"))
        # set while the re-planner serves the current configuration: a plan is published in
        # re-planning mode only then, so its first trials are served too
        self._replan_ready = threading.Event()
        self._built = threading.Event()  # the first build has ended (self._build_error: how)
        self._build_error: Optional[str] = None
        # the measured states go straight to the re-plan worker: it takes them from a
        # subscription of the node's own that its executor does not wait on (workers.OwnSubscriptions), the newest first
        self._io = OwnSubscriptions(self)
        self._replans = TakingWorker("sooc_planner_replan", self._replan, self._replan_superseded,
                                     self._io, JointState, self.resolve_topic_name(T.SIM_JOINT_STATES),
                                     reader_qos(T.SIM_JOINT_STATES), self._measured_job,
                                     setup=self._prepare_replans,
                                     spin=self.service.config.replan_spin, idle=self._replan_idle,
                                     listen=bool(self.service.config.replan))  # (subscribed once replan is on)
        self._jobs = LatestWins("sooc_planner_solver", self._solve, self._superseded, setup=self._build)
        # requests are taken by a thread of their own (no executor callback before the solve's
        # hand-over), which checks each at once, during a build or a solve too; its reader queue
        # is deep (topic_qos: REQUEST_QUEUE), so a burst waits there instead of being overwritten
        # unseen
        self._intake = Intake("sooc_planner_intake", self._io, JointState, self.resolve_topic_name(T.INITIAL_STATE),
                              topic_qos(T.INITIAL_STATE), self._on_state,
                              lambda exc: self.get_logger().error(f"{T.INITIAL_STATE} message not handled: {exc!r}"))
        # the planning action: the same requests with feedback, cancel and a result (plan_action)
        self._action = PlanMotionServer(self, self._jobs.submit, self._action_request, self.model_name, self.frame)
        self._get_plan = GetPlanServer(self, self._jobs.submit, self._action_request, self.model_name, self.frame)
        self.owned(self._action.destroy)
        self.owned(self._get_plan.destroy)
        if not self.autostart:  # a managed configure ends with the NLP built
            while not self._built.wait(0.1):
                if self.interrupted.is_set():
                    raise RuntimeError("stopped (SIGINT / SIGTERM) while the NLP was being built")
            if self._build_error:
                raise RuntimeError(f"building the NLP failed: {self._build_error}")
        self.get_logger().info(f"sooc_planner ready: model {self.model_name}, request initial_state names "
                               f"{list(self.io.position_names)} (latest-wins request policy)")

    def unmake(self) -> bool:
        """Stop the workers (a compile a build runs is stopped); True if they ended. The planning
        service goes with them."""
        configurer = getattr(self, "_configurer", None)
        if configurer is not None:
            configurer.shutdown(wait=False, cancel_futures=True)
        ended = True
        for worker in ("_intake", "_jobs", "_replans"):
            w = getattr(self, worker, None)
            if w is not None:
                ended = w.close() and ended
        configuring = getattr(self, "_configuring", None)
        ended = ended and not (configuring is not None and configuring.is_set())
        if not ended:
            abort_compiles()
            return False
        if getattr(self, "_io", None) is not None:
            self._io.destroy()
            self._io = None
        self.service = None
        return True

    # ---------------------------------------------------------------- parameters
    def _config_from_parameters(self, overrides: Optional[dict] = None):
        v = {n: self.get_parameter(n).value for n in self.table}
        v.update(overrides or {})
        return config_from_values(v, self.model)

    def _on_set_parameters(self, params) -> SetParametersResult:
        if self._restoring == threading.get_ident():  # the values in effect, set back (_configured_late)
            return SetParametersResult(successful=True)
        changes = {}
        for p in params:
            reason = check_parameter(p.name, p.value, self.table, self.choices)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            changes[p.name] = p.value
        try:
            cfg = self._config_from_parameters(changes)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if self.service is None:  # unconfigured: configure reads the values
            return SetParametersResult(successful=True)
        # a model's own code (its problems factory) runs off the executor: a set waits for it
        # CONFIGURE_WAIT s and is refused if it fails by then; a slower one is accepted, and if it
        # fails later that is an ERROR status and the previous configuration stays
        job = self._configurer.submit(self._configure, cfg)
        try:
            job.result(timeout=CONFIGURE_WAIT)
            self._good.update(changes)
        except FutureTimeout:
            job.add_done_callback(lambda f, ch=dict(changes): self._configured_late(f, ch))
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        except Exception as exc:  # noqa: BLE001 - whatever user code raised: refused, node up
            return SetParametersResult(successful=False, reason=f"{type(exc).__name__}: {exc}")
        return SetParametersResult(successful=True)

    def _configure(self, cfg) -> None:
        """On the configuring thread: the service takes cfg (the model's factory runs here)."""
        self._configuring.set()
        try:
            self.service.configure(cfg)
        finally:
            self._configuring.clear()
        if self._replans is not None:
            self._replans.spin = float(cfg.replan_spin)
        if self._replans is not None and cfg.replan:
            self._replans.listen()
            self._replan_ready.clear()
            self._replans.submit(("prepare",))  # the remaining horizons' NLPs, before a trial needs them

    def _configured_late(self, job, changes: dict) -> None:
        """A parameter change accepted before its configuration finished: kept if that succeeded,
        else set back to the values of the configuration in effect, said in the log and status."""
        from rclpy.parameter import Parameter

        names = sorted(changes)
        exc = job.exception()
        if exc is None:
            self._good.update(changes)
            return
        text = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
        back = {n: self._good[n] for n in names if n in self._good}
        self._restoring = threading.get_ident()
        try:
            self.set_parameters([Parameter(n, value=v) for n, v in back.items()])
        finally:
            self._restoring = None
        shown = ", ".join(f"{n} = {v!r}" for n, v in back.items())
        self.get_logger().error(f"parameter change {names} failed after it was accepted: {text}; "
                                f"the previous configuration stays ({shown} set back)")
        self._publish_status("ERROR", f"parameter change {names} failed: {text}; {shown} set back",
                             {"error_code": "CONFIGURE_FAILED"}, stamp=(0, 0))

    # ---------------------------------------------------------------- inputs
    def _on_cov(self, msg: Float64MultiArray) -> None:
        try:
            self._cov = self.service.check_covariance(C.square_matrix(msg, self.io.n))
        except ValueError as exc:
            self._publish_status("ERROR", f"initial_covariance rejected: {exc}",
                                 {"error_code": "INVALID_COVARIANCE"}, stamp=(0, 0))

    def _on_target(self, msg: PointStamped) -> None:
        try:
            self._target = self.service.check_target([msg.point.x, msg.point.y, msg.point.z])
        except ValueError as exc:
            self._publish_status("ERROR", f"target rejected: {exc}", {"error_code": "INVALID_TARGET"},
                                 stamp=C.stamp_tuple(msg.header.stamp))

    def _on_state(self, msg: JointState) -> None:
        """An initial_state message (on the intake thread): its request to the solver, or an
        INVALID_STATE / INVALID_COVARIANCE / INVALID_TARGET status naming the field."""
        req = PlanRequest(names=list(msg.name), position=list(msg.position),
                          velocity=list(msg.velocity), covariance=self._cov, target=self._target,
                          stamp=C.stamp_tuple(msg.header.stamp), received=time.monotonic())
        if not self.serving:  # inactive: said in the log (its publishers are off)
            log_outcome(self, "ERROR", "INACTIVE", INACTIVE, req.stamp)
            return
        try:
            with refused_as("INVALID_STATE"):
                C.checked_stamp(req.stamp, T.INITIAL_STATE)
            self.service.validate(req)
        except ValueError as exc:
            self._publish_status("ERROR", str(exc), {"error_code": refusal_code(exc)}, stamp=req.stamp)
            return
        self._jobs.submit(req)

    def _action_request(self, js: JointState, covariance, target) -> PlanRequest:
        """A planning-action goal or get_plan call as a request (no covariance or target: the
        topics', else the task's, as on the topic path)."""
        return PlanRequest(names=list(js.name), position=list(js.position), velocity=list(js.velocity),
                           covariance=self._cov if covariance is None else covariance,
                           target=self._target if target is None else target,
                           stamp=C.stamp_tuple(js.header.stamp), received=time.monotonic())

    def _superseded(self, req: PlanRequest) -> None:
        self._shed += 1
        self._publish_status("WARN", "superseded", {"error_code": "SUPERSEDED", "superseded_total": self._shed},
                             stamp=req.stamp)
        PlanMotionServer.finish(req, PlanOutcome(req, None, "WARN", "SUPERSEDED", "SUPERSEDED: a newer request came while it waited"))

    # ---------------------------------------------------------------- solving
    def _on_build(self, reason: str, kernels: bool) -> None:
        codegen = self.service.config.codegen
        self.get_logger().info(f"building the {self.model_name} NLP ({reason})"
                               + ("; its kernels compile first unless the compile cache has this "
                                  "structure (" + ("at -O0 in about 2 s, optimised (-O2, -march=native) in the background"
                                                   if self.service.config.tiered_compile else
                                                   "about 15 s on 2 cores") + ")" if codegen and kernels else
                                  "; the compiled kernels serve it (no compile)" if not kernels else ""))

    def _build(self) -> None:
        try:
            built = self.service.ensure_built()  # {problem label: Solver}
            if self.service.build_warning:
                self.get_logger().warning(self.service.build_warning)
            timings = self.service.thread_timings
            for label, solver in built.items():
                measured = timings.get(label, {}) if len(built) > 1 else timings
                self.get_logger().info(
                    (f"{label}: " if len(built) > 1 else "") + f"NLP built in {solver.build_time:.2f} s"
                    + (f" (compiled in {solver.compile_time:.1f} s)" if solver.compiled_now else "")
                    + (f"; {solver.threads} thread(s), measured: " + ", ".join(
                        f"{k}: {v * 1e3:.2f} ms" for k, v in measured.items())
                       if self.service.config.threads == 0 and measured else ""))
        except Exception as exc:  # noqa: BLE001 - reported, node stays up
            self._build_error = str(exc)
            self.get_logger().error(f"building the NLP failed: {exc}")
        finally:
            self._built.set()

    def _solve(self, req: PlanRequest) -> None:
        try:
            outcome = self.service.plan(req)
        except Exception as exc:  # noqa: BLE001 - a solver crash must not kill the node
            outcome = PlanOutcome(req, None, "ERROR", "SOLVER_FAILED", f"SOLVER_FAILED: {exc}")
        if outcome.plan is not None and self._replans is not None and self.service.config.replan \
                and not self._replan_ready.is_set():
            self.get_logger().info("re-planning mode: the plan waits for the re-planner's NLPs")
            self._replans.submit(("prepare",))
            self._replan_ready.wait(120.0)
        if self._jobs.running:
            try:
                self._publish(outcome)
            except Exception as exc:  # noqa: BLE001 - nothing a plan holds may stop this thread
                outcome = PlanOutcome(req, None, "ERROR", "SOLVER_FAILED",
                                      f"SOLVER_FAILED: publishing the plan failed: {exc}")
                self._publish_status(outcome.level, outcome.message, {"error_code": outcome.error},
                                     req.stamp)
        PlanMotionServer.finish(req, outcome)

    # ---------------------------------------------------------------- re-planning mode
    def _measured_job(self, msg: JointState):
        """The re-plan job of a measured state (on the re-plan worker), or None: not a trial's."""
        if not self.serving or not self.service.config.replan or not msg.header.frame_id.startswith("trial_"):
            return None
        return ("measured", C.stamp_tuple(msg.header.stamp), msg.header.frame_id,
                list(msg.name), list(msg.position), list(msg.velocity), time.monotonic())

    def _replan_superseded(self, job) -> None:
        """A measured state a newer one replaced before its re-plan: an empty reply (its trial
        goes on with the commands it has) and a status with the running count."""
        if job[0] != "measured":
            return
        self._replan_shed += 1
        _, stamp, frame = job[:3]
        self._empty_reply(stamp, frame)
        self._publish_status("WARN", "re-plan superseded by a newer measured state",
                             {"error_code": "REPLAN_SUPERSEDED", "trial": frame,
                              "replan_superseded_total": self._replan_shed}, stamp)

    def _empty_reply(self, stamp, frame: str) -> None:
        self.pub_replanned.publish(C.trajectory(self.io.control_names, np.zeros(0),
                                                np.zeros((0, len(self.io.control_names))),
                                                stamp, frame_id=frame))

    def _add_new_plans(self, rp) -> None:
        while self._new_plans:
            try:
                stamp_ns, plan = self._new_plans.pop(0)
            except IndexError:  # trimmed meanwhile by the thread that publishes
                return
            try:
                rp.add_plan(stamp_ns, plan)
            except ValueError:  # planned before a change of N or T: its trials are not re-planned
                pass

    def _replan_idle(self) -> bool:
        """Between re-plans (on the re-plan worker): newly published plans join the re-planner,
        which then makes the reference re-plan its trials' first re-plans warm-start from, and
        with replan_predict the prediction of the next re-plan (TrialReplanner.prepare)."""
        if not self.service.config.replan or not self.service.replanner_ready():
            return False
        try:
            rp = self.service.replanner()
            self._add_new_plans(rp)
            # a prediction yields to the measured state it prepares for as soon as it comes
            return rp.prepare(interrupt=self._replans.job_waiting)
        except Exception as exc:  # noqa: BLE001 - reported, the node stays up
            self.get_logger().error(f"re-planning mode: preparing a warm start failed: {exc}")
            return False

    def _prepare_replans(self) -> None:
        if self.service.config.replan:
            self._replan(("prepare",))

    def _replan(self, job) -> None:
        try:
            t0 = time.monotonic()
            fresh = not self.service.replanner_ready()
            rp = self.service.replanner()
            self._replan_ready.set()
            if fresh:
                self.get_logger().info(f"re-planning mode: the NLPs of {rp.ctrl.horizons} remaining "
                                       f"horizons built in {time.monotonic() - t0:.2f} s")
                # the NLPs are long-lived: out of the cyclic collector's sight, its full collections
                # stop traversing them (each took ~90 ms of a re-plan, 3 times per demo run)
                gc.freeze()
            self._add_new_plans(rp)
            if job[0] != "measured":
                return
            self._realtime.enter()
            _, stamp, frame, names, position, velocity, taken = job
            try:
                C.checked_stamp(stamp, T.SIM_JOINT_STATES)
                S, k = rp.locate(stamp[0] * 1_000_000_000 + stamp[1])
                x = self.io.state(names, position, velocity, np.zeros(self.io.n), field=T.SIM_JOINT_STATES)
            except ValueError as exc:
                self._publish_status("WARN", f"re-plan refused: {exc}", {"error_code": "REPLAN_REFUSED",
                                     "trial": frame}, stamp)
                return
            plan = rp.replan(S, frame, k, x, measured_at=taken)
            if not applicable(plan):  # an empty reply: the trial goes on with the commands it has
                self._empty_reply(stamp, frame)
                self._publish_status("WARN", f"re-plan failed: {plan.status}", {"error_code": "REPLAN_FAILED",
                                     "trial": frame, "node": k}, stamp)
                return
            h = rp.ctrl.h
            u = rp.reply_controls(plan)
            self.pub_replanned.publish(C.trajectory_cdr(self.io.control_names, (k + np.arange(u.shape[0])) * h,
                                                        u, stamp, frame_id=frame))
            if not plan.success:  # an iterate at the deadline (replanning.applicable)
                method = plan.meta.get("method", "?")
                res = plan.meta.get("replan" if method == "newton" else "ipm", {})
                self._publish_status("OK", f"re-plan stopped at its {rp.deadline_of(plan) * 1e3:g} ms "
                                     f"deadline: the {method} iterate applies",
                                     {"error_code": "REPLAN_DEADLINE", "trial": frame, "node": k,
                                      "method": method, "primal_inf": res.get("primal_inf", float("nan")),
                                      "dual_inf": res.get("dual_inf", float("nan"))},
                                     stamp)
        except Exception as exc:  # noqa: BLE001 - a failed re-plan is reported, the node stays up
            self._publish_status("ERROR", f"re-plan failed: {exc}", {"error_code": "REPLAN_FAILED"}, (0, 0))
        finally:
            self._realtime.leave()

    def _publish(self, out: PlanOutcome) -> None:
        stamp = out.request.stamp
        if out.plan is not None and self._replans is not None and self.service.config.replan:
            self._new_plans.append((stamp[0] * 1_000_000_000 + stamp[1], out.plan))
            del self._new_plans[:-16]  # the re-planner keeps 16 plans too
            gc.freeze()  # what this plan's NLP build made, as after the re-planner's (see _replan)
            self._replans.wake()  # it joins the re-planner now, not with its first measured state
        t0 = time.perf_counter()
        if out.plan is not None:
            plan = out.plan
            # N+1 points: u_k on [t_k, t_k+1); the last point marks T and repeats u_{N-1}
            u = np.vstack([plan.u, plan.u[-1:]])
            q, dq = self.io.split(plan.mean)
            self.pub_cov.publish(C.covariance_series(plan.cov, stamp))
            self.pub_mean.publish(C.trajectory_cdr(self.io.position_names, plan.t, q, stamp,
                                                   velocities=dq, frame_id=self.frame))
            self.pub_u.publish(C.trajectory_cdr(self.io.control_names, plan.t, u, stamp))
            for name, series in out.outputs.items():
                self.pub_outputs[name].publish(C.covariance_series(series, stamp))
            self.pub_plan.publish(C.plan_message(plan, stamp, self.model_name, self.frame, out.outputs))
            self.pub_markers.publish(M.plan_markers_cdr(out.scene, stamp, frame=self.frame))
        values = {"error_code": out.error, **out.values}
        if out.plan is not None:
            values["publish_s"] = time.perf_counter() - t0  # building and writing the plan's messages
        if out.request.received is not None:  # request received -> plan published, builds included
            values["wait_s"] = time.monotonic() - out.request.received
        self._publish_status(out.level, out.message, values, stamp)
        if out.plan is not None:
            self.get_logger().info(f"plan {C.stamp_str(stamp)}: {out.message}")

    def _publish_status(self, level: str, message: str, values: dict, stamp) -> None:
        """plan_status (values: "error_code", its contract.ERROR_CODES name, and what the outcome
        reports), /diagnostics, plan_status/latest (typed) and the log line of a failure."""
        values = {"request_stamp": C.stamp_str(stamp), "error_code": "NONE", **values}
        error = str(values["error_code"])
        log_outcome(self, level, error, message, stamp)
        st = C.diagnostic(f"{self.get_name()}: plan", level, message, values, hardware_id=self.model_name)
        self.pub_status.publish(st)
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self.pub_diag.publish(arr)
        self.pub_latest.publish(typed_status(self, level, error, message, stamp,
                                             self.model_name, values))

def main(argv=None) -> int:
    argv = parse_cli("planner_node", "SOOC planner: initial_state requests -> open-loop muscle "
                     "commands with predicted mean and covariance.", argv)
    return spin_node(PlannerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
