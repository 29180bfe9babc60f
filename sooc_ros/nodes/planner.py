"""planner_node (node name sooc_planner): plan requests in, open-loop commands and moments out.

Request policy: latest wins. One solve runs at a time on a worker thread; a request arriving while
one is pending (not yet started) replaces it, and the replaced one gets a WARN "superseded" status.
"""
from __future__ import annotations

import time
from typing import Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import ParameterType as PT
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import MarkerArray

from ..core import PROPAGATIONS
from ..core.codegen import abort_compiles
from ..core.transcription import TRANSCRIPTIONS
from ..models.arm6 import NOISE_LEVELS, ReachingTask
from ..planning import ArmPlanningService, PlannerConfig, PlanOutcome, PlanRequest
from . import conversions as C
from . import markers as M
from .common import LatestWins, declare_parameters, parse_cli, spin_node
from .qos import qos_latched, qos_reliable  # noqa: F401 - part of this module's interface too
from .qos import topic_qos
from .. import contract as T
from .common import check_parameter as check_table

NODE_NAME = "sooc_planner"
from ..planning import CORES  # noqa: E402 (re-exported)
REQUEST_QUEUE = T.REQUEST_QUEUE  # initial_state reader depth (requests waiting for the executor)


_T = ReachingTask()
# name: (default, type, description, lo, hi)
PARAMETERS = {
    "model": ("arm6", PT.PARAMETER_STRING, "model name (only arm6 is served by this node)", None, None),
    "model_parameters": ("arm6.yaml", PT.PARAMETER_STRING,
                         "model parameter YAML: a path or a file in the package's config/", None, None),
    "task.T": (_T.T, PT.PARAMETER_DOUBLE, "movement duration (s)", 0.05, 10.0),
    "task.N": (_T.N, PT.PARAMETER_INTEGER, "number of control intervals", 4, 400),
    "task.q_var": (_T.q_var, PT.PARAMETER_DOUBLE, "variance weight of eq. 37", 0.0, 1e8),
    "task.alpha": (_T.alpha, PT.PARAMETER_DOUBLE, "hand-acceleration cost weight", 0.0, 1e6),
    "task.sigma": (list(_T.sigma), PT.PARAMETER_DOUBLE_ARRAY,
                   "noise magnitude per joint (rad/s^2/sqrt(Hz) at acceleration level)", 0.0, 100.0),
    "task.noise_level": (_T.noise_level, PT.PARAMETER_STRING, "acceleration or torque", None, None),
    "task.u_min": (_T.u_min, PT.PARAMETER_DOUBLE, "lower activation bound", 0.0, 100.0),
    "task.u_max": (_T.u_max, PT.PARAMETER_DOUBLE, "upper activation bound (inf = none)", 0.0, float("inf")),
    "task.target_hand": (list(_T.target_hand), PT.PARAMETER_DOUBLE_ARRAY,
                         "hand target (m) used until a target message arrives", -1.0, 1.0),
    "default_covariance": ([0.0] * 16, PT.PARAMETER_DOUBLE_ARRAY,
                           "4x4 row-major initial covariance used until initial_covariance arrives",
                           -10.0, 10.0),
    "propagation": ("taylor1", PT.PARAMETER_STRING, f"one of {PROPAGATIONS[:3]}", None, None),
    "solver.transcription": ("multiple_shooting", PT.PARAMETER_STRING, f"one of {TRANSCRIPTIONS}", None, None),
    "solver.max_iter": (500, PT.PARAMETER_INTEGER, "Ipopt iteration limit", 1, 100000),
    "solver.tol": (1e-8, PT.PARAMETER_DOUBLE, "Ipopt tolerance", 1e-14, 1.0),
    "solver.codegen": (True, PT.PARAMETER_BOOL, "compile the NLP to C once (cached on disk; first "
                       "build ~25 s, solves ~8x faster)", None, None),
    "solver.threads": (0, PT.PARAMETER_INTEGER, "threads evaluating the per-interval derivatives "
                       "(0: the faster of 1 and 2, measured at each build; 1: strictly serial; at "
                       "most the core count)", 0, CORES),
    "solver.nlp_scaling": ("none", PT.PARAMETER_STRING, "Ipopt nlp_scaling_method: none (the arm NLP "
                           "is well scaled; tol then applies unscaled) or gradient-based", None, None),
    "solver.barrier_tol_factor": (100.0, PT.PARAMETER_DOUBLE, "Ipopt barrier_tol_factor (a barrier "
                                  "sub-problem is solved at this times mu; Ipopt's default 10)", 1.0, 1e6),
    "max_solve_time": (10.0, PT.PARAMETER_DOUBLE, "wall-time limit of one solve (s)", 0.001, 3600.0),
    "warm_start": (True, PT.PARAMETER_BOOL, "warm-start each plan from the previous one", None, None),
    "grid_error": (False, PT.PARAMETER_BOOL, "also solve each request on 2N intervals and report the "
                   "cost's grid error in plan_status (grid_error_cost_abs; about doubles the solve time)",
                   None, None),
}
CHOICES = {"model": ("arm6",), "task.noise_level": NOISE_LEVELS,
           "propagation": ("linear", "taylor1", "taylor2"), "solver.transcription": TRANSCRIPTIONS,
           "solver.nlp_scaling": ("none", "gradient-based")}


def check_parameter(name: str, value) -> Optional[str]:
    """None if value is acceptable for name, else the reason (field and bound)."""
    return check_table(PARAMETERS, name, value, CHOICES)


class PlannerNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        declare_parameters(self, PARAMETERS, CHOICES, read_only=("model",))
        self.service = ArmPlanningService(self._config_from_parameters())
        self.service.on_build = self._on_build
        self.service.ensure_arm()
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._shed = 0  # requests superseded so far (each got its WARN status)
        self._cov: Optional[np.ndarray] = None
        self._target: Optional[np.ndarray] = None

        self.pub_u = self.create_publisher(JointTrajectory, T.MUSCLE_COMMANDS, topic_qos(T.MUSCLE_COMMANDS))
        self.pub_mean = self.create_publisher(JointTrajectory, T.PREDICTED_MEAN, topic_qos(T.PREDICTED_MEAN))
        self.pub_cov = self.create_publisher(Float64MultiArray, T.PREDICTED_COVARIANCE, topic_qos(T.PREDICTED_COVARIANCE))
        self.pub_markers = self.create_publisher(MarkerArray, T.PLAN_MARKERS, topic_qos(T.PLAN_MARKERS))
        self.pub_stiffness = self.create_publisher(Float64MultiArray, T.PREDICTED_STIFFNESS,
                                                   topic_qos(T.PREDICTED_STIFFNESS))
        self.pub_hand_stiffness = self.create_publisher(Float64MultiArray, T.PREDICTED_HAND_STIFFNESS,
                                                        topic_qos(T.PREDICTED_HAND_STIFFNESS))
        self.pub_status = self.create_publisher(DiagnosticStatus, T.PLAN_STATUS, topic_qos(T.PLAN_STATUS))
        self.pub_diag = self.create_publisher(DiagnosticArray, T.DIAGNOSTICS, topic_qos(T.DIAGNOSTICS))
        # a deep reader queue: a burst waits here for the executor instead of being overwritten
        # unseen (at 1 kHz a depth-10 reader lost about half the requests, with no status)
        self.create_subscription(JointState, T.INITIAL_STATE, self._on_state, topic_qos(T.INITIAL_STATE))
        self.create_subscription(Float64MultiArray, T.INITIAL_COVARIANCE, self._on_cov,
                                 topic_qos(T.INITIAL_COVARIANCE))
        self.create_subscription(PointStamped, T.TARGET, self._on_target, topic_qos(T.TARGET))
        self._mean_msg, self._u_msg = C.TrajectoryBuilder(), C.TrajectoryBuilder()  # worker thread only
        self._jobs = LatestWins("sooc_planner_solver", self._solve, self._superseded, setup=self._build)
        self.get_logger().info("sooc_planner ready (latest-wins request policy)")

    # ---------------------------------------------------------------- parameters
    def _config_from_parameters(self, overrides: Optional[dict] = None) -> PlannerConfig:
        v = {n: self.get_parameter(n).value for n in PARAMETERS}
        v.update(overrides or {})
        task = ReachingTask.from_dict({
            "T": v["task.T"], "N": v["task.N"], "q_var": v["task.q_var"], "alpha": v["task.alpha"],
            "sigma": list(v["task.sigma"]), "noise_level": v["task.noise_level"],
            "u_min": v["task.u_min"], "u_max": v["task.u_max"],
            "target_hand": list(v["task.target_hand"])})
        if task.u_min > task.u_max:
            raise ValueError(f"task.u_min ({task.u_min}) exceeds task.u_max ({task.u_max})")
        P = ArmPlanningService.check_covariance(np.reshape(v["default_covariance"], (4, 4)), "default_covariance")
        return PlannerConfig(model_parameters=v["model_parameters"], task=task,
                             propagation=v["propagation"], transcription=v["solver.transcription"],
                             max_iter=int(v["solver.max_iter"]), tol=float(v["solver.tol"]),
                             max_solve_time=float(v["max_solve_time"]), warm_start=bool(v["warm_start"]),
                             grid_error=bool(v["grid_error"]),
                             codegen=bool(v["solver.codegen"]), threads=int(v["solver.threads"]),
                             nlp_scaling=str(v["solver.nlp_scaling"]),
                             barrier_tol_factor=float(v["solver.barrier_tol_factor"]),
                             default_covariance=P)

    def _on_set_parameters(self, params) -> SetParametersResult:
        changes = {}
        for p in params:
            reason = check_parameter(p.name, p.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            changes[p.name] = p.value
        try:
            cfg = self._config_from_parameters(changes)
            self.service.configure(cfg)
        except ValueError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    # ---------------------------------------------------------------- inputs
    def _on_cov(self, msg: Float64MultiArray) -> None:
        try:
            self._cov = self.service.check_covariance(C.square_matrix(msg, 4))
        except ValueError as exc:
            self._publish_status("ERROR", f"initial_covariance rejected: {exc}",
                                 {"category": "INVALID_REQUEST"}, stamp=(0, 0))

    def _on_target(self, msg: PointStamped) -> None:
        try:
            self._target = self.service.check_target([msg.point.x, msg.point.y])
        except ValueError as exc:
            self._publish_status("ERROR", f"target rejected: {exc}", {"category": "INVALID_REQUEST"},
                                 stamp=C.stamp_tuple(msg.header.stamp))

    def _on_state(self, msg: JointState) -> None:
        req = PlanRequest(names=list(msg.name), position=list(msg.position),
                          velocity=list(msg.velocity), covariance=self._cov, target=self._target,
                          stamp=C.stamp_tuple(msg.header.stamp), received=time.monotonic())
        try:
            self.service.validate(req)
        except ValueError as exc:
            self._publish_status("ERROR", str(exc), {"category": "INVALID_REQUEST"}, stamp=req.stamp)
            return
        self._jobs.submit(req)

    def _superseded(self, req: PlanRequest) -> None:
        self._shed += 1
        self._publish_status("WARN", "superseded", {"category": "SUPERSEDED", "superseded_total": self._shed},
                             stamp=req.stamp)

    # ---------------------------------------------------------------- solving
    def _on_build(self, reason: str, kernels: bool) -> None:
        codegen = self.service.config.codegen
        self.get_logger().info(f"building the {self.get_parameter('model').value} NLP ({reason})"
                               + ("; its kernels compile first unless the compile cache has this "
                                  "structure (about 12 s on 2 cores)" if codegen and kernels else
                                  "; the compiled kernels serve it (no compile)" if not kernels else ""))

    def _build(self) -> None:
        try:
            solver = self.service.ensure_built()
            if self.service.build_warning:
                self.get_logger().warning(self.service.build_warning)
            timings = self.service.thread_timings
            self.get_logger().info(f"NLP built in {solver.build_time:.2f} s"
                                   + (f" (compiled in {solver.compile_time:.1f} s)" if solver.compiled_now else "")
                                   + (f"; {solver.threads} thread(s), measured: " + ", ".join(
                                       f"{k}: {v * 1e3:.2f} ms" for k, v in timings.items())
                                      if self.service.config.threads == 0 and timings else ""))
        except Exception as exc:  # noqa: BLE001 - reported, node stays up
            self.get_logger().error(f"building the NLP failed: {exc}")

    def _solve(self, req: PlanRequest) -> None:
        try:
            outcome = self.service.plan(req)
        except Exception as exc:  # noqa: BLE001 - a solver crash must not kill the node
            outcome = PlanOutcome(req, None, "ERROR", "SOLVER_FAILURE", f"SOLVER_FAILURE: {exc}")
        if self._jobs.running:
            self._publish(outcome)

    def _publish(self, out: PlanOutcome) -> None:
        stamp = out.request.stamp
        if out.plan is not None:
            plan = out.plan
            # N+1 points: u_k on [t_k, t_k+1); the last point marks T and repeats u_{N-1}
            u = np.vstack([plan.u, plan.u[-1:]])
            self.pub_cov.publish(C.covariance_series(plan.cov, stamp))
            self.pub_mean.publish(self._mean_msg.build(self.service.joint_names, plan.t, plan.mean[:, :2],
                                                       stamp, velocities=plan.mean[:, 2:4],
                                                       frame_id="shoulder"))
            self.pub_u.publish(self._u_msg.build(self.service.muscle_names, plan.t, u, stamp))
            self.pub_stiffness.publish(C.covariance_series(out.impedance.joint_stiffness, stamp))
            self.pub_hand_stiffness.publish(C.covariance_series(out.impedance.hand_stiffness, stamp))
            self.pub_markers.publish(M.plan_markers(out.scene, stamp))
        values = {"category": out.category, **out.values}
        if out.request.received is not None:  # request received -> plan published, builds included
            values["wait_s"] = time.monotonic() - out.request.received
        self._publish_status(out.level, out.message, values, stamp)

    def _publish_status(self, level: str, message: str, values: dict, stamp) -> None:
        values = {"request_stamp": C.stamp_str(stamp), **values}
        st = C.diagnostic(f"{self.get_name()}: plan", level, message, values, hardware_id="arm6")
        self.pub_status.publish(st)
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [st]
        self.pub_diag.publish(arr)

    def close(self) -> bool:
        """False if the worker is still busy (see spin_node); a compile it runs is stopped."""
        ended = self._jobs.close()
        if not ended:
            abort_compiles()
        return ended


def main(argv=None) -> int:
    argv = parse_cli("planner_node", "SOOC planner: initial_state requests -> open-loop muscle "
                     "commands with predicted mean and covariance.", argv)
    return spin_node(PlannerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
