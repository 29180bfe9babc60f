"""Closed-loop re-planning from measured states (ROS-free): a stochastic receding-horizon
controller built from the open-loop planner, and the Monte Carlo comparison against the open-loop
plan (the studies that run it and draw figures are in studies/).

:class:`ShrinkingHorizon` re-plans a model's problem at grid node k from a measured state: the
remaining horizon [t_k, T] with the same interval length (N - k intervals, the same terminal
constraints),
P0 = the measurement covariance, warm-started from the previous plan shifted by the elapsed
intervals (its primal values and multipliers: the multiplier of the continuity row that defined
z_k becomes the new initial-condition multiplier), so Newton re-planning takes it in a few steps.
The NLPs of the remaining horizons are assembled around the compiled kernels (no compile) and kept,
so a 50 Hz loop does not rebuild one per re-plan (:meth:`prebuild` makes them ahead of time).

:func:`closed_loop` runs trials of the SDE in which every ``every`` intervals the controller
measures the true state (plus optional measurement noise), re-plans, and applies the new controls
from then on. The re-plan's wall time is recorded; with ``period`` (s) a re-plan slower than it
is a deadline miss (counted; the controls still apply when ready: ``real_time_factor`` 0 of the
simulator node).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

import numpy as np

from .core import Plan, Problem, Solver, soften_terminal
from .core.errors import SolveError
from .core.estimation import KalmanFilter
from .core.transcription import KernelCache
from .core.montecarlo import Stepper, draw_initial_states, steps_per_interval
from .models import endpoints as E
from .models.base import DEFAULT, Model, call_hook, get_model


def task_file_options(name: str = "") -> dict:
    """The solver settings of a task file (default: the default model's, the planner's too)."""
    from .models.tasks import load_yaml, resolve_config

    return dict(load_yaml(resolve_config(name or get_model(DEFAULT).task_file)).get("solver", {}))


def shift_plan(plan: Plan, s: int, nz: int, nT: int) -> Plan:
    """The plan's NLP values for the horizon that starts s intervals later (a warm start)."""
    N = plan.N
    m = plan.u.shape[1]
    nZ = nz * (N + 1)
    Z = plan.w[:nZ].reshape(N + 1, nz)
    U = plan.w[nZ:nZ + m * N].reshape(N, m)
    lam_cont = plan.lam_g[nz:nz + nz * N].reshape(N, nz)
    lam_T = plan.lam_g[nz + nz * N:nz + nz * N + nT]
    lam_U = plan.lam_x[nZ:nZ + m * N].reshape(N, m)
    Nn = N - s
    w = np.concatenate([Z[s:].reshape(-1), U[s:].reshape(-1)])
    lam_g = np.concatenate([lam_cont[s - 1] if s > 0 else plan.lam_g[:nz], lam_cont[s:].reshape(-1), lam_T])
    lam_x = np.concatenate([np.zeros(nz * (Nn + 1)), lam_U[s:].reshape(-1)])
    h = plan.t[1] - plan.t[0]
    return Plan(t=np.arange(Nn + 1) * h, u=U[s:], mean=plan.mean[s:], cov=plan.cov[s:],
                cost=plan.cost, cost_terms={}, success=True, status="shifted", iterations=0,
                solve_time=0.0, w=w, lam_x=lam_x, lam_g=lam_g)


@dataclass
class ShrinkingHorizon:
    """See the module docstring. ``problem_of`` makes the Problem of a task whose N and T are a
    remaining horizon's (:meth:`for_model` and :meth:`of_spec` build it from a models.base.Model);
    task: the task of the whole movement (its T and N fix the interval length). ``params``: the
    run-time parameters every solve gets (None: the problem's own). ``model`` and ``context``:
    whose end point and controls :func:`compare` reports."""

    problem_of: Callable[[Any], Problem]
    task: Any
    propagation: str = "taylor1"
    measurement_cov: Optional[np.ndarray] = None  # None: zeros (an exact measurement)
    options: dict = field(default_factory=task_file_options)
    threads: int = 1
    cache: Optional[KernelCache] = None
    min_intervals: int = 2
    # re-plans with at most this many intervals left plan with the terminal equality constraints
    # as a penalty of weight terminal_penalty (core.problem.soften_terminal): from a state that
    # cannot reach the target in so few intervals, the nearest plan instead of an infeasible NLP;
    # 0: every re-plan keeps the hard constraints
    soft_terminal: int = 4
    terminal_penalty: float = 1e8
    # a re-plan's deadline (s): Newton, then the warm-started interior-point method until then;
    # an iterate close to a solution applies at the deadline (a real-time iteration), else the
    # re-plan goes on to a converged plan, late; None: every re-plan converges
    time_limit: Optional[float] = None
    # s after which a re-plan gives up (a failed Plan: the trial keeps its commands; an iterate
    # close to a solution by then applies, as at time_limit); None: no limit. A re-plan that cannot
    # converge (from a state that cannot reach the target in the intervals left) otherwise runs
    # every fallback to its end, during which the next measured states wait and are superseded
    give_up: Optional[float] = None
    params: Optional[dict] = None
    model: Optional[Model] = None
    context: Any = None

    def __post_init__(self) -> None:
        self.cache = self.cache or KernelCache()
        if int(self.soft_terminal) != self.soft_terminal or self.soft_terminal < 0:
            raise ValueError(f"soft_terminal must be a whole number of intervals >= 0, got {self.soft_terminal}")
        if not (np.isfinite(self.terminal_penalty) and self.terminal_penalty > 0):
            raise ValueError(f"terminal_penalty must be finite and > 0, got {self.terminal_penalty}")
        self.options = {**self.options, "threads": int(self.threads)}
        self.h = self.task.T / self.task.N
        self._solvers: dict = {}
        self.system = self.problem_of(self.task).system
        if self.measurement_cov is None:
            self.measurement_cov = np.zeros((self.system.n, self.system.n))

    @classmethod
    def for_model(cls, model, task, context=None, propagation: Optional[str] = None,
                  label: Optional[str] = None, **options) -> "ShrinkingHorizon":
        """Re-planning of a models.base.Model's problem (``label``: which of its alternatives,
        default the first) for a task whose dataclass has N and T fields."""
        for name in ("N", "T"):
            if not hasattr(task, name):
                raise ValueError(f"model {model.name!r}: re-planning needs a task with N and T fields")
        prop = propagation or model.default_propagation

        def problem_of(t):
            problems = call_hook(model.name, "problems factory", model.problems, t, prop, context)
            return problems[label] if label is not None else next(iter(problems.values()))
        return cls(problem_of=problem_of, task=task, propagation=prop, model=model, context=context,
                   **options)

    @classmethod
    def of_spec(cls, spec, **options) -> "ShrinkingHorizon":
        """Re-planning of a loaded task (models.tasks.TaskSpec), with its solver settings unless
        ``options`` is given."""
        options.setdefault("options", dict(spec.solver))
        return cls.for_model(spec.model_def, spec.task, spec.context, spec.problem.propagation, **options)

    def solver(self, n_intervals: int) -> Solver:
        """The NLP of a horizon of n_intervals (assembled once, around the shared kernels)."""
        if n_intervals not in self._solvers:
            import dataclasses

            task = dataclasses.replace(self.task, N=int(n_intervals), T=n_intervals * self.h)
            problem = self.problem_of(task)
            if n_intervals <= self.soft_terminal and n_intervals < self.task.N:
                problem = soften_terminal(problem, self.terminal_penalty)
            self._solvers[n_intervals] = self.cache.solver(problem, **self.options)
        return self._solvers[n_intervals]

    @property
    def horizons(self) -> int:
        """How many remaining horizons' NLPs are built."""
        return len(self._solvers)

    def prebuild(self, every: int) -> float:
        """Build the NLPs of every remaining horizon a loop re-planning each ``every`` intervals
        meets, and the whole reach's (plan and predict use it: built on the first re-plan instead,
        it made that re-plan 80 ms late); returns the seconds it took."""
        t0 = time.perf_counter()
        self.solver(self.task.N)
        for k in range(every, self.task.N - self.min_intervals + 1, every):
            self.solver(self.task.N - k)
        return time.perf_counter() - t0

    def plan(self, m0: np.ndarray, P0: Optional[np.ndarray] = None) -> Plan:
        """The open-loop plan of the whole reach from m0."""
        return self.solver(self.task.N).solve(m0=m0, P0=self.measurement_cov if P0 is None else P0,
                                              params=self.params)

    def predict(self, x: np.ndarray, u: np.ndarray, P0: Optional[np.ndarray] = None) -> tuple:
        """(mean, covariance) one interval after the state x (covariance P0, default the
        measurement's) under the control u: the model's moment dynamics, as the plans use them."""
        call, ins, out, iu = self._stage_call()
        P = self.measurement_cov if P0 is None else np.asarray(P0, float)
        n = P.shape[0]
        ins[0][:n] = np.asarray(x, float).reshape(-1)
        ins[0][n:] = P[iu]
        ins[1][:] = np.asarray(u, float).reshape(-1)
        call()
        Pn = np.zeros((n, n))
        Pn[iu] = out[n:]
        Pn.T[iu] = out[n:]
        return out[:n].copy(), Pn

    def _stage_call(self):
        """One interval of the moment dynamics on fixed buffers (core.fastcall: the compiled stage
        kernel called without conversions): (call, inputs z, u, t, h, p, output z_next, the
        upper triangle's indices). The parameters are the plan's (self.params)."""
        if getattr(self, "_stage", None) is None:
            from .core.fastcall import bind

            s = self.solver(self.task.N)
            nz, n = s.nlp.nz, s.nlp.n
            pvec = s.parameter_vector(params=self.params)
            ins = [np.zeros(nz), np.zeros(self.system.m), np.zeros(1), np.array([pvec[nz]]),
                   np.array(pvec[nz + 1:], float)]
            out = np.zeros(nz)
            fn = s.nlp.kernels["stage"]
            call = bind(fn, ins, [out] + [None] * (fn.n_out() - 1))
            self._stage = (call, ins, out, np.triu_indices(n))
        return self._stage

    def replan(self, x: np.ndarray, previous: Plan, elapsed: int, P0: Optional[np.ndarray] = None,
               give_up: Optional[float] = None) -> Plan:
        """Re-plan from the state x (covariance P0, default the measurement's), ``elapsed``
        intervals after ``previous`` started; give_up: this re-plan's, instead of self.give_up."""
        P0 = self.measurement_cov if P0 is None else P0
        give_up = self.give_up if give_up is None else give_up
        n_left = previous.N - elapsed
        s = self.solver(n_left)
        warm = shift_plan(previous, elapsed, s.nlp.nz, s.nlp.layout.ng - s.nlp.nz * (n_left + 1))
        t0 = time.perf_counter()
        target = self.params

        def left() -> Optional[float]:
            return None if give_up is None else give_up - (time.perf_counter() - t0)

        def attempt(start: Optional[Plan], limit: Optional[float], skip=()) -> Optional[Plan]:
            if limit is not None and limit <= 0:
                return None
            try:
                return s.solve(m0=x, P0=P0, warm_start=start, params=target,
                               time_limit=limit, skip=skip)
            except SolveError:  # every method gave up (by the limit, where one was given)
                if limit is None:
                    raise
                return None

        skip = ()
        if self.time_limit is not None:
            soft = self.time_limit if left() is None else min(self.time_limit, left())
            plan = attempt(warm, soft)
            if plan is not None and applicable(plan):
                return plan
            skip = ("newton",)  # it had its chance on this start; go on to a converged plan, late
        plan = attempt(warm, left(), skip)
        if plan is not None and self.time_limit is not None:
            plan.meta["past_deadline"] = True
        if plan is None or not applicable(plan):  # a bad warm start must not cost a solvable plan
            first = plan
            plan = attempt(None, left())
            if plan is not None and first is not None:
                plan.meta["warm_attempt"] = first.status
        if plan is None:
            return self._gave_up(warm, time.perf_counter() - t0, give_up)
        plan.solve_time = time.perf_counter() - t0
        return plan

    def newton_iterate(self, x: np.ndarray, previous: Plan, elapsed: int, P0: Optional[np.ndarray] = None,
                       time_limit: Optional[float] = None,
                       interrupt: Optional[Callable[[], bool]] = None) -> Optional[Plan]:
        """Newton alone from ``previous`` shifted by ``elapsed`` intervals, for the state x (as
        replan): its converged plan, or its iterate when time_limit (s) or interrupt (called
        between steps) stopped it close to a KKT point; None otherwise (no fallback runs). A warm
        start made in spare time, which must yield at once to a re-plan that is due."""
        P0 = self.measurement_cov if P0 is None else P0
        n_left = previous.N - elapsed
        s = self.solver(n_left)
        warm = shift_plan(previous, elapsed, s.nlp.nz, s.nlp.layout.ng - s.nlp.nz * (n_left + 1))
        if time_limit is not None and time_limit <= 0:
            return None
        try:
            plan = s.solve(m0=x, P0=P0, warm_start=warm, params=self.params,
                           time_limit=time_limit, interrupt=interrupt,
                           skip=tuple(m.name for m in s.methods if m.name != "newton"))
        except SolveError:  # Newton gave up
            return None
        return plan if warm_base(plan) else None

    def _gave_up(self, warm: Plan, spent: float, give_up: float) -> Plan:
        """A failed Plan: no method converged (nor came close) within give_up."""
        return Plan(t=warm.t, u=np.full_like(warm.u, np.nan), mean=warm.mean, cov=warm.cov, cost=np.nan,
                    cost_terms={}, success=False, iterations=0, solve_time=spent,
                    status=f"gave up after {spent * 1e3:.0f} ms (give_up {give_up * 1e3:g} ms)",
                    meta={"method": "none", "gave_up_s": spent})


def applicable(plan: Plan) -> bool:
    """Whether a re-plan's controls apply: it converged, or it stopped at its deadline with an
    iterate close to a solution (Newton's or the interior-point method's: within the bounds)."""
    return bool(plan.success or (plan.meta.get("deadline_iterate") and np.all(np.isfinite(plan.u))))


def warm_base(plan: Plan) -> bool:
    """Whether a re-plan makes the warm start of the trial's next one: converged, or Newton's
    iterate at the deadline (next to a KKT point, multipliers included); an interior-point
    iterate stopped early is a poorer start than the converged plan before it."""
    return bool(plan.success or (applicable(plan) and plan.meta.get("method") == "newton"))


@dataclass
class ClosedLoopResult:
    """Final states of open-loop and re-planned trials (same noise), the re-plan times."""

    x_open: np.ndarray  # (S, n)
    x_replan: np.ndarray  # (S, n)
    u_replan: np.ndarray  # (S, N, m) the controls each re-planned trial applied
    paths_open: np.ndarray  # (S, N+1, n) on the plan grid
    paths_replan: np.ndarray
    replan_s: np.ndarray  # wall time of every re-plan
    methods: dict
    failures: int
    deadline_misses: int
    period: Optional[float]
    deadline_iterates: int = 0  # re-plans applied as the iterate at their deadline (unconverged)
    # intervals left (N - the node it would take effect at) of every failed re-plan
    failed_left: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


def closed_loop(ctrl: ShrinkingHorizon, plan: Plan, trials: int, every: int = 2, dt: float = 1e-3,
                seed: int = 0, measurement_noise: Optional[np.ndarray] = None,
                period: Optional[float] = None, x0: Optional[np.ndarray] = None,
                delay_in: int = 0, delay_out: int = 0, estimate: bool = False,
                law=None, stepper: Optional[Stepper] = None) -> ClosedLoopResult:
    """Trials of the SDE under the open-loop plan and, with the same noise, re-planned from the
    measured state every ``every`` intervals (see the module docstring).

    delay_in (intervals): a re-plan at node k measures the state of node k - delay_in (plus the
    measurement noise); delay_out (intervals): its commands take effect at node k + delay_out. The
    re-planner predicts the measured state through the commands applied in between with the
    model's moment dynamics (the measurement covariance grows by the process noise on the way) and
    plans from node k + delay_out with that mean and covariance as m0 and P0. A re-plan whose
    commands would start with fewer than ctrl.min_intervals left is not made.

    estimate: each trial's measurements go through a Kalman filter (core.estimation, from the
    plan's N(m0, P0), the measurement covariance ctrl.measurement_cov) and each re-plan starts
    from the filter's estimate and error covariance, predicted to node k + delay_out, instead of
    from the raw measurement with the measurement's covariance.

    law (core.feedback.FeedbackLaw of ``plan``): no re-plans; the trial applies the plan with that
    feedback, u_k = law.controls(k, x̂_k), x̂_k the Kalman filter's estimate predicted to node k
    from the measurements (every ``every`` intervals from node 0, each delay_in intervals old)
    that had arrived when node k's command was computed, delay_out intervals before it.

    stepper: the plant's integrator (default: the model's system with its own parameters, Heun);
    a simulator of a mismatched plant passes its own."""
    delay_in, delay_out = int(delay_in), int(delay_out)
    if delay_in < 0 or delay_out < 0:
        raise ValueError(f"delays must be >= 0 intervals, got delay_in={delay_in}, delay_out={delay_out}")
    system = ctrl.system
    stepper = Stepper(system) if stepper is None else stepper
    rng = np.random.default_rng(seed)
    N, n = plan.N, plan.mean.shape[1]
    h = plan.t[1] - plan.t[0]
    steps = steps_per_interval(h, dt)
    d = h / steps
    X0 = draw_initial_states(plan.mean[0], plan.cov[0], trials, rng) if x0 is None else np.asarray(x0, float)
    noise = rng.standard_normal((trials, N, steps, system.k))  # the same for both loops
    meas = rng.standard_normal((trials, N, n))
    L = None if measurement_noise is None else np.linalg.cholesky(
        np.asarray(measurement_noise, float) + 1e-300 * np.eye(n))
    po, pr = np.empty((trials, N + 1, n)), np.empty((trials, N + 1, n))
    po[:, 0], pr[:, 0] = X0, X0
    X = X0.copy()
    for k in range(N):  # open loop: all trials at once
        X, _ = stepper.interval(X, plan.u[k], k * h, d, noise[:, k])
        po[:, k + 1] = X
    times, methods, failures, misses, early = [], {}, 0, 0, 0
    failed_left = []
    u_applied = np.empty((trials, N, plan.u.shape[1]))
    delayed = delay_in + delay_out > 0
    P_meas = ctrl.measurement_cov
    if law is not None:
        return _closed_loop_law(ctrl, plan, law, trials, every, X0, po, pr, noise, meas, L, stepper,
                                h, d, delay_in, delay_out, period)
    for s in range(trials):
        x = X0[s:s + 1].copy()
        known = plan.u.copy()  # the controls the trial applies: each re-plan's from its node j on
        base, base_start = plan, 0  # the newest plan warm_base takes: the next warm start
        kf = KalmanFilter(ctrl.predict, P_meas, plan.mean[0], plan.cov[0]) if estimate else None
        for k in range(N):
            j = k + delay_out  # where this node's re-plan takes effect
            if k > 0 and k % every == 0 and N - j >= ctrl.min_intervals and k - delay_in >= 0:
                km = k - delay_in
                y = pr[s, km] + (L @ meas[s, k] if L is not None else 0.0)
                t0 = time.perf_counter()
                P0 = None
                if kf is not None:  # filtered at node km, then predicted to node j
                    kf.advance(known[kf.k:km])
                    kf.update(y)
                    y, P0 = kf.predicted(known[km:j])
                elif delayed:  # predicted to node j through the commands of [km, j)
                    P0 = P_meas
                    for ui in known[km:j]:
                        y, P0 = ctrl.predict(y, ui, P0)
                new = ctrl.replan(y, base, j - base_start, P0=P0)
                times.append(time.perf_counter() - t0)
                methods[new.meta.get("method", "?")] = methods.get(new.meta.get("method", "?"), 0) + 1
                if period is not None and times[-1] > period:
                    misses += 1
                if applicable(new):
                    known[j:] = new.u[:N - j]
                    early += not new.success
                    if warm_base(new):
                        base, base_start = new, j
                else:
                    failures += 1  # keep applying the previous plan
                    failed_left.append(N - j)
            u_applied[s, k] = known[k]
            x, _ = stepper.interval(x, known[k], k * h, d, noise[s:s + 1, k])
            pr[s, k + 1] = x[0]
    return ClosedLoopResult(po[:, -1], pr[:, -1], u_applied, po, pr, np.asarray(times), methods,
                            failures, misses, period, early, np.asarray(failed_left, int))


def _closed_loop_law(ctrl, plan, law, trials, every, X0, po, pr, noise, meas, L, stepper, h, d,
                     delay_in, delay_out, period) -> ClosedLoopResult:
    """closed_loop's trials under the plan and its feedback law, from the filter's estimates."""
    N = plan.N
    u_applied = np.empty((trials, N, plan.u.shape[1]))
    taken = list(range(0, N, every))  # measured nodes
    for s in range(trials):
        x = X0[s:s + 1].copy()
        known = plan.u.copy()
        kf = KalmanFilter(ctrl.predict, ctrl.measurement_cov, plan.mean[0], plan.cov[0])
        nxt = 0
        for k in range(N):
            # the measurements that had arrived when node k's command was computed
            while nxt < len(taken) and taken[nxt] + delay_in <= k - delay_out and taken[nxt] >= kf.k:
                m = taken[nxt]
                kf.advance(known[kf.k:m])
                kf.update(pr[s, m] + (L @ meas[s, m] if L is not None else 0.0))
                nxt += 1
            est, _ = kf.predicted(known[kf.k:k])
            known[k] = law.controls(k, est[None])[0]
            u_applied[s, k] = known[k]
            x, _ = stepper.interval(x, known[k], k * h, d, noise[s:s + 1, k])
            pr[s, k + 1] = x[0]
    return ClosedLoopResult(po[:, -1], pr[:, -1], u_applied, po, pr, np.zeros(0), {}, 0, 0, period, 0)


def _replan_summary(ctrl: ShrinkingHorizon, res: ClosedLoopResult) -> dict:
    t = res.replan_s
    return {"replans": int(t.size), "replan_s": {"median": float(np.median(t)), "min": float(t.min()),
                                                 "max": float(t.max())} if t.size else None,
            "methods": res.methods, "failures": res.failures,
            "deadline_misses": res.deadline_misses, "period_s": res.period,
            "deadline_iterates": res.deadline_iterates, "time_limit_s": ctrl.time_limit,
            "give_up_s": ctrl.give_up,
            "trials": int(res.x_open.shape[0])}


def compare(ctrl: ShrinkingHorizon, plan: Plan, res: ClosedLoopResult, radius: float = 0.01) -> dict:
    """Open loop against re-planned, side by side, for any model: the final state's Monte Carlo
    mean and std per state entry (named by the system), the model's end point's spread, mean
    error and hit rate (models.endpoints: within radius of the plan's predicted end point), the
    effort, the model's controls report (the mean over the re-planned trials), the open loop's
    predicted std, the re-plan times."""
    model, task, ctx = ctrl.model, ctrl.task, ctrl.context
    if model is None:
        raise ValueError("compare needs the controller's model (ShrinkingHorizon.for_model)")
    names = list(ctrl.system.state_names) or [f"x{i}" for i in range(ctrl.system.n)]
    h = plan.t[1] - plan.t[0]
    target = E.endpoints(model, task, ctx, plan.mean[-1])
    std, err = E.key(model, "endpoint_std_mc"), E.key(model, "endpoint_mean_error")
    out = {"states": names}
    for name, xT, U in (("open_loop", res.x_open, np.broadcast_to(plan.u, res.u_replan.shape)),
                        ("replanned", res.x_replan, res.u_replan)):
        stats = E.endpoint_stats(model, task, ctx, xT, target, radius)
        out[name] = {"final_mean_mc": xT.mean(0).tolist(), "final_std_mc": xT.std(0, ddof=1).tolist(),
                     std: stats[std], err: stats[err], "hit_rate": stats["hit_rate"],
                     "effort": float(np.mean([E.effort(u, h) for u in U]))}
    o = out["open_loop"]
    o["final_std_pred"] = np.sqrt(np.clip(np.diag(plan.cov[-1]), 0, None)).tolist()
    o[E.key(model, "endpoint_std_pred")] = E.predicted_std(model, task, ctx, plan.mean[-1], plan.cov[-1]).tolist()
    o.update(E.controls_values(model, task, ctx, plan.mean, plan.u))
    out["replanned"].update(E.mean_values([E.controls_values(model, task, ctx, x, u)
                                           for x, u in zip(res.paths_replan, res.u_replan)]))
    out["replan"] = _replan_summary(ctrl, res)
    return out


def _check_every(ctrl: ShrinkingHorizon, every: int) -> None:
    """ValueError unless a loop re-planning every ``every`` intervals re-plans at least once."""
    most = ctrl.task.N - ctrl.min_intervals  # the last node a re-plan may start at
    if every > most:
        raise ValueError(f"--every must be <= {most} (a re-plan needs {ctrl.min_intervals} of the "
                         f"plan's N = {ctrl.task.N} intervals left), got {every}: no re-plan would run")


def trial_replanner(ctrl: ShrinkingHorizon, cfg, previous: Optional["TrialReplanner"] = None) -> "TrialReplanner":
    """The planner's re-planning mode for ctrl and the planner configuration cfg (its replan_*
    settings), every remaining horizon's NLP built now; where the previous one's loop measured
    first carries over to the next plans."""
    ctrl.prebuild(1)
    new = TrialReplanner(ctrl, lookahead=int(cfg.replan_lookahead), predict=bool(cfg.replan_predict),
                         estimate=bool(getattr(cfg, "replan_filter", False)))
    if previous is not None:
        new.first_node = previous.first_node
    return new


def horizon_options(cfg, cores: int) -> dict:
    """ShrinkingHorizon's keyword arguments from a planner configuration's settings."""
    return dict(cache=KernelCache(codegen=cfg.codegen), threads=int(cfg.threads) or min(2, cores),
                time_limit=float(cfg.replan_time_limit) or None, give_up=float(cfg.replan_give_up) or None,
                soft_terminal=int(cfg.replan_soft_terminal), terminal_penalty=float(cfg.replan_terminal_penalty))


class TrialReplanner:
    """The planner node's re-planning mode, ROS-free: the trials of published plans re-planned
    from their measured states.

    A measured state of trial `trial` stamped S + t, where S is the stamp of a published plan
    (the newest with S <= stamp < S + T) and t = k h a node of its grid (0 <= k <= N - 2), is
    re-planned over [t, T] (ShrinkingHorizon.replan), warm-started from that trial's previous
    re-plan, or from the published plan. Stamps are integer nanoseconds.

    lookahead L (intervals): the re-plan starts L intervals after the measurement, from the state
    predicted there (the moment dynamics from the measured state and its covariance under the
    controls the trial applies meanwhile, as far as the planner knows: the published plan's,
    each re-plan's from its start node on), and those L controls come first in the reply
    (``meta["bridge_u"]``). Over DDS a reply takes effect only at the first interval boundary after
    it arrived; planned for the measured node itself, its first controls would be applied late, to
    a state they were not planned for, and the trial would drift from the plan the next re-plan
    starts from. 0: from the measured state. Under a sensory delay D and a command delay D_out
    (intervals: the simulator's sensory_delay and command_delay), L = D + D_out (+ 1 in real time,
    for the re-plan's own time) re-plans for the node the reply takes effect at, as
    ``closed_loop(delay_in=D, delay_out=D_out)`` does; L may exceed the period.
    """

    # predict a trial's next re-plan only while a re-plan from its own plan takes more Newton steps
    # than this (q_var 0: 3, where a prediction saves nothing and only takes CPU; 1e4: 8-9)
    PREDICT_ABOVE = 4

    # trials whose state (newest re-plan, node, Newton steps) is kept, over all plans: the least
    # recently re-planned go first (a trial evicted so re-plans from the published plan again)
    MAX_TRIALS = 1024

    def __init__(self, ctrl: ShrinkingHorizon, keep: int = 16, lookahead: int = 0,
                 predict: bool = False, alone: bool = True, max_trials: int = MAX_TRIALS,
                 estimate: bool = False) -> None:
        from collections import OrderedDict

        self.ctrl = ctrl
        # estimate: each trial's measured states go through a Kalman filter (core.estimation,
        # from the published plan's N(m0, P0)) and each re-plan starts from its estimate and error
        # covariance instead of the raw state and the measurement's covariance
        self.estimate = bool(estimate)
        self._filters: dict = {}  # (plan stamp, trial) -> its KalmanFilter
        self.keep = int(keep)
        self.max_trials = int(max_trials)
        self.lookahead = int(lookahead)
        self.predict = bool(predict)  # prepare() predicts the next re-plan (False: references only)
        self.alone = bool(alone)  # prepare()'s solves on the calling thread only (no stage helper)
        self._plans: "OrderedDict[int, Plan]" = OrderedDict()
        self._trials: dict = {}  # (plan stamp, trial) -> (plan, node it starts at)
        # (plan stamp, node) -> the re-plan from the published plan's own mean there: the warm
        # start of every later trial's first re-plan at that node (see first_warm_start)
        self._references: dict = {}
        self._wanted: list = []  # (plan stamp, node) of references to make (prepare)
        # the node of the newest first re-plan asked for: a new plan's reference there is made
        # before its trials measure (the loop's period does not change from plan to plan)
        self.first_node: Optional[int] = None
        # (plan stamp, trial) -> the node of its newest measured state, least recently re-planned
        # first (the LRU order of every per-trial table: _touch)
        self._last_k: "OrderedDict[tuple, int]" = OrderedDict()
        # the newest re-planned trial (the simulator runs one at a time): (key, the node its next
        # state is expected at), the re-plan prepare predicted for it (key, plan, start node, the
        # trial's plan it was predicted from), and when that state is due (time.monotonic())
        self._next_wanted: Optional[tuple] = None
        self._next: Optional[tuple] = None
        self._due: Optional[float] = None
        self._period: Optional[float] = None  # s between the newest trial's measured states
        self._fast: float = 0.0  # s the newest re-plan from a prediction took
        # (plan stamp, trial) -> Newton steps a re-plan from the trial's own plan took last (its
        # newest re-plan warm-started from it, or its newest prediction, which starts there too)
        self._steps: dict = {}
        # (plan stamp, trial) -> (N, m) the controls the trial applies, as far as the planner
        # knows: the published plan's, each applicable re-plan's from its start node on
        self._applied: dict = {}

    def add_plan(self, stamp_ns: int, plan: Plan) -> None:
        if plan.N != self.ctrl.task.N or abs(plan.T - self.ctrl.task.T) > 1e-9:
            raise ValueError(f"a plan of N={plan.N}, T={plan.T} is not the re-planner's task "
                             f"(N={self.ctrl.task.N}, T={self.ctrl.task.T})")
        self._plans[int(stamp_ns)] = plan
        if self.first_node is not None and 0 <= self.first_node <= plan.N - self.ctrl.min_intervals:
            self._wanted.append((int(stamp_ns), self.first_node))
        while len(self._plans) > self.keep:
            old, _ = self._plans.popitem(last=False)
            for table in (self._trials, self._references, self._last_k, self._steps, self._applied,
                          self._filters):
                for key in [key for key in table if key[0] == old]:
                    del table[key]

    def locate(self, stamp_ns: int) -> tuple[int, int]:
        """(the plan's stamp, grid node k) of a measured state's stamp, or ValueError saying why."""
        stamp_ns = int(stamp_ns)
        h_ns = self.ctrl.h * 1e9
        for S in reversed(self._plans):
            plan = self._plans[S]
            if S <= stamp_ns < S + plan.T * 1e9:
                k = int(round((stamp_ns - S) / h_ns))
                if abs((stamp_ns - S) - k * h_ns) > 1e3:  # 1 us
                    raise ValueError(f"measured state at t = {(stamp_ns - S) * 1e-9:.6f} s is not a "
                                     f"node of the plan's grid (h = {self.ctrl.h:g} s)")
                if not 0 <= k <= plan.N - self.ctrl.min_intervals:
                    raise ValueError(f"measured state at node {k}: re-plans start at nodes 0.."
                                     f"{plan.N - self.ctrl.min_intervals}")
                return S, k
        raise ValueError("measured state's stamp is not within a published plan's [stamp, stamp + T]")

    def _start(self, x, applied: np.ndarray, k: int, P=None) -> tuple:
        """(L, the bridge controls, predicted mean and covariance at node k + L) of a re-plan
        from the state x (covariance P, default the measurement's) at node k of a trial applying
        the controls `applied` (N, m)."""
        L = self.lookahead if k + self.lookahead <= applied.shape[0] - self.ctrl.min_intervals else 0
        bridge = applied[k:k + L]
        m, P = np.asarray(x, float), self.ctrl.measurement_cov if P is None else P
        for u in bridge:
            m, P = self.ctrl.predict(m, u, P)
        return L, bridge, m, P

    def replan(self, plan_stamp: int, trial: str, k: int, x: np.ndarray,
               measured_at: Optional[float] = None) -> Plan:
        """The plan of the remaining horizon from node k + lookahead of trial `trial` (its u[0]
        applies there; the controls before it are ``meta["bridge_u"]``), warm-started from the
        re-plan prepare() predicted for this state, else from the trial's newest re-plan that
        warm_base takes; a trial's first re-plan from the reference re-plan at that node
        (first_warm_start), once there is one. measured_at: the state's time.monotonic(), from
        which the next one's is expected (prepare's time budget)."""
        key = (int(plan_stamp), trial)
        published = self._plans[plan_stamp]
        prev, start = self._trials.get(key, (published, 0))
        if k < self._last_k.get(key, -1):  # a trial that starts again (the same frame re-used)
            prev, start = published, 0
            self._applied.pop(key, None)
            self._filters.pop(key, None)
        applied = self._applied.setdefault(key, published.u.copy())
        P_x = None
        if self.estimate:  # filtered at node k through the controls the trial applied since
            kf = self._filters.get(key)
            if kf is None or kf.k > k:
                kf = self._filters[key] = KalmanFilter(self.ctrl.predict, self.ctrl.measurement_cov,
                                                       published.mean[0], published.cov[0])
            kf.advance(applied[kf.k:k])
            kf.update(x)
            x, P_x = kf.x, kf.P
        L, bridge, m, P = self._start(x, applied, k, P_x)
        warm, elapsed, kind = prev, k + L - start, "trial" if start else "published"
        predicted, self._next = self._next, None
        if start == 0:
            ref = self.first_warm_start(plan_stamp, k)
            if ref is not None:
                warm, elapsed, kind = ref, 0, "reference"
        elif predicted is not None and predicted[0] == key and predicted[2] == k + L and predicted[3] is prev:
            warm, elapsed, kind = predicted[1], 0, "predicted"
        new = self.ctrl.replan(m, warm, elapsed, P0=P)
        new.meta["start_node"], new.meta["bridge_u"] = k + L, bridge.copy()
        new.meta["warm_start"] = kind
        if kind == "predicted":
            self._fast = new.solve_time
        elif kind == "trial":  # (one that left Newton was hard: predict the next)
            self._steps[key] = (new.iterations if new.success and new.meta.get("method") == "newton"
                                else self.PREDICT_ABOVE + 1)
        if warm_base(new):
            self._trials[key] = (new, k + L)
        if applicable(new):
            applied[k + L:] = new.u[:applied.shape[0] - k - L]
        # the trial's next state: as far on as this one from the one before (the loop's period)
        every = k - self._last_k[key] if -1 < self._last_k.get(key, -1) < k else k
        self._last_k[key] = k
        self._touch(key)
        self._next_wanted = None
        if warm_base(new) and 0 < every and k + every <= published.N - self.ctrl.min_intervals:
            self._next_wanted = (key, k + every)
            self._period = every * self.ctrl.h
            self._due = None if measured_at is None else measured_at + self._period
        return new

    def _touch(self, key: tuple) -> None:
        """key is the most recently re-planned trial (every re-plan sets its _last_k, so that
        table holds every trial known); past max_trials the least recent ones go from all."""
        self._last_k.move_to_end(key)
        while len(self._last_k) > self.max_trials:
            old, _ = self._last_k.popitem(last=False)
            self._trials.pop(old, None)
            self._steps.pop(old, None)
            self._applied.pop(old, None)
            self._filters.pop(old, None)

    def trials_held(self) -> int:
        """Distinct (plan, trial) pairs whose state is kept (at most max_trials)."""
        return len(set(self._trials) | set(self._last_k) | set(self._steps) | set(self._applied))

    def first_warm_start(self, plan_stamp: int, k: int) -> Optional[Plan]:
        """The warm start of a trial's first re-plan, from a state measured at node k: the
        re-plan of the published plan from its own mean at node k, as if a trial had been measured
        there (made by prepare(); None until then: the call asks for it, and k becomes
        ``first_node``, where the references of the plans added next are made at once).

        The published plan is optimal for its initial covariance, a re-plan for the measurement's:
        under q_var 1e4 the re-plans co-contract half as much, and a first re-plan warm-started
        from the published plan took 10 Newton steps instead of 4 from this reference."""
        key = (int(plan_stamp), int(k))
        self.first_node = int(k)
        if key not in self._references and key not in self._wanted:
            self._wanted.append(key)
        return self._references.get(key)

    @staticmethod
    def reply_controls(plan: Plan) -> np.ndarray:
        """The rows of a re-plan's reply from its measured node on: the controls until the
        re-plan's start node (the lookahead's ``bridge_u``), then the re-plan's, the last repeated
        to mark T (a trajectory's last point)."""
        bridge = plan.meta.get("bridge_u", np.zeros((0, plan.u.shape[1])))
        return np.vstack([bridge, plan.u, plan.u[-1:]])

    def deadline_of(self, plan: Plan) -> float:
        """The limit (s) an iterate applied at its deadline stopped at: the soft deadline, or the
        give-up limit past it."""
        ctrl = self.ctrl
        return (ctrl.give_up if plan.meta.get("past_deadline") or not ctrl.time_limit else ctrl.time_limit) or 0.0

    def prepare(self, margin: float = 0.001, interrupt: Optional[Callable[[], bool]] = None) -> bool:
        """See _prepare; with ``alone`` its solves evaluate their stages on the calling thread
        only (core.stagewise.serial): spare-time work leaves the other cores to other processes."""
        if not self.alone:
            return self._prepare(margin, interrupt)
        from .core.stagewise import serial

        with serial():
            return self._prepare(margin, interrupt)

    def _prepare(self, margin: float, interrupt: Optional[Callable[[], bool]]) -> bool:
        """Between re-plans (the planner node calls it when no measured state waits): make one
        reference re-plan that first_warm_start asked for, else the predicted re-plan of the
        newest re-planned trial's next measured state: its newest re-plan re-planned from its own
        mean at that node, as if measured there. That state's re-plan then warm-starts from it and
        only corrects the measured deviation: under q_var 1e4, 3.6 Newton steps instead of 8.5 (the
        prediction takes the others: each re-plan starts from the measurement's covariance, not
        the one its predecessor propagated there).

        The prediction is Newton alone (ShrinkingHorizon.newton_iterate): its converged plan, or
        its iterate where it stopped if that is close to a KKT point (Newton's deadline rule), is
        the warm start. It stops at its time limit, and with ``interrupt`` (called between Newton
        steps; True: a measured state has come) at once when the state comes; the limit is then a
        period past the state's due time (replan's measured_at; unknown: the re-planner's
        give_up). Without interrupt the limit is the due time less ``margin`` s, plus as long as
        the newest re-plan from a prediction took (at most half the period): finishing a little
        late and then re-planning fast beats re-planning from the trial's plan. (Not starting a
        prediction that the newest one's duration says will not finish was worse over DDS: after
        one slow re-plan none was made again.) Under q_var 1e4 a prediction stopped after 5 ms
        left the re-plan 5.0 Newton steps instead of 8.5 (8 ms: 4.4). False if there was nothing
        to make."""
        while self._wanted:
            stamp, k = self._wanted.pop(0)
            published = self._plans.get(stamp)
            if published is None or (stamp, k) in self._references:
                continue
            L, _, m, P = self._start(published.mean[k], published.u, k)
            ref = self.ctrl.replan(m, published, k + L, P0=P)
            self._references[(stamp, k)] = ref if warm_base(ref) else None
            return True
        if self._next_wanted is None or not self.predict:
            return False
        (key, k), self._next_wanted = self._next_wanted, None
        if key not in self._trials or self._steps.get(key, self.PREDICT_ABOVE + 1) <= self.PREDICT_ABOVE:
            return False
        prev, start = self._trials[key]
        if k < start:  # (a lookahead longer than the period) no mean of prev's there to start from
            return False
        L, _, m, P = self._start(prev.mean[k - start], self._applied[key], k)
        if self._due is None:
            limit = self.ctrl.give_up
        elif interrupt is not None:  # it stops when the state comes; the limit is a safeguard
            limit = max(0.0, self._due - time.monotonic()) + (self._period or 0.0)
        else:
            limit = self._due - margin - time.monotonic() + min(self._fast, 0.5 * (self._period or 0.0))
            if limit <= 0:
                return False
        pred = self.ctrl.newton_iterate(m, prev, k + L - start, P0=P, time_limit=limit, interrupt=interrupt)
        if pred is not None and warm_base(pred):
            self._next = (key, pred, k + L, prev)
        # a prediction that did not converge took more steps than it had: predict the next one too
        self._steps[key] = pred.iterations if pred is not None and pred.success else self.PREDICT_ABOVE + 1
        return True
