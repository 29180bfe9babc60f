"""ROS-free planning service behind the planner node, for every model (models.base.Model).

The node's ``model`` parameter names the model (built-in, installed entry point, or
``package.module:attribute``) and ``task_file`` the task file (the format of ``sooc plan``; the
model's own by default). Each setting of the model's task dataclass becomes a ``task.<field>``
parameter and each of its task-file keys (the arm's ``model_parameters``) a parameter of that
name, whose defaults are the file's values. A request (``initial_state``) sets the start: the
model's position coordinates by name, their velocities if the model has any (models.io.StateIO);
``initial_covariance`` sets P0 (else the task's), a ``target`` message fills the problem's
``target`` parameter when it has one (x, y, z for its first entries). A model with several
alternatives (two targets, say) has each solved and the cheaper plan published, as
``sooc plan`` chooses. What a model adds (request checks, outputs such as stiffness, its scene,
report values) comes from its hooks; every number the node reports is computed here.
"""
from __future__ import annotations

import dataclasses
import os
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import numpy as np

from . import contract
from .core import PROPAGATIONS, Plan
from .core import validation as V
from .core.errors import Cancelled, InvalidProblem
from .core.feedback import FeedbackDesigner
from .core.transcription import TRANSCRIPTIONS, KernelCache, fastest_threads
from .models.base import DEFAULT, Model, ModelError, call_hook, get_model
from .models.io import StateIO
from .models.tasks import TaskSpec, model_task_file, node_config, task_settings, task_spec
from .replanning import ShrinkingHorizon, horizon_options, trial_replanner
from .scene import PlanScene, state_scene
from .settings import setting, settings

__all__ = ["CORES", "PlannerConfig", "PlanRequest", "PlanOutcome", "PlanningService", "RequestError", "classify_status",
           "refusal_code", "refused_as", "planner_settings", "config_from_values"]

CORES = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "Newton_Converged", "Newton_Acceptable",
                    "IPM_Converged", "IPM_Acceptable")
COV_LIMIT = 1e6  # |initial_covariance entry| accepted where the model's check sets no bound


def classify_status(ipopt_status: str) -> str:
    """A solver's return status -> the error-code name (contract.ERROR_CODES): NONE, TIMEOUT,
    ITERATION_LIMIT, INFEASIBLE or SOLVER_FAILED."""
    if ipopt_status in SUCCESS_STATUSES:
        return "NONE"
    if "Time" in ipopt_status:
        return "TIMEOUT"
    if ipopt_status == "Maximum_Iterations_Exceeded":
        return "ITERATION_LIMIT"
    if "Infeasible" in ipopt_status or ipopt_status == "Restoration_Failed":
        return "INFEASIBLE"
    return "SOLVER_FAILED"


class RequestError(ValueError):
    """A request refused: ``error`` names its error code (contract.ERROR_CODES: INVALID_STATE,
    INVALID_COVARIANCE, INVALID_TARGET, INVALID_REQUEST); the message names the field and the bound."""

    def __init__(self, error: str, message: str) -> None:
        contract.error_code(error)
        super().__init__(message)
        self.error = error


def refusal_code(exc: Exception) -> str:
    """The error-code name of a refused request's exception (INVALID_REQUEST unless it says)."""
    return getattr(exc, "error", "INVALID_REQUEST")


@contextmanager
def refused_as(error: str):
    """A ValueError raised inside becomes a RequestError with this error code (one that already
    names its code keeps it)."""
    try:
        yield
    except RequestError:
        raise
    except ValueError as exc:
        raise RequestError(error, str(exc)) from exc


DEFAULT_MAX_SOLVE_TIME = 10.0  # s: the planner's limit of one solve where the task file sets none


@dataclass
class PlannerConfig:
    """The planner's settings (see the module docstring and config/planner.yaml for meanings and
    units). model, task_file: set at start; task: task-field values over the task file's
    (parameter task.<field>); files: the model's task-file keys over the file's (the arm's
    model_parameters). Each field made with setting() is a planner node parameter; the defaults
    of propagation, nlp_scaling, barrier_tol_factor and max_solve_time are the task file's where
    it sets them (planner_settings)."""

    model: str = DEFAULT
    task_file: str = ""
    task: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    propagation: str = setting("", f"one of {PROPAGATIONS} (the task file's, else the model's default)",
                               choices=("",) + PROPAGATIONS)
    transcription: str = setting("multiple_shooting", f"one of {TRANSCRIPTIONS}",
                                 name="solver.transcription", choices=TRANSCRIPTIONS)
    max_iter: int = setting(500, "Ipopt iteration limit", 1, 100000, name="solver.max_iter")
    tol: float = setting(1e-8, "Ipopt tolerance", 1e-14, 1.0, name="solver.tol")
    max_solve_time: float = setting(0.0, "wall-time limit of one solve (s); 0: the task file's "
                                    f"solver.max_solve_time, else {DEFAULT_MAX_SOLVE_TIME:g} s", 0.0, 3600.0)
    warm_start: bool = setting(True, "warm-start each plan from the previous one")
    # also solve on 2N intervals: the cost's grid error in plan_status
    grid_error: bool = setting(False, "also solve each request on 2N intervals and report the "
                               "cost's grid error in plan_status (grid_error_cost_abs; about doubles "
                               "the solve time)")
    gains: bool = setting(False, "compute time-varying LQG feedback gains around each plan (the "
                          "task's cost as weights; core.feedback) and publish them in the typed plan "
                          "with the closed loop's predicted covariance")
    codegen: bool = setting(True, "compile the model's kernels to C once per structure (cached on "
                            "disk); N, T, weights, noise and bounds never compile", name="solver.codegen")
    tiered_compile: bool = setting(True, "a structure not in the compile cache is compiled at -O0 "
                                   "first (seconds) and planned with so, while the optimised kernels "
                                   "compile in the background; the next request after they are "
                                   "ready uses them", name="solver.tiered_compile")
    threads: int = setting(0, "threads evaluating the per-interval derivatives (0: the faster of 1 "
                           "and 2, measured at each build, or 2 where one cold solve takes longer "
                           "than core.transcription.FASTEST_THREADS_BUDGET; 1: strictly serial; at "
                           "most the core count)", 0, CORES, name="solver.threads")
    nlp_scaling: str = setting("", "Ipopt nlp_scaling_method (the Riccati methods follow both): none "
                               "(tol applies to the problem as written) or gradient-based (tol to "
                               "the problem scaled at the start); empty: the task file's, else "
                               "gradient-based", name="solver.nlp_scaling",
                               choices=("", "none", "gradient-based"))
    barrier_tol_factor: float = setting(0.0, "Ipopt barrier_tol_factor (a barrier sub-problem is "
                                        "solved at this times mu); 0: the task file's, else Ipopt's 10",
                                        0.0, 1e6, name="solver.barrier_tol_factor")
    replan: bool = setting(False, "re-planning mode: answer each measured state of a trial on "
                           "simulated/joint_states with the trial's remaining commands on "
                           "replanned_commands (shrinking horizon, warm-started)")
    replan_measurement_covariance: list = setting(
        description="re-planning mode: P0 of each re-plan, the measurement's covariance: n x n "
                    "row-major, or one number v for v times the identity", lo=-1e6, hi=1e6,
        factory=lambda: [0.0])
    replan_filter: bool = setting(False, "re-planning mode: each trial's measured states go through a "
                                  "Kalman filter (the model's moment dynamics, replan_measurement_covariance "
                                  "as the measurement's) and each re-plan starts from its estimate, with its "
                                  "error covariance as P0, instead of from the raw state")
    replan_time_limit: float = setting(0.0, "re-planning mode: a re-plan's deadline (s): Newton, "
                                       "then the warm-started interior-point method until then; an "
                                       "iterate close to a solution is published at the deadline (a "
                                       "real-time iteration; plan_status REPLAN_DEADLINE), else the "
                                       "re-plan goes on to a converged plan, late; 0: every re-plan "
                                       "converges", 0.0, 10.0)
    replan_lookahead: int = setting(1, "re-planning mode: each re-plan starts this many plan "
                                    "intervals after its measured state, from the state predicted "
                                    "there under the trial's current commands, which the reply "
                                    "repeats first (a reply takes effect only at an interval "
                                    "boundary after it arrived); 0: from the measured state", 0, 10)
    replan_spin: float = setting(0.03, "re-planning mode: after a re-plan the worker polls for "
                                 "the next measured state this long (s) before it sleeps, keeping "
                                 "its core busy (a solve on a core that has just slept runs "
                                 "slower); 0: it sleeps at once", 0.0, 1.0)
    replan_give_up: float = setting(0.05, "re-planning mode: a re-plan that has neither converged "
                                    "nor come close to a solution by then (s) gives up: an empty "
                                    "reply and a REPLAN_FAILED status, the trial keeps its commands, "
                                    "and the next measured state is served; 0: no limit (a re-plan "
                                    "that cannot converge runs every fallback, hundreds of ms)",
                                    0.0, 10.0)
    replan_soft_terminal: int = setting(4, "re-planning mode: a re-plan with at most this many "
                                        "intervals left plans with the task's terminal equality "
                                        "constraints as a penalty (replan_terminal_penalty times the "
                                        "squared residuals): a state that cannot reach the target in "
                                        "so few intervals gets the nearest plan, not a failed re-plan; "
                                        "0: every re-plan keeps the hard constraints", 0, 1000)
    replan_terminal_penalty: float = setting(1e8, "re-planning mode: the weight of that penalty, "
                                             "per squared unit of the constraints' residuals", 1e-6, 1e15)
    replan_predict: bool = setting(True, "re-planning mode: between re-plans the worker predicts "
                                   "the trial's next re-plan (from its newest re-plan's own mean at "
                                   "the next measured node), from which that state's re-plan then "
                                   "starts (fewer Newton steps under q_var > 0); the prediction "
                                   "yields to the measured state at once, runs on the worker's "
                                   "thread alone, and is made only while re-plans from the trial's "
                                   "plan take more than 4 Newton steps; "
                                   "false: re-plans start from the trial's newest re-plan")
    replan_priority: int = setting(0, "re-planning mode: the re-plan worker thread's SCHED_FIFO "
                                   "(real-time) priority, 1-99, while it re-plans (normal scheduling "
                                   "between re-plans: Linux throttles a real-time thread runnable "
                                   "for 950 ms of a second), where the system permits it (root, "
                                   "CAP_SYS_NICE or an rtprio limit; else a warning and normal "
                                   "scheduling); no thread of normal priority then delays a "
                                   "re-plan that is running; 0: normal scheduling", 0, 99)


    # what the problems are made from (a change makes them again), and what the solvers are
    # built with (a change re-assembles them around the same kernels); the other fields are read
    # per request or by the re-planner
    PROBLEM = ("model", "task_file", "task", "files", "propagation")
    SOLVER = ("transcription", "max_iter", "tol", "max_solve_time", "codegen", "threads",
              "nlp_scaling", "barrier_tol_factor")
    PER_REQUEST = ("warm_start", "grid_error", "gains", "tiered_compile", "replan", "replan_measurement_covariance",
                   "replan_filter",
                   "replan_time_limit", "replan_lookahead", "replan_spin", "replan_give_up",
                   "replan_soft_terminal", "replan_terminal_penalty",
                   "replan_predict", "replan_priority")

    def key(self, names: tuple) -> tuple:
        """The values of these fields, comparable (dicts and lists as sorted tuples)."""
        def plain(v):
            if isinstance(v, dict):
                return tuple(sorted((k, plain(x)) for k, x in v.items()))
            if isinstance(v, (list, tuple, np.ndarray)):
                return tuple(plain(x) for x in np.asarray(v, dtype=object).reshape(-1))
            return v
        return tuple(plain(getattr(self, n)) for n in names)

    def changes_from(self, other: Optional["PlannerConfig"]) -> str:
        """Why an NLP built for `other` does not serve this configuration ("first build" if none)."""
        if other is None:
            return "first build"
        a, b = dataclasses.asdict(other), dataclasses.asdict(self)
        diff = [f"{group}.{k} {a[group].get(k)!r} -> {v!r}" for group in ("task", "files")
                for k, v in b[group].items() if a[group].get(k) != v]
        diff = [d[6:] if d.startswith("files.") else d for d in diff]
        names = {f.name: (f.metadata.get("setting") or {}).get("name") or f.name
                 for f in dataclasses.fields(self)}  # the parameter names (solver.tol, ...)
        diff += [f"{names[k]} {a[k]!r} -> {b[k]!r}" for k in b if k not in ("task", "files") and a[k] != b[k]]
        return ", ".join(diff) or "unchanged"


def planner_settings(model: Model, task_file: str = "") -> list:
    """The planner's settings for a model (sooc_ros.settings.Setting): task.<field> for each
    setting of its task dataclass (defaults: the task file's), each of its task-file keys (a
    string: the file's value), then the solver settings, whose propagation, nlp_scaling and
    barrier_tol_factor and max_solve_time defaults are the task file's where it sets them."""
    cfg, _ = model_task_file(model, task_file)
    ipopt = dict((cfg.get("solver") or {}).get("ipopt") or {})
    defaults = PlannerConfig(
        model=model.name, propagation=str(cfg.get("propagation") or model.default_propagation),
        nlp_scaling=str(ipopt.get("nlp_scaling_method", "gradient-based")),
        barrier_tol_factor=float(ipopt.get("barrier_tol_factor", 10.0)),
        max_solve_time=task_max_solve_time(cfg))
    out = task_settings(model, cfg)
    for s in settings(defaults):
        if s.name == "propagation":
            s = dataclasses.replace(s, choices=PROPAGATIONS, description=f"one of {PROPAGATIONS}")
        elif s.name == "solver.nlp_scaling":
            s = dataclasses.replace(s, default=s.default or "gradient-based", choices=s.choices[1:])
        out.append(s)
    return out


def task_max_solve_time(cfg: dict) -> float:
    """A task file's solver.max_solve_time (s), else DEFAULT_MAX_SOLVE_TIME: the planner's limit of
    one solve where its own max_solve_time is 0. A value that is not a number > 0 is named."""
    return V.positive((cfg.get("solver") or {}).get("max_solve_time", DEFAULT_MAX_SOLVE_TIME),
                      "solver.max_solve_time")


def config_from_values(values: dict, model: Optional[Model] = None) -> PlannerConfig:
    """The configuration of the planner's parameter values (planner_settings' names)."""
    return node_config(PlannerConfig, values, model or get_model(values.get("model", DEFAULT)))


@dataclass
class PlanRequest:
    """One request: position names and values, velocities (or none: the task's), P0 (or None:
    the task's), target (or None: the task's), stamp."""

    names: Sequence[str]
    position: Sequence[float]
    velocity: Sequence[float]
    covariance: Optional[np.ndarray]
    target: Optional[Sequence[float]]
    stamp: tuple = (0, 0)
    received: Optional[float] = None  # time.monotonic() when the request arrived (for wait_s)
    # (spec, (m0, P0, params)) once validated: the solve trusts these typed values while the
    # task they were checked against is the current one
    valid: Optional[tuple] = None
    # a request with a handle (the planning action): progress(method, iteration, primal_inf,
    # dual_inf, objective) at each iteration, cancelled() asked there (truthy: the solve stops;
    # its outcome's error code is the value when it is one, PREEMPTED, else CANCELED)
    progress: Optional[Callable] = None
    cancelled: Optional[Callable[[], bool]] = None
    done: Optional[object] = None  # the action's future the node completes with the outcome


@dataclass
class PlanOutcome:
    request: PlanRequest
    plan: Optional[Plan]
    level: str  # OK / WARN / ERROR
    error: str  # its error-code name (contract.ERROR_CODES): NONE, INVALID_STATE, TIMEOUT, ...
    message: str
    values: dict = field(default_factory=dict)
    outputs: dict = field(default_factory=dict)  # with a plan: the model's series (Model.outputs)
    scene: Optional[PlanScene] = None  # with a plan: what plan_markers draw


class PlanningService:
    """Builds the model's NLP(s) once per configuration around kernels compiled once per
    structure (a KernelCache: N, T, weights, noise and bounds never compile), and solves
    requests on them. Thread-safe: configure() from one thread (the node's executor), builds
    and solves from another."""

    def __init__(self, config: Optional[PlannerConfig] = None) -> None:
        config = config or PlannerConfig()
        self._lock = threading.Lock()  # the configuration: held for an assignment, never for a build
        self._build_lock = threading.Lock()  # one build at a time
        self.cache = KernelCache(codegen=config.codegen, tiered=config.tiered_compile)
        # told why and whether new kernels are built, before each build
        self.on_build: Optional[Callable[[str, bool], None]] = None
        self.build_warning: Optional[str] = None
        self.thread_timings: dict = {}  # threads 0: {threads: s of its fastest cold solve}
        self.last_good: dict = {}  # label -> Plan
        self._solvers: Optional[dict] = None
        self._built_for = None
        self._replanner, self._replanner_for = None, None  # re-planning mode (replanner())
        self._designers: dict = {}  # problem label -> core.feedback.FeedbackDesigner (gains)
        self.config: Optional[PlannerConfig] = None
        self.configure(config)

    def configure(self, config: PlannerConfig) -> None:
        """Take a new configuration (the task and its problems built now, so a bad value fails
        here, naming it); the NLP is re-assembled on the next request."""
        old = self.config
        if old is not None and old.key(PlannerConfig.PROBLEM) == config.key(PlannerConfig.PROBLEM):
            model, spec, io = self.model, self.spec, self.io  # the same problems (warm_start, tol, ...)
        else:
            model = get_model(config.model)
            cfg, path = model_task_file(model, config.task_file)
            cfg = {**cfg, **config.files}
            spec = task_spec(model, cfg, path, config.task, config.propagation or None)
            task_max_solve_time({"solver": spec.solver})  # a bad one fails here, named
            io = StateIO.of(model, spec.problem.system)
        for label, pb in spec.problems.items():
            if (tuple(pb.system.state_names), tuple(pb.system.control_names)) != (io.state_names, io.control_names):
                raise ValueError(f"model {model.name!r}: problem {label!r} has other state or "
                                 "control names than the first; one topic layout serves them all")
        with self._lock:
            previous = (self.config, getattr(self, "spec", None), getattr(self, "io", None), getattr(self, "model", None))
            self.config, self.spec, self.io, self.model = config, spec, io, model
            try:  # refused now, naming the parameter, not at the first request or re-plan
                self._check(spec.problem.P0, "task.P0")
                self.measurement_covariance(config.replan_measurement_covariance)
            except ValueError:
                self.config, self.spec, self.io, self.model = previous
                raise

    @property
    def n(self) -> int:
        return self.io.n

    @property
    def frame(self) -> str:
        """The frame of the plan's mean and markers: the model's, else its name."""
        return self.model.frame or self.model.name

    @property
    def output_names(self) -> tuple:
        """The series a plan carries besides mean and covariance (Model.outputs)."""
        return tuple(self.model.output_names) if self.model.outputs else ()

    def needs_kernels(self, spec: TaskSpec, codegen: bool) -> bool:
        return any(not self.cache.has(pb, int(spec.solver.get("substeps", 1)), codegen)
                   for pb in spec.problems.values())

    def _solver_options(self, cfg: PlannerConfig, spec: TaskSpec) -> dict:
        kw = {k: v for k, v in spec.solver.items() if k not in ("ipopt", "threads", "codegen")}
        ipopt = dict(spec.solver.get("ipopt") or {})
        ipopt.update(max_iter=int(cfg.max_iter), tol=float(cfg.tol))
        if cfg.nlp_scaling:
            ipopt["nlp_scaling_method"] = cfg.nlp_scaling
        if cfg.barrier_tol_factor:
            ipopt["barrier_tol_factor"] = float(cfg.barrier_tol_factor)
        kw.update(transcription=cfg.transcription,
                  max_solve_time=float(cfg.max_solve_time) or task_max_solve_time({"solver": spec.solver}),
                  ipopt=ipopt, codegen=cfg.codegen)
        return kw

    def ensure_built(self) -> dict:
        """{label: Solver} for the current configuration (assembled in milliseconds when the
        structure's kernels exist; compiled once per structure otherwise). A configure() during
        the build is not blocked; the next call builds for it."""
        with self._build_lock:
            with self._lock:
                cfg, spec = self.config, self.spec
            self.cache.tiered = cfg.tiered_compile
            upgraded = self.cache.upgrade()  # a tiered build's optimised kernels, once ready
            key = (id(spec), cfg.key(PlannerConfig.SOLVER))
            same = self._solvers is not None and self._built_for[1] == key and self._built_for[2] is spec
            if same and not upgraded:
                return self._solvers
            if self.on_build is not None:
                self.on_build("the optimised kernels are ready" if same else
                              cfg.changes_from(self._built_for[0] if self._built_for else None),
                              self.needs_kernels(spec, cfg.codegen))
            self.cache.warnings.clear()
            solvers, timings = {}, {}
            for label, pb in spec.problems.items():
                kw = self._solver_options(cfg, spec)
                if cfg.threads == 0 and cfg.transcription == "multiple_shooting":
                    codegen = kw.pop("codegen")
                    kernels = self.cache.kernels(pb, int(kw.get("substeps", 1)), codegen)
                    solvers[label], timings[label] = fastest_threads(
                        pb, kernels, tuple(range(1, min(2, CORES) + 1)), **kw)
                else:
                    solvers[label] = self.cache.solver(pb, threads=max(1, int(cfg.threads)), **kw)
                if cfg.warm_start:
                    solvers[label].warm_solver()  # now, not on the first warm-started plan
            self.build_warning = "; ".join(self.cache.warnings) or None
            self.thread_timings = next(iter(timings.values())) if len(timings) == 1 else timings
            # the tiered upgrade keeps the warm starts (the same NLP around faster kernels)
            self._solvers, self._built_for = solvers, (cfg, key, spec)
            if not same:
                self.last_good = {}
            return solvers

    # ---------------------------------------------------------------- re-planning mode
    def replanner(self):
        """The re-planning mode's replanning.TrialReplanner for the current configuration: the
        first problem's remaining horizons (ShrinkingHorizon.for_model), made on first use and
        again after a configuration change; call it from the worker that re-plans."""
        with self._lock:
            cfg, spec, model = self.config, self.spec, self.model
        if self._replanner_for is not cfg:
            P = self.measurement_covariance(cfg.replan_measurement_covariance)
            kw = self._solver_options(cfg, spec)
            kw.pop("codegen", None)
            ctrl = ShrinkingHorizon.for_model(
                model, spec.task, spec.context, spec.problem.propagation, measurement_cov=P,
                options={**kw, "transcription": "multiple_shooting"}, **horizon_options(cfg, CORES))
            self._replanner, self._replanner_for = trial_replanner(ctrl, cfg, self._replanner), cfg
        return self._replanner

    def replanner_ready(self) -> bool:
        """Whether replanner() serves the current configuration without building."""
        return self._replanner_for is self.config

    def measurement_covariance(self, values) -> np.ndarray:
        """replan_measurement_covariance as an n x n covariance (one number: times the identity)."""
        v = np.asarray(values, float).reshape(-1)
        if v.size == 1:
            v = v[0] * np.eye(self.n).reshape(-1)
        if v.size != self.n * self.n:
            raise ValueError(f"replan_measurement_covariance must have 1 or {self.n * self.n} values "
                             f"({self.n}x{self.n} row-major), got {v.size}")
        return self.check_covariance(v.reshape(self.n, self.n), "replan_measurement_covariance")

    # ---------------------------------------------------------------- validation
    def _check(self, value, field: str) -> None:
        """The model's own check of a request's value (Model.check), if it has one."""
        m = self.model
        if m.check is not None:
            call_hook(m.name, "check", m.check, self.spec.task, self.spec.context, field, value)

    def validate(self, req: PlanRequest):
        """(m0 (n,), P0 (n, n), params {} or {"target": ...}) or ValueError naming the field and
        the bound; kept on the request (``req.valid``) so that the solve does not check again."""
        spec = self.spec
        if req.valid is not None and req.valid[0] is spec:
            return req.valid[1]
        pb = spec.problem
        with refused_as("INVALID_STATE"):
            m0 = self.io.state(req.names, req.position, req.velocity, pb.m0)
            self._check(m0, "initial_state")
        with refused_as("INVALID_COVARIANCE"):
            P0 = pb.P0 if req.covariance is None else self.check_covariance(req.covariance)
        with refused_as("INVALID_TARGET"):
            params = {} if req.target is None else {"target": self.check_target(req.target)}
        req.valid = (spec, (m0, P0, params))
        return req.valid[1]

    def check_covariance(self, P, field: str = "initial_covariance") -> np.ndarray:
        """An n x n covariance: symmetric, PSD, entries bounded (the model's check, else
        COV_LIMIT); else ValueError naming field."""
        P0 = V.as_covariance(P, self.n, field)
        self._check(P0, field)
        if np.max(np.abs(P0)) > COV_LIMIT:
            raise ValueError(f"{field} entries must be <= {COV_LIMIT:g} in magnitude, got {np.max(np.abs(P0)):.3g}")
        return P0

    def target_size(self) -> int:
        """Entries of the problems' 'target' parameter (0: the model takes no target)."""
        p = self.spec.problem.parameters.get("target")
        return 0 if p is None else int(np.asarray(p).size)

    def check_target(self, xyz) -> np.ndarray:
        """A target message's (x, y, z) cut to the size of the problem's 'target' parameter, and
        the model's check of it (the arm: inside its reach)."""
        d = self.target_size()
        if d == 0:
            raise ValueError(f"model {self.io.model!r} takes no target (its problem has no 'target' parameter)")
        if d > 3:
            raise ValueError(f"model {self.io.model!r}: its target has {d} entries, a PointStamped carries 3")
        xyz = np.asarray(xyz, float).reshape(-1)
        if xyz.size not in (3, d):  # a point, as the target topic's; or the model's own size
            raise ValueError(f"target must be a point (x, y, z) or the model's {d} coordinate(s), "
                             f"got {xyz.size} value(s)")
        if np.any(np.abs(xyz[d:]) > 0):
            raise ValueError(f"target: model {self.io.model!r} takes {d} coordinate(s) (x"
                             f"{', y' if d > 1 else ''}{', z' if d > 2 else ''}); the others must be 0, got {xyz.tolist()}")
        target = V.as_vector(xyz[:d], d, "target")
        self._check(target, "target")
        return target

    # ---------------------------------------------------------------- solve
    def plan(self, req: PlanRequest) -> PlanOutcome:
        queued = None if req.received is None else time.monotonic() - req.received  # bench: node
        solvers = self.ensure_built()
        try:
            m0, P0, params = self.validate(req)
        except ValueError as exc:
            return PlanOutcome(req, None, "ERROR", refusal_code(exc), str(exc))
        warm_on = self.config.warm_start
        plans, spent, warmed = {}, 0.0, {}
        hooks = {"progress": req.progress, "cancelled": req.cancelled}
        try:
            for label, solver in solvers.items():
                warm = self.last_good.get(label) if warm_on else None
                plan = solver.solve(m0=m0, P0=P0, params=params or None, warm_start=warm, **hooks)
                spent += plan.solve_time
                warmed[label] = warm is not None
                if not plan.success and warm is not None:  # a bad warm start must not cost a plan
                    plan = solver.solve(m0=m0, P0=P0, params=params or None, **hooks)
                    spent += plan.solve_time
                    warmed[label] = False
                plans[label] = plan
        except Cancelled as exc:
            why = req.cancelled() if req.cancelled is not None else None
            error = why if why in ("CANCELED", "PREEMPTED") else "CANCELED"
            return PlanOutcome(req, None, "WARN", error, f"{error}: {exc}")
        ok = [k for k, p in plans.items() if p.success and classify_status(p.status) == "NONE"]
        label = min(ok, key=lambda k: plans[k].cost) if ok else next(iter(plans))
        plan = plans[label]
        target = params.get("target", self.spec.problems[label].parameters.get("target"))
        if target is not None:
            plan.meta["target"] = np.asarray(target, float).reshape(-1).tolist()
        values = {**self.report(plan, label, spent), "warm_started": warmed[label]}
        if queued is not None:
            values["queue_s"] = queued  # request received -> its solve started
        if len(plans) > 1:
            values.update({f"cost[{k}]": (p.cost if p.success else "failed") for k, p in plans.items()})
        if not ok:
            error = classify_status(plan.status)
            error = "SOLVER_FAILED" if error == "NONE" else error
            return PlanOutcome(req, None, "ERROR", error,
                               f"{error}: solver status {plan.status} after {plan.iterations} "
                               f"iterations in {spent:.3f} s", values)
        if self.config.grid_error:
            est = solvers[label].grid_error(plan)  # a cold solve on 2N intervals around the same kernels
            values.update(grid_error_cost_abs=est["cost_abs"], grid_error_cost_2N=est.get("cost_2N"),
                          grid_error_final_cov_rel=est.get("final_cov_rel_2N"))
        if self.config.gains:
            t0 = time.perf_counter()
            try:
                law = self._designer(label).law(plan, params or None)
                plan.gains, plan.closed_loop_cov = law.gains, law.cov
                values["gains_clip_risk"] = law.clip_risk()
            except InvalidProblem as exc:  # the plan stands; its status says why it has no gains
                values["gains_error"] = str(exc)
            values["gains_s"] = time.perf_counter() - t0
        for k in ok:
            self.last_good[k] = plans[k]
        plan.meta.update(stamp=list(req.stamp), label=label)
        t0 = time.perf_counter()
        try:
            outputs = self._outputs(plan)
            t1 = time.perf_counter()
            scene = self._scene(plan)
        except ModelError as exc:  # the model's hook, not the solver: no plan is published
            return PlanOutcome(req, None, "ERROR", "MODEL_FAILURE", f"MODEL_FAILURE: {exc}", values)
        values["outputs_s"], values["scene_s"] = t1 - t0, time.perf_counter() - t1  # (bench: node)
        return PlanOutcome(req, plan, "OK", "NONE", f"solved in {spent:.3f} s"
                           + (f" ({label}, the cheapest of {len(plans)})" if len(plans) > 1 else ""),
                           values, outputs=outputs, scene=scene)

    def _designer(self, label: str) -> FeedbackDesigner:
        """The feedback designer of a problem (built once per problem: its functions are
        symbolic, the gains of each plan numeric)."""
        problem = self.spec.problems[label]
        cached = self._designers.get(label)
        if cached is None or cached.problem is not problem:
            cached = self._designers[label] = FeedbackDesigner(problem)
        return cached

    def _outputs(self, plan: Plan) -> dict:
        m = self.model
        if m.outputs is None:
            return {}
        out = call_hook(m.name, "outputs", m.outputs, self.spec.task, plan, self.spec.context)
        if not isinstance(out, dict) or set(out) - set(m.output_names):
            raise ModelError(f"model {m.name!r}: its outputs returned {sorted(out) if isinstance(out, dict) else type(out).__name__}, "
                             f"expected a dict with keys among output_names {list(m.output_names)}")
        K = plan.mean.shape[0]
        checked = {}
        for k, v in out.items():  # a plug-in's series reaches publishers only whole and finite
            try:
                arr = np.asarray(v, float)
            except (TypeError, ValueError):
                arr = None
            if arr is None or arr.ndim != 3 or arr.shape[0] != K or 0 in arr.shape:
                got = type(v).__name__ if arr is None else f"shape {arr.shape}"
                raise ModelError(f"model {m.name!r}: its outputs[{k!r}] must be a ({K}, a, b) series "
                                 f"(one a x b matrix per node), got {got}")
            if not np.all(np.isfinite(arr)):
                raise ModelError(f"model {m.name!r}: its outputs[{k!r}] contains NaN or inf")
            checked[k] = arr
        return checked

    def _scene(self, plan: Plan) -> PlanScene:
        m = self.model
        if m.scene is None:
            return state_scene(self.io, plan.mean, plan.cov)
        target = plan.meta.get("target")
        scene = call_hook(m.name, "scene", m.scene, self.spec.task, plan, self.spec.context,
                          None if target is None else np.asarray(target, float))
        if not isinstance(scene, PlanScene):
            raise ModelError(f"model {m.name!r}: its scene returned a {type(scene).__name__}, expected a scene.PlanScene")
        return scene

    def report(self, plan: Plan, label: str, spent: float) -> dict:
        q_std = np.sqrt(np.clip(np.diag(plan.cov[-1]), 0, None))[list(self.io.positions)]
        return {
            "success": plan.success, "solver_status": plan.status, "iterations": plan.iterations,
            "method": plan.meta.get("method", "ipopt"), "solve_time_s": spent, "cost": plan.cost,
            **{f"cost.{k}": v for k, v in plan.cost_terms.items()},
            "model": self.io.model, "problem": label,
            "endpoint_mean": plan.mean[-1][list(self.io.positions)].tolist(),
            "endpoint_std_pred": q_std.tolist(),
            **(self.spec.report(plan) if plan.success else {}),
        }
