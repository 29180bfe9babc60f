"""ROS-free plant simulation behind the simulator node: command checks, batches, summaries.

The dynamics are the model's (the planner's definition, possibly with other numbers: task.*
fields, the model's file keys such as the arm's model_parameters, system parameters by name) and
the integration is the core's Monte Carlo engine, so a batch equals ``core.monte_carlo`` for the
seed. Any model of models.base serves (``model``: a built-in name, an installed entry point or
``package.module:attribute``); its first problem's system and control bounds are the plant's.
Summaries report the model's end point (models.endpoints: the arm's hand; else its positions).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .core import Plan, monte_carlo
from .core import validation as V
from .core.feedback import FeedbackLaw
from .core.montecarlo import SCHEMES, Stepper, MonteCarloResult, steps_per_interval
from .models import endpoints as E
from .models.base import DEFAULT, Model, call_hook, get_model
from .models.io import StateIO
from .models.tasks import model_task_file, node_config, task_settings, task_spec
from .scene import BatchScene, plane
from .contract import PREDICTED_MEAN
from .settings import Setting, setting, settings

__all__ = ["SimulatorConfig", "PlantSimulator", "PlanMessageSet", "BatchResult", "ClosedLoop",
           "ClosedLoopStats", "NoReplanner", "simulator_settings"]

FINE_LIMIT = 2 * 2**30  # bytes of every-step states a streamed batch may hold


@dataclass
class SimulatorConfig:
    """See config/simulator.yaml for meanings and units. The plant is the model's first problem
    of its task file with task (task.<field>), files (its file keys) and system (its system
    parameters by name) over the file's. initial_state / initial_covariance None: the task's m0 /
    P0; measurement_covariance: n x n row-major, or one number v for v times the identity."""

    model: str = DEFAULT
    task_file: str = ""
    task: dict = field(default_factory=dict)
    files: dict = field(default_factory=dict)
    system: dict = field(default_factory=dict)
    initial_state: Optional[tuple] = None
    initial_covariance: Optional[tuple] = None
    measurement_covariance: tuple = (0.0,)
    # the settings (sooc_ros.settings) are the simulator node's parameters
    dt: float = setting(1e-3, "integration step upper bound (s)", 1e-6, 0.1)
    scheme: str = setting("heun", "the SDE integrator: heun (stochastic Heun on the Ito SDE's "
                          "Stratonovich form: weak order 2 where the noise does not feed back on "
                          "itself) or euler (Euler-Maruyama, weak order 1)", choices=tuple(SCHEMES))
    trials: int = setting(100, "trials per plan", 2, 100000)
    seed: int = setting(0, "noise seed of every batch (< 0: random)", -1, 2**31 - 1)
    real_time_factor: float = setting(0.0, "1 paces the stream to wall-clock, 0 = as fast as "
                                      "possible", 0.0, 1000.0)
    publish_stream: bool = setting(False, "publish simulated/joint_states and hand at every step")
    use_plan_initial_state: bool = setting(True, "draw x0 from the plan's N(m0, P0) (else from "
                                           "initial_state / initial_covariance)")
    hit_radius: float = setting(0.01, "end-point hit radius (the end point's units: the arm's "
                                "hand, m; else the positions')", 1e-12, 1e12)
    dt_bias: bool = setting(False, "also run each batch's trials on half the step, on the same Brownian "
                            "paths (about 3x the work), and report the step's bias of the final mean "
                            "(dt_bias_final_mean, and dt_bias_in_se: in the batch's own standard errors)")
    feedback: bool = setting(False, "apply the feedback gains a typed plan carries (the planner's "
                             "gains parameter): u = u_k + K_k (x(t_k) - mean_k) on each interval, "
                             "clipped to the control bounds; the summary compares the trials with "
                             "the closed loop's predicted covariance")
    feedback_filter: bool = setting(False, "with feedback: the gains act on a Kalman filter's estimate "
                                    "instead of the true state; the filter runs on the model's moment "
                                    "dynamics (the planner's, not a mismatched plant's) and measures the "
                                    "state every replan_period with measurement_covariance, sensory_delay "
                                    "and command_delay as in closed loop (the trials of "
                                    "replanning.closed_loop with the plan's law, for the seed); "
                                    "endpoint_std_pred_closed_loop stays the exact-state law's prediction")
    closed_loop: bool = setting(False, "run each trial in closed loop with a re-planning planner: "
                                "publish the measured state every replan_period, apply the newest "
                                "replanned_commands")
    replan_period: float = setting(0.02, "closed loop: time between measured states (s; a multiple "
                                   "of the plan's interval, rounded)", 1e-4, 10.0)
    replan_timeout: float = setting(5.0, "closed loop with real_time_factor 0: how long to wait for "
                                    "each re-plan (s; then the previous commands go on)", 0.01, 600.0)
    sensory_delay: float = setting(0.0, "closed loop: age of each measured state (s, rounded to whole "
                                   "plan intervals): the state sent at node k is node k - delay's, "
                                   "stamped with its own time", 0.0, 10.0)
    command_delay: float = setting(0.0, "closed loop: time from a re-plan's arrival to its effect (s, "
                                   "rounded to whole plan intervals)", 0.0, 10.0)

    def validate(self) -> None:
        if self.closed_loop and self.feedback:
            raise ValueError("closed_loop and feedback are exclusive: in closed loop the re-planner's "
                             "commands are applied")
        if self.feedback_filter and not self.feedback:
            raise ValueError("feedback_filter needs feedback: true (the filter feeds the plan's gains)")
        if self.feedback_filter and self.publish_stream:
            raise ValueError("feedback_filter and publish_stream are exclusive: the filtered trials "
                             "are integrated on the plan's grid, not streamed")
        if self.closed_loop and self.publish_stream:
            raise ValueError("closed_loop and publish_stream are exclusive: in closed loop "
                             "simulated/joint_states carries the measured states")
        if self.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {tuple(SCHEMES)}, got {self.scheme!r}")
        V.positive(self.dt, "dt")
        if self.dt > 0.1:
            raise ValueError(f"dt must be <= 0.1 s, got {self.dt}")
        V.positive_int(self.trials, "trials")
        if self.trials < 2:
            raise ValueError(f"trials must be >= 2, got {self.trials}")
        V.positive(self.hit_radius, "hit_radius")


def simulator_settings(model: Model, task_file: str = "") -> list:
    """The simulator's settings for a model (sooc_ros.settings.Setting): its task.<field> and
    file keys (as the planner's: models.tasks.task_settings), initial_state / initial_covariance
    (defaults: the task's m0 and P0), the batch settings of SimulatorConfig, measurement_covariance
    and system.<name> for each of the plant's system parameters (defaults: the task file's)."""
    cfg, path = model_task_file(model, task_file)
    pb = task_spec(model, cfg, path).problem
    n = pb.system.n
    out = task_settings(model, cfg)
    out.append(Setting("initial_state", [float(x) for x in pb.m0], "double_array",
                       f"state {list(pb.system.state_names)} used when use_plan_initial_state is false",
                       -1e6, 1e6, path=("initial_state",)))
    out.append(Setting("initial_covariance", [float(x) for x in np.asarray(pb.P0).reshape(-1)], "double_array",
                       f"{n}x{n} row-major, used when use_plan_initial_state is false", -1e6, 1e6,
                       path=("initial_covariance",)))
    out += settings(SimulatorConfig)
    out.append(Setting("measurement_covariance", [0.0], "double_array", "closed loop: covariance "
                       f"of the noise added to each measured state ({n}x{n} row-major, or one number "
                       "v for v times the identity)", -1e6, 1e6, path=("measurement_covariance",)))
    for name, value in pb.system.parameters.items():
        v = np.asarray(value, float).reshape(-1)
        out.append(Setting(f"system.{name}", float(v[0]) if v.size == 1 else v.tolist(),
                           "double" if v.size == 1 else "double_array",
                           f"the plant's system parameter {name!r} over the task's (the planner's "
                           "may differ: model mismatch)", path=("system", name)))
    return out


def config_from_values(values: dict, model: Optional[Model] = None) -> SimulatorConfig:
    """The configuration of the simulator's parameter values (simulator_settings' names)."""
    cfg = node_config(SimulatorConfig, values, model or get_model(values.get("model", DEFAULT)))
    cfg.system = {k[7:]: v for k, v in values.items() if k.startswith("system.")}
    for name in ("initial_state", "initial_covariance", "measurement_covariance"):
        if name in values:
            setattr(cfg, name, tuple(float(x) for x in values[name]))
    return cfg


@dataclass
class PlanMessageSet:
    """The three plan messages of one request, as arrays; None until received."""

    stamp: tuple
    muscle_names: Optional[Sequence[str]] = None
    t_u: Optional[np.ndarray] = None
    u: Optional[np.ndarray] = None
    joint_names: Optional[Sequence[str]] = None
    t_m: Optional[np.ndarray] = None
    q: Optional[np.ndarray] = None
    dq: Optional[np.ndarray] = None
    cov: Optional[np.ndarray] = None
    gains: Optional[np.ndarray] = None  # (N, m, n), from a typed plan that carries them
    closed_loop_cov: Optional[np.ndarray] = None

    def complete(self, need_prediction: bool = True) -> bool:
        return self.u is not None and (not need_prediction or (self.q is not None and self.cov is not None))


@dataclass
class BatchResult:
    stamp: tuple
    plan: Plan
    mc: MonteCarloResult
    summary: dict = field(default_factory=dict)
    scene: Optional[BatchScene] = None  # end points and first paths, for simulated/markers
    open_loop_paths: Optional[np.ndarray] = None  # closed-loop batch: the open-loop trials, same noise


class PlantSimulator:
    """Checks plan messages and runs batches of trials on the (possibly mismatched) model."""

    def __init__(self, config: SimulatorConfig) -> None:
        config.validate()
        self.config = config
        model = self.model = get_model(config.model)
        cfg, path = model_task_file(model, config.task_file)
        spec = task_spec(model, {**cfg, **config.files}, path, config.task)
        pb, self.task, self.context = spec.problem, spec.task, spec.context
        self.spec = spec
        self._estimators: dict = {}  # (N, T) -> replanning.ShrinkingHorizon: the filter's moment dynamics
        self.system, self.u_lo, self.u_hi = pb.system, pb.u_min, pb.u_max
        self.io = StateIO.of(model, self.system)
        n = self.system.n
        given = lambda v: v is not None and len(v) > 0  # noqa: E731 - None or empty: the task's
        self.m0 = V.as_vector(config.initial_state if given(config.initial_state) else pb.m0, n,
                              "initial_state")
        P = np.asarray(config.initial_covariance if given(config.initial_covariance) else pb.P0, float)
        self.P0 = V.as_covariance(P.reshape(n, n) if P.size == n * n else P, n, "initial_covariance")
        M = np.asarray(config.measurement_covariance, float).reshape(-1)
        if M.size not in (1, n * n):
            raise ValueError(f"measurement_covariance must have 1 or {n * n} values ({n}x{n} "
                             f"row-major), got {M.size}")
        self.measurement_cov = V.as_covariance(M[0] * np.eye(n) if M.size == 1 else M.reshape(n, n), n,
                                               "measurement_covariance")
        self.stepper = Stepper(self.system, scheme=config.scheme)  # its compiled kernels serve every batch
        self.stepper.set_parameters(self.system_parameter_vector(config.system))
        # built now (compiled, or loaded from the cache), not in the first batch: a simulator
        # compiling while plans stream in lets a depth-1 writer replace a sample it has not taken
        self.stepper.prepare()
        if config.feedback:
            self.stepper.prepare(per_sample=True)
        if config.feedback_filter:  # the filter's kernels too (a compile on an empty cache)
            self.estimator(self.task.N, self.task.T)

    def estimator(self, N: int, T: float):
        """The moment dynamics the feedback filter predicts with, for plans of N intervals over T
        s (replanning.ShrinkingHorizon of the simulator's task: its predict, on the model's own
        parameters), built once per (N, T)."""
        import dataclasses

        from .replanning import ShrinkingHorizon

        key = (int(N), round(float(T), 12))
        if key not in self._estimators:
            spec = self.spec
            task = spec.task if (spec.task.N, spec.task.T) == key else dataclasses.replace(spec.task, N=key[0], T=key[1])
            est = ShrinkingHorizon.for_model(spec.model_def, task, spec.context, spec.problem.propagation,
                                             measurement_cov=self.measurement_cov, options=dict(spec.solver))
            est.predict(self.m0, np.zeros(self.system.m) + np.clip(0.0, self.u_lo, self.u_hi))  # built now
            self._estimators[key] = est
        return self._estimators[key]

    @property
    def frame(self) -> str:
        """The frame of the batch's markers and end points: the model's, else its name."""
        return self.model.frame or self.model.name

    def endpoint(self, X: np.ndarray) -> Optional[np.ndarray]:
        """The model's end point of states X (..., n) when it has one of at most 3 coordinates
        (simulated/hand carries it), else None."""
        if self.model.endpoint is None:
            return None
        P = E.endpoints(self.model, self.task, self.context, X)
        return P if P.shape[-1] <= 3 else None

    def system_parameter_vector(self, values: dict) -> np.ndarray:
        """The plant's system parameters: the model's, with the given ones (by name) replaced
        (ValueError naming an unknown parameter or a wrong size)."""
        sysm = self.system
        unknown = sorted(set(values) - set(sysm.parameters))
        if unknown:
            raise ValueError(f"system parameters {unknown} are not the plant's (it has "
                             f"{sorted(sysm.parameters)})")
        out = []
        for name, default in sysm.parameters.items():
            v = np.atleast_1d(np.asarray(values.get(name, default), float)).reshape(-1)
            if v.shape != np.shape(default) or not np.all(np.isfinite(v)):
                raise ValueError(f"system.{name} must be {np.size(default)} finite number(s), got {v.tolist()}")
            out.append(v)
        return np.concatenate(out) if out else np.zeros(0)

    def check_commands(self, pm: PlanMessageSet) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), U (K, m) in the model's control order) or ValueError naming the problem."""
        controls = list(self.io.control_names)
        t, U = np.asarray(pm.t_u, float), np.asarray(pm.u, float)
        if U.ndim != 2 or U.shape[0] < 2:
            raise ValueError(f"muscle_commands needs at least 2 points (got {U.shape[0] if U.ndim else 0})")
        U = self.io.controls(pm.muscle_names, U)
        if not np.all(np.isfinite(U)):
            raise ValueError("muscle_commands positions contain NaN or inf")
        if not np.all(np.isfinite(t)) or t[0] < 0:
            raise ValueError(f"muscle_commands time_from_start must be finite and >= 0, first is {t[0]}")
        if abs(t[0]) > 1e-9:
            raise ValueError(f"muscle_commands must start at time_from_start 0, got {t[0]}")
        if np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0])
            raise ValueError(f"muscle_commands time_from_start must increase: point {k + 1} "
                             f"({t[k + 1]:.6f} s) is not after point {k} ({t[k]:.6f} s)")
        lo, hi = self.u_lo, self.u_hi
        bad = np.argwhere((U < lo - 1e-9) | (U > hi + 1e-9))
        if bad.size:
            k, j = bad[0]
            raise ValueError(f"muscle_commands {controls[j]} = "
                             f"{U[k, j]:.4g} at point {k} is outside the model's bounds [{lo[j]:g}, {hi[j]:g}]")
        return t, U

    def plan_from_messages(self, pm: PlanMessageSet) -> Plan:
        """A Plan built from the messages, or ValueError naming the problem."""
        t, U = self.check_commands(pm)
        N = U.shape[0] - 1  # the last point marks T
        n = self.system.n
        have_prediction = pm.q is not None and pm.cov is not None
        if self.config.use_plan_initial_state and not have_prediction:
            raise ValueError("use_plan_initial_state is on but predicted_mean/covariance are missing")
        if have_prediction:
            mean, cov = self._prediction(pm, t, N)
        if not self.config.use_plan_initial_state:
            m0, P0 = V.as_vector(self.m0, n, "initial_state"), np.array(self.P0, float)
            if not have_prediction:  # nothing to compare with: the prediction is the start held
                mean, cov = np.tile(m0, (N + 1, 1)), np.tile(P0, (N + 1, 1, 1))
            mean[0], cov[0] = m0, P0  # trials start from the configured N(m0, P0)
        gains = closed = None
        if pm.gains is not None:
            gains, closed = np.asarray(pm.gains, float), np.asarray(pm.closed_loop_cov, float)
            m = self.system.m
            if gains.shape != (N, m, n) or closed.shape != (N + 1, n, n):
                raise ValueError(f"plan.gains / closed_loop_covariance must be {N}x{m}x{n} / {N + 1}x{n}x{n}, "
                                 f"got {gains.shape} / {closed.shape}")
            if not (np.all(np.isfinite(gains)) and np.all(np.isfinite(closed))):
                raise ValueError("plan.gains / closed_loop_covariance contain NaN or inf")
        return Plan(t=t, u=U[:-1], mean=mean, cov=cov, cost=float("nan"), cost_terms={},
                    success=True, status="from messages", iterations=0, solve_time=0.0,
                    state_names=tuple(self.system.state_names),
                    control_names=tuple(self.system.control_names), gains=gains, closed_loop_cov=closed)

    def check_mean(self, joint_names, q, dq) -> np.ndarray:
        """predicted_mean as (K, n) in the model's state order, or ValueError naming the problem."""
        return self.io.trajectory(joint_names, q, dq, PREDICTED_MEAN)

    def check_cov(self, cov) -> np.ndarray:
        """predicted_covariance (K, n, n): finite, a valid covariance at t = 0."""
        cov = np.asarray(cov, float)
        n = self.system.n
        if cov.ndim != 3 or cov.shape[0] < 2 or cov.shape[1:] != (n, n):
            raise ValueError(f"predicted_covariance must be Kx{n}x{n} with K >= 2, got {cov.shape}")
        if not np.all(np.isfinite(cov)):
            raise ValueError("predicted_covariance contains NaN or inf")
        V.as_covariance(cov[0], n, "predicted_covariance[t=0]")
        return cov.copy()

    def _prediction(self, pm: PlanMessageSet, t: np.ndarray, N: int):
        mean, cov = self.check_mean(pm.joint_names, pm.q, pm.dq), self.check_cov(pm.cov)
        if mean.shape[0] != N + 1 or cov.shape[0] != N + 1:
            raise ValueError(f"predicted_mean / predicted_covariance have {mean.shape[0]} / {cov.shape[0]} "
                             f"points, muscle_commands {N + 1}")
        if pm.t_m is not None and (len(pm.t_m) != len(t) or not np.allclose(pm.t_m, t, atol=1e-6)):
            raise ValueError("predicted_mean times differ from muscle_commands times")
        return mean, cov

    def check_stream_size(self, plan: Plan) -> None:
        """ValueError if the every-step stream of this plan would not fit in memory (FINE_LIMIT)."""
        steps = sum(steps_per_interval(h, self.config.dt) for h in np.diff(plan.t))
        size = self.config.trials * (steps + 1) * self.system.n * 8
        if size > FINE_LIMIT:
            raise ValueError(f"publish_stream: {self.config.trials} trials x {steps} steps (dt = "
                             f"{self.config.dt:g} s) would hold {size / 2**30:.1f} GiB of states, "
                             f"more than {FINE_LIMIT / 2**30:.0f} GiB; raise dt or lower trials")

    def run(self, stamp: tuple, plan: Plan, fine: bool = False, progress=None,
            cancelled=None) -> BatchResult:
        """One batch; ``cancelled()`` is asked as it goes (core.montecarlo.Cancelled is raised)."""
        cfg = self.config
        seed = None if cfg.seed < 0 else int(cfg.seed)
        if fine:
            self.check_stream_size(plan)
        law = None
        if cfg.feedback and plan.gains is not None:
            law = FeedbackLaw(gains=plan.gains, mean=plan.mean, u=plan.u, u_min=np.asarray(self.u_lo, float),
                              u_max=np.asarray(self.u_hi, float), cov=plan.closed_loop_cov, open_loop_cov=plan.cov)
        if law is not None and cfg.feedback_filter:
            mc, open_loop = self._filtered_feedback(plan, law, seed)
        else:
            mc = monte_carlo(self.system, plan, samples=cfg.trials, dt=cfg.dt, seed=seed, fine=fine,
                             progress=progress, stepper=self.stepper, cancelled=cancelled,
                             feedback=None if law is None else law.controls,
                             predicted_cov=None if law is None else law.cov,
                             measure_dt_bias=cfg.dt_bias and not fine)
            open_loop = None
        summary = self.summarize(plan, mc, seed)
        if mc.dt_bias is not None:
            summary.update(dt_bias_final_mean=mc.dt_bias["mean"], dt_bias_in_se=mc.dt_bias["max_mean_in_se"])
        if cfg.feedback:
            summary.update(self._feedback_values(plan, mc, law))
        if open_loop is not None:
            summary.update(feedback="applied on the Kalman filter's estimate", **self._open_loop_values(plan, open_loop))
        return BatchResult(stamp, plan, mc, summary, self.scene(mc.paths), open_loop_paths=open_loop)

    def _trials_result(self, plan: Plan, paths: np.ndarray, predicted_cov: np.ndarray, seed) -> MonteCarloResult:
        """The MonteCarloResult of trials run outside monte_carlo (closed loops), their moments
        compared with the plan's mean and predicted_cov."""
        from .core.montecarlo import compare, sample_statistics

        mean, cov = sample_statistics(paths)
        me, rel, final = compare(plan.mean, predicted_cov, mean, cov)
        return MonteCarloResult(t=plan.t, paths=paths, mean=mean, cov=cov, mean_error=me, cov_rel_error=rel,
                                final_cov_rel_error=final, samples=paths.shape[0], dt=self.config.dt, seed=seed)

    def _open_loop_values(self, plan: Plan, open_loop: np.ndarray) -> dict:
        """The open-loop trials' end-point std and hit rate (the same noise as a closed loop's)."""
        model, task, ctx = self.model, self.task, self.context
        ol = E.endpoint_stats(model, task, ctx, open_loop[:, -1], E.endpoints(model, task, ctx, plan.mean[-1]),
                              self.config.hit_radius)
        return {E.key(model, "endpoint_std_mc_open_loop"): ol[E.key(model, "endpoint_std_mc")],
                "hit_rate_open_loop": ol["hit_rate"]}

    def _filtered_feedback(self, plan: Plan, law, seed) -> tuple:
        """(MonteCarloResult of the trials under the law on the filter's estimate, the open-loop
        paths under the same noise): replanning.closed_loop with the law, on this plant."""
        from .replanning import closed_loop

        cfg = self.config
        h = float(plan.t[1] - plan.t[0])
        est = self.estimator(plan.N, plan.N * h)
        every = max(1, int(round(cfg.replan_period / h)))
        D, D_out = int(round(cfg.sensory_delay / h)), int(round(cfg.command_delay / h))
        res = closed_loop(est, plan, cfg.trials, every, dt=cfg.dt, seed=seed,  # from the plan's N(m0, P0)
                          measurement_noise=self.measurement_cov if np.any(self.measurement_cov) else None,
                          delay_in=D, delay_out=D_out, law=law, stepper=self.stepper)
        return self._trials_result(plan, res.paths_replan, law.cov, seed), res.paths_open

    def _feedback_values(self, plan: Plan, mc: MonteCarloResult, law) -> dict:
        """What a feedback batch reports: whether the gains applied, the predicted end-point std
        of the closed loop (endpoint_std_pred is the open loop's), and how often the law's controls
        were clipped to the bounds (where they were, the linear prediction does not hold)."""
        if law is None:
            return {"feedback": "none: the plan carries no gains (the planner's gains parameter)"}
        model, task, ctx = self.model, self.task, self.context
        clipped = [np.mean(np.abs(law.controls(k, mc.paths[:, k])
                                  - (law.u[k] + (mc.paths[:, k] - law.mean[k]) @ law.gains[k].T)) > 0)
                   for k in range(plan.N)]
        return {"feedback": "applied",
                E.key(model, "endpoint_std_pred_closed_loop"):
                    E.predicted_std(model, task, ctx, plan.mean[-1], law.cov[-1]).tolist(),
                "feedback_clipped_fraction": float(np.mean(clipped))}

    def scene(self, paths: np.ndarray, max_paths: int = 20) -> BatchScene:
        """End points and first paths: the model's drawing (Model.batch_scene), else in the plane
        of scene.state_scene."""
        m = self.model
        if m.batch_scene is not None:
            return call_hook(m.name, "batch_scene", m.batch_scene, self.task, paths, self.context)
        return BatchScene(endpoints=plane(self.io, paths[:, -1:])[:, -1],
                          paths=[plane(self.io, p[None])[0] for p in paths[:max_paths]])

    def run_closed_loop(self, stamp: tuple, plan: Plan, send, wait, replies, cancelled=None) -> BatchResult:
        """One closed-loop batch (ClosedLoop); its summary compares the re-planned trials with the
        open-loop plan's prediction and with the open-loop trials under the same noise."""
        cfg = self.config
        seed = None if cfg.seed < 0 else int(cfg.seed)
        pr, po, U, stats = ClosedLoop(self).run(plan, send, wait, replies, np.random.default_rng(seed),
                                                cancelled=cancelled)
        mc = self._trials_result(plan, pr, plan.cov, seed)
        summary = self.summarize(plan, mc, seed)
        h = float(plan.t[1] - plan.t[0])
        summary.update(closed_loop=True, **stats.summary(max(1, round(cfg.replan_period / h)) * h))
        model, task, ctx = self.model, self.task, self.context
        summary.update({"effort_open_loop": E.effort(plan.u, h),
                        "effort_replanned": float(np.mean([E.effort(u, h) for u in U])),
                        **self._open_loop_values(plan, po)})
        summary.update({f"{k}_open_loop": v for k, v in E.controls_values(model, task, ctx, plan.mean, plan.u).items()})
        summary.update({f"{k}_replanned": v for k, v in E.mean_values(
            [E.controls_values(model, task, ctx, x, u) for x, u in zip(pr, U)]).items()})
        return BatchResult(stamp, plan, mc, summary, self.scene(pr), open_loop_paths=po)

    def summarize(self, plan: Plan, mc: MonteCarloResult, seed) -> dict:
        """A batch's statistics: the model's end point (models.endpoints; a hit is an end point
        within hit_radius of the predicted final mean's), the moments' errors, the controls' values."""
        model, task, ctx = self.model, self.task, self.context
        target = E.endpoints(model, task, ctx, plan.mean[-1])
        out = {"trials": mc.samples, "dt": mc.dt, "seed": -1 if seed is None else seed}
        if model.endpoint is None:
            out["positions"] = list(self.io.position_names)
        out.update(E.endpoint_stats(model, task, ctx, mc.paths[:, -1], target, self.config.hit_radius))
        out[E.key(model, "endpoint_std_pred")] = E.predicted_std(model, task, ctx, plan.mean[-1], plan.cov[-1]).tolist()
        out.update(cov_rel_error_final=mc.final_cov_rel_error, cov_rel_error_max=mc.cov_rel_error,
                   mean_error=mc.mean_error)
        out.update(E.controls_values(model, task, ctx, plan.mean, plan.u))
        return out


STALL = 0.005  # s: a paced trial whose lateness jumps by more than this in one interval stalled


@dataclass
class ClosedLoopStats:
    """What a closed-loop batch measured: per re-plan request its delay (s: measured state sent ->
    commands received, wall clock) or None (no reply), and whether it missed its deadline (the
    commands came later than replan_period after the measurement, or never).

    stalls (real_time_factor > 0): (start, end, s) of each interval in which the simulator's own
    lateness behind wall-clock grew by more than STALL s: the plant simulation itself stood still
    (its process starved, or the machine stopped). A miss whose request window (the measured node's
    wall time, or its sending if earlier, to a period after the sending) overlaps a stall is also
    counted in ``misses_in_stalls``: the loop's clock broke there, whatever the planner did."""

    delays: list = field(default_factory=list)
    misses: int = 0
    missing: int = 0
    applied: int = 0
    failed: int = 0  # empty replies: the planner's re-plan failed, the trial kept its commands
    stalls: list = field(default_factory=list)
    misses_in_stalls: int = 0
    paced: bool = False  # real_time_factor > 0: stalls were looked for
    replanner_lost: bool = False  # a wait found no re-planner (NoReplanner): none asked after it
    unasked: int = 0  # the requests not sent for that reason (the trials went on open loop)
    sensory_delay_s: float = 0.0  # sensory_delay and command_delay, rounded to whole intervals
    command_delay_s: float = 0.0

    def summary(self, period: float) -> dict:
        d = np.asarray([x for x in self.delays if x is not None], float)
        lost = np.asarray([s[2] for s in self.stalls], float)
        out = {"replans": len(self.delays), "replan_period_s": period, "deadline_misses": self.misses,
               "replies_missing": self.missing, "replans_applied": self.applied,
               "replans_failed": self.failed, "sensory_delay_s": self.sensory_delay_s,
               "command_delay_s": self.command_delay_s,
               "replan_delay_s": {"median": float(np.median(d)), "min": float(d.min()), "max": float(d.max())}
               if d.size else None}
        if self.replanner_lost:
            out["replans_unasked_no_replanner"] = self.unasked
        if self.paced:  # (unpaced: no such keys)
            out.update(simulator_stalls={"count": int(lost.size), "total_s": float(lost.sum()),
                                         "max_s": float(lost.max(initial=0.0))},
                       deadline_misses_in_stalls=self.misses_in_stalls)
        return out


class NoReplanner(Exception):
    """Raised by a closed loop's ``wait`` when nothing can answer (no re-planner matched): the
    batch goes on open loop from there, each request left counted as missing, none waited for."""


class ClosedLoop:
    """Trials of the plant that re-plan from measured states (the simulator's closed_loop mode).

    Every ``replan_period`` (rounded to whole plan intervals) of a trial, at grid node k,
    ``send(trial, j, y)`` is called with the measured state y of node j = k - D (the true state
    there plus N(0, measurement_covariance) noise; D: sensory_delay in whole intervals, and no
    state is sent while j < 0), and the controls from the node the reply takes effect at on are
    replaced by the reply, a (K, m) array of controls on the plan's intervals j, j+1, ...
    ``replies(trial)`` returns the replies received so far as {j: (controls, arrival
    time.monotonic())}; a reply with no controls (K = 0) says the re-plan failed, and the trial
    keeps its commands.

    real_time_factor 0: after each send the trial waits (``wait(trial, j, timeout)`` -> the reply
    or None) and applies the reply at node k + D_out (D_out: command_delay in whole intervals);
    the wall time it took is the delay it would have had. real_time_factor > 0: the trial runs
    paced to wall-clock; a reply takes effect at the first interval boundary at least
    command_delay after it arrived (never before), applied from there on; a reply that arrives
    more than a period after it was sent is a deadline miss as in the other mode. No state is
    sent whose reply would take effect with fewer than two intervals left. The open-loop trials
    of the same batch see the same noise (the noise of replanning.closed_loop for the seed: the
    ROS-free loop with delay_in D and delay_out D_out).
    """

    def __init__(self, sim: "PlantSimulator") -> None:
        self.sim = sim

    def run(self, plan: Plan, send, wait, replies, rng: np.random.Generator,
            cancelled=None) -> tuple:
        """(closed-loop paths (S, N+1, n), open-loop paths, the controls each closed-loop trial
        applied (S, N, m), ClosedLoopStats)."""
        from .core.montecarlo import Cancelled, draw_initial_states

        cfg, system, stepper = self.sim.config, self.sim.system, self.sim.stepper
        N, n, S = plan.N, system.n, cfg.trials
        h = float(plan.t[1] - plan.t[0])
        every = max(1, int(round(cfg.replan_period / h)))
        period = every * h
        D, D_out = int(round(cfg.sensory_delay / h)), int(round(cfg.command_delay / h))
        steps = steps_per_interval(h, cfg.dt)
        d = h / steps
        Pm = self.sim.measurement_cov
        L = np.linalg.cholesky(Pm + 1e-300 * np.eye(n)) if np.any(Pm) else None
        X0 = draw_initial_states(plan.mean[0], plan.cov[0], S, rng)
        noise = rng.standard_normal((S, N, steps, system.k))
        meas = rng.standard_normal((S, N, n))
        po = np.empty((S, N + 1, n))
        po[:, 0] = X0
        X = X0.copy()
        for k in range(N):
            X, _ = stepper.interval(X, plan.u[k], k * h, d, noise[:, k])
            po[:, k + 1] = X
        pr = np.empty_like(po)
        applied = np.empty((S, N, plan.u.shape[1]))
        rtf = float(cfg.real_time_factor)
        stats = ClosedLoopStats(paced=rtf > 0, sensory_delay_s=D * h, command_delay_s=D_out * h)
        for i in range(S):
            U = plan.u.copy()
            x = X0[i:i + 1].copy()
            pr[i, 0] = x[0]
            sent, used = {}, -1  # measured node -> wall time sent; the node of the reply in use
            pending: list = []  # real_time_factor 0: (node it takes effect at, measured node, reply)
            wall0 = time.monotonic()
            top, late = wall0, 0.0  # the previous interval's start, its lateness behind wall-clock
            for k in range(N):
                if cancelled is not None and cancelled():
                    raise Cancelled("simulation cancelled")
                if rtf > 0 and k > 0:
                    now = time.monotonic()
                    now_late = max(0.0, now - (wall0 + k * h / rtf))
                    if now_late - late > STALL:
                        stats.stalls.append((top, now, now_late - late))
                    top, late = now, now_late
                j = k - D  # the node whose state is measured now
                ask = k > 0 and k % every == 0 and N - k - D_out >= 2 and j >= 0
                if ask and stats.replanner_lost:
                    stats.unasked += 1  # no re-planner: the rest of the batch runs open loop
                    self._account(stats, None, period)
                elif ask:
                    y = pr[i, j] + (L @ meas[i, k] if L is not None else 0.0)
                    sent[j] = time.monotonic()
                    send(i, j, y)
                    if rtf == 0:
                        try:
                            got = wait(i, j, cfg.replan_timeout)
                        except NoReplanner:
                            got, stats.replanner_lost = None, True
                        delay = time.monotonic() - sent[j] if got is not None else None
                        self._account(stats, delay, period)
                        if got is not None and len(got):
                            pending.append((k + D_out, j, got))
                        elif got is not None:
                            stats.failed += 1
                while pending and pending[0][0] <= k:  # a reply's commands from its node on
                    _, jj, got = pending.pop(0)
                    self._apply(U, got, jj, k, N)
                    stats.applied += 1
                if rtf > 0:  # replies that arrived command_delay before node k's wall time apply
                    t_k = wall0 + (k - D_out) * h / rtf  # from node k (later ones wait, even when
                    for kk, (ctrl, arrived) in sorted(replies(i).items()):  # the trial runs late)
                        if kk > used and kk in sent and kk <= k and arrived <= t_k:
                            used = kk
                            if len(ctrl):
                                self._apply(U, ctrl, kk, k, N)
                                stats.applied += 1
                            else:
                                stats.failed += 1
                x, _ = stepper.interval(x, U[k], k * h, d, noise[i:i + 1, k])
                pr[i, k + 1] = x[0]
                if rtf > 0:
                    delay = wall0 + (k + 1) * h / rtf - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
            if rtf > 0:  # every request of the trial: its delay, or none
                got = replies(i)
                for kk, t_sent in sent.items():
                    missed = self._account(stats, got[kk][1] - t_sent if kk in got else None, period)
                    begin = min(t_sent, wall0 + (kk + D) * h / rtf)  # (the node it was sent at)
                    if missed and any(a < t_sent + period and b > begin for a, b, _ in stats.stalls):
                        stats.misses_in_stalls += 1
            applied[i] = U
        return pr, po, applied, stats

    @staticmethod
    def _account(stats: ClosedLoopStats, delay, period: float) -> bool:
        """Count a request; True if it missed its deadline."""
        stats.delays.append(delay)
        if delay is None:
            stats.missing += 1
        if delay is None or delay > period:
            stats.misses += 1
            return True
        return False

    @staticmethod
    def _apply(U: np.ndarray, ctrl: np.ndarray, start: int, k: int, N: int) -> None:
        """Controls planned from node `start` take over from node k (k >= start) to the end."""
        ctrl = np.asarray(ctrl, float)
        take = ctrl[k - start:k - start + (N - k)]
        U[k:k + take.shape[0]] = take
