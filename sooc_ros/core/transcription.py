"""The Solver: an NLP built once (core.nlp) and the solution methods tried in order (core.methods).

:meth:`Solver.solve` re-solves the NLP for new initial conditions (m0, P0) and parameter values,
optionally warm-started from a Plan; the first method that accepts the start and does not give up
makes the plan.
"""
from __future__ import annotations

import threading
import time
from typing import Callable, Mapping, Optional, Sequence

import casadi as ca
import numpy as np

from . import validation as V
from .codegen import WARNINGS as codegen_warnings
from .errors import Cancelled, CompileError, InvalidProblem, SolveError
from .kernels import StageKernels, build_kernels, structure_signature
from .methods import DEFAULT_METHODS, METHODS, Start
from .nlp import NLP, TRANSCRIPTIONS  # noqa: F401 (re-exported)
from .plan import Plan
from .problem import Problem

DEFAULT_IPOPT = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-8,
    "hessian_approximation": "exact",
    # the filter's largest constraint violation, times max(1, theta_0): Ipopt's 1e4 lets the iterates
    # trade constraint violation for objective where the objective is unbounded off the feasible
    # set (a covariance variable made indefinite makes q_var tr(J P J') as negative as it likes)
    "theta_max_fact": 10.0,
}


class Solver:
    """The NLP of a :class:`Problem`, built once and re-solved many times.

    NLP options (core.nlp.NLP): transcription (``multiple_shooting`` or ``collocation``),
    substeps, degree, structured, threads, codegen, expand, kernels (core.kernels: the model's
    compiled per-interval code; given, nothing compiles and the NLP is assembled in milliseconds).
    ipopt: options merged over :data:`DEFAULT_IPOPT` (tol, max_iter and max_wall_time bound every
    method); max_solve_time: Ipopt's max_wall_time; warm_ipopt: extra options of the warm Ipopt.

    methods: the methods to try, in order (core.methods: ``newton``, ``riccati_ipm``,
    ``ipopt_warm``, ``ipopt``). Named explicitly, a method the NLP cannot take is a ValueError
    that says why; by default (None) every method that can take it, in that order. newton=False /
    ipm=False drop those two from the default list.
    """

    def __init__(self, problem: Problem, transcription: str = "multiple_shooting", substeps: int = 1,
                 degree: int = 3, ipopt: Optional[Mapping] = None, expand: bool = True,
                 max_solve_time: Optional[float] = None, codegen: bool = False,
                 warm_ipopt: Optional[Mapping] = None, structured: bool = True,
                 threads: int = 1, newton: bool = True, ipm: bool = True,
                 kernels: Optional[StageKernels] = None,
                 methods: Optional[Sequence[str]] = None) -> None:
        opts = dict(DEFAULT_IPOPT)
        opts.update(dict(ipopt or {}))
        if max_solve_time is not None:
            opts["max_wall_time"] = V.positive(max_solve_time, "max_solve_time")
        self.problem = problem
        self._options = dict(transcription=transcription, substeps=substeps, degree=degree,
                             ipopt=ipopt, expand=expand, max_solve_time=max_solve_time,
                             codegen=codegen, warm_ipopt=warm_ipopt, structured=structured,
                             threads=threads, newton=newton, ipm=ipm, methods=methods)
        self.nlp = NLP(problem, transcription=transcription, substeps=substeps, degree=degree,
                       structured=structured, threads=threads, codegen=codegen, expand=expand,
                       kernels=kernels)
        t0 = time.perf_counter()
        self.methods = self._methods(methods, opts, dict(warm_ipopt or {}), newton, ipm)
        self.build_time = self.nlp.build_time + time.perf_counter() - t0
        self._lock = threading.Lock()

    def _methods(self, names, opts, warm_opts, newton: bool, ipm: bool) -> list:
        explicit = names is not None
        if not explicit:
            names = [n for n in DEFAULT_METHODS
                     if (newton or n != "newton") and (ipm or n != "riccati_ipm")]
        out = []
        for name in names:
            if name not in METHODS:
                raise InvalidProblem(f"unknown method {name!r}; methods: {list(METHODS)}")
            cls = METHODS[name]
            why = cls.refusal(self.nlp, opts)
            if why:
                if explicit:
                    raise InvalidProblem(f"method {name!r} cannot solve this problem: {why}")
                continue
            out.append(cls(self.nlp, opts, warm_opts) if name == "ipopt_warm" else cls(self.nlp, opts))
        if not out:
            raise InvalidProblem("no solution method given (methods is empty)")
        return out

    # ---------------------------------------------------------------- what callers look at
    def method(self, name: str):
        """The method of that name in this solver's list, or None."""
        return next((m for m in self.methods if m.name == name), None)

    @property
    def newton(self):
        """core.newton.NewtonReplanner when Newton re-planning is among the methods, else None."""
        m = self.method("newton")
        return m.replanner if m else None

    @property
    def ipm(self):
        """core.ipm.RiccatiIPM when the Riccati IPM is among the methods, else None."""
        m = self.method("riccati_ipm")
        return m.ipm if m else None

    @property
    def nlp_solver(self) -> ca.Function:
        """The cold Ipopt instance (an Ipopt built for the NLP's options)."""
        m = self.method("ipopt") or METHODS["ipopt"](self.nlp, self.methods[0].options)
        return m.instance()

    def warm_solver(self) -> Optional[ca.Function]:
        """The warm-started Ipopt instance, made now (not on the first re-plan), if it is a method."""
        m = self.method("ipopt_warm")
        return m.instance() if m else None

    def __getattr__(self, name):  # the NLP's sizes, bounds and values (lbg, kernels, threads, ...)
        if name in ("nlp", "problem", "methods", "_options"):
            raise AttributeError(name)
        return getattr(self.nlp, name)

    def parameter_vector(self, m0=None, P0=None, params: Optional[Mapping] = None) -> np.ndarray:
        return self.nlp.parameter_vector(m0, P0, params)

    def grid_error(self, plan: Plan, refine: int = 8, double: bool = True, richardson: bool = False) -> dict:
        """Discretisation-error estimates of a plan this solver made, also stored in
        ``plan.meta["grid_error"]``: the plan's controls re-integrated ``refine`` times finer
        (core.nlp.NLP.grid_error: the integration error of its numbers), and with ``double`` the
        same problem solved on 2N intervals (``cost_2N``, ``cost_abs_2N``, ``final_cov_rel_2N``:
        the error of the optimum from the grid, which re-integration cannot see; a cold solve
        around the same kernels, no compile). ``cost_abs`` is the larger of the two cost
        differences: "cost 1.014 ± 0.018 (grid)".

        richardson: also on 4N intervals, and the cost extrapolated from the three grids with
        their observed order p = log2(|c_N - c_2N| / |c_2N - c_4N|) (``order``, ``cost_4N``,
        ``cost_extrapolated``); ``cost_abs`` is then at least |c_N - c_extrapolated|, which N vs 2N
        understates where the grid converges slowly (p < 1: the spider's plan on the step of φ).
        Where the three costs do not converge monotonically (no order is observed), cost_abs is
        at least twice the largest difference plus |c_N - c_4N|."""
        pvec = getattr(plan, "_pvec", None)
        pvec = self.parameter_vector() if pvec is None else pvec
        est = self.nlp.grid_error(plan, pvec, refine)
        est["cost_abs_refined"] = est["cost_abs"]
        if double:
            import dataclasses

            pb = self.problem
            guess = None if pb.u_guess is None else np.repeat(np.asarray(pb.u_guess), 2, axis=0)
            fine = dataclasses.replace(pb, N=2 * pb.N, u_guess=guess)
            kw = dict(self._options)
            if self.nlp.kernels is not None:
                kw["kernels"] = self.nlp.kernels
            else:  # the whole NLP: interpreted, a 2N estimate must not start a compile
                kw["codegen"] = False
            plan2 = Solver(fine, **kw).solve(m0=pvec[:self.n], P0=plan.cov[0],
                                             params=self.nlp.parameter_values(pvec))
            plan4 = None
            if richardson and plan2.success:
                guess4 = None if pb.u_guess is None else np.repeat(np.asarray(pb.u_guess), 4, axis=0)
                plan4 = Solver(dataclasses.replace(pb, N=4 * pb.N, u_guess=guess4), **kw).solve(
                    m0=pvec[:self.n], P0=plan.cov[0], params=self.nlp.parameter_values(pvec))
            if plan2.success:
                P2, P = plan2.cov[-1], plan.cov[-1]
                est.update(cost_2N=plan2.cost, cost_abs_2N=abs(plan2.cost - plan.cost),
                           final_cov_rel_2N=float(np.linalg.norm(P2 - P) / max(np.linalg.norm(P2), 1e-300)))
                est["cost_abs"] = max(est["cost_abs"], est["cost_abs_2N"])
                if plan4 is not None and plan4.success:
                    est.update(_richardson(plan.cost, plan2.cost, plan4.cost))
                    est["cost_abs"] = max(est["cost_abs"], est["cost_abs_extrapolated"])
                elif plan4 is not None:
                    est["cost_4N"], est["status_4N"] = None, plan4.status
                est["cost_rel"] = est["cost_abs"] / max(abs(plan2.cost), 1e-300)
            else:
                est["cost_2N"] = None
                est["status_2N"] = plan2.status
        plan.meta["grid_error"] = est
        return est

    def initial_guess(self, pvec: np.ndarray) -> np.ndarray:
        return self.nlp.initial_guess(pvec)

    # ---------------------------------------------------------------- solve
    def solve(self, m0=None, P0=None, params: Optional[Mapping] = None,
              warm_start: Optional[Plan] = None, time_limit: Optional[float] = None,
              skip: Sequence[str] = (), interrupt: Optional[Callable[[], bool]] = None,
              progress: Optional[Callable[[str, int, float, float, float], None]] = None,
              cancelled: Optional[Callable[[], bool]] = None) -> Plan:
        """Solve for the given initial mean/covariance and parameters; returns a :class:`Plan`.
        A warm start whose size is another NLP's is ignored (a cold solve). Calls from several
        threads are serialised (the IPM and Newton work in fixed buffers). time_limit (s): the
        solve's deadline, counted from this call (core.methods: an interior-point method stopped
        by it returns its iterate, ``plan.meta["deadline_iterate"]``). skip: names of this solver's
        methods not to try this time (e.g. one that just gave up on the same start). interrupt:
        called between Newton steps; True stops Newton as the deadline does (core.methods).
        progress(method, iteration, primal_inf, dual_inf, objective): called at each iteration of
        every method (NaN for what a method does not have at hand: Newton's and the
        interior-point methods' objective, Ipopt's dual infeasibility). cancelled(): asked at each
        of those iterations and before each method; True raises errors.Cancelled."""
        t_call = time.perf_counter()
        if time_limit is not None:
            time_limit = V.positive(time_limit, "time_limit")
        pvec = self.parameter_vector(m0, P0, params)
        if warm_start is not None and (warm_start.w is None or warm_start.w.shape != (self.nlp.layout.nw,)):
            warm_start = None
        if cancelled is not None:
            report = progress

            def progress(method, it, primal, dual, objective=float("nan")):
                if report is not None:
                    report(method, it, primal, dual, objective)
                if cancelled():
                    raise Cancelled(f"cancelled at {method} iteration {it}")
        with self._lock:
            start = Start(pvec, ca.DM(pvec.tolist()), warm_start, self.nlp.layout.ng,
                          t_call + time_limit if time_limit is not None else float("inf"), interrupt,
                          progress)
            spent, tried = 0.0, []
            for method in self.methods:
                if method.name in skip or not method.accepts(start):
                    continue
                if cancelled is not None and cancelled():
                    raise Cancelled(f"cancelled before {method.name}")
                t0 = time.perf_counter()
                plan = method.solve(start)
                if cancelled is not None and cancelled():  # (after a method's last iteration)
                    raise Cancelled(f"cancelled during {method.name}")
                if plan is not None:
                    plan.solve_time += spent  # a failed try before counts
                    plan._pvec = pvec  # for grid_error (not saved with the plan)
                    if tried:
                        plan.meta["gave_up"] = tried
                    return plan
                spent += time.perf_counter() - t0
                tried.append(f"{method.name}: {method.reason}" if method.reason else method.name)
        kind = "warm" if warm_start is not None else "cold"
        if tried:
            raise SolveError(f"every method that takes a {kind} start gave up: {'; '.join(tried)}")
        raise InvalidProblem(f"no method of {[m.name for m in self.methods]} takes a {kind} start")


def _richardson(c1: float, c2: float, c4: float) -> dict:
    """The cost on N, 2N and 4N intervals -> the observed order, the extrapolated cost and the N
    grid's error from it (see Solver.grid_error)."""
    d1, d2 = abs(c1 - c2), abs(c2 - c4)
    out = {"cost_4N": c4, "order": None, "cost_extrapolated": None}
    same_sign = (c1 - c2) * (c2 - c4) > 0
    if same_sign and d2 > 0 and d1 / d2 > 1.05:
        p = min(float(np.log2(d1 / d2)), 8.0)
        c_inf = c4 + (c4 - c2) / (2.0 ** p - 1.0)
        out.update(order=p, cost_extrapolated=c_inf, cost_abs_extrapolated=abs(c1 - c_inf))
    else:  # no asymptotic convergence seen on these grids
        out["cost_abs_extrapolated"] = 2.0 * max(d1, d2) + abs(c1 - c4)
    return out


# s: a cold solve with the most threads longer than this ends fastest_threads' measurement
FASTEST_THREADS_BUDGET = 5.0


def fastest_threads(problem: Problem, kernels: StageKernels, candidates=(1, 2), repeats: int = 2,
                    budget: float = FASTEST_THREADS_BUDGET, **options) -> tuple["Solver", dict]:
    """Build the NLP with each thread count and time cold solves from the default guess here and
    now (candidates alternating, the most threads first, the fastest of ``repeats`` each): which
    count is faster depends on the CPU and on what else runs (a 2-core Xeon was faster with 1
    thread in one session, with 2 in another; timing the derivative evaluations alone picked the
    slower one). A first cold solve with the most threads that takes longer than ``budget`` s
    ends the measurement with that count: so long a solve is the per-interval derivatives, which
    the threads share, and timing the other counts would cost the planner's first plan several
    such solves. Returns (the fastest Solver, {threads: seconds of its fastest cold solve})."""
    order = sorted({int(c) for c in candidates}, reverse=True)
    solvers = {c: Solver(problem, kernels=kernels, threads=c, **options) for c in order}
    timings = {c: float("inf") for c in order}
    for r in range(max(1, int(repeats))):
        for c in order:
            t0 = time.perf_counter()
            solvers[c].solve()
            timings[c] = min(timings[c], time.perf_counter() - t0)
            if r == 0 and c == order[0] and timings[c] > budget:
                return solvers[c], {c: timings[c]}
    best = min(timings, key=timings.get)
    return solvers[best], timings


def solve(problem: Problem, warm_start: Optional[Plan] = None, **solver_options) -> Plan:
    """Build the NLP of ``problem`` and solve it once (see :class:`Solver` for options)."""
    return Solver(problem, **solver_options).solve(warm_start=warm_start)


class KernelCache:
    """Kernels by structure (:func:`structure_signature`), so that a Solver for any problem whose
    structure was met before is assembled in milliseconds, and a structure compiles once (on disk
    too: core.codegen's cache). Used by ``sooc plan``, ``sooc reproduce`` and the bench; a problem
    the kernels cannot serve (collocation, the unstructured NLP) gets a Solver of its own.

    codegen: compile the kernels to C; without a compiler (or when a compile fails) the kernels
    are interpreted CasADi and the reason is appended to ``warnings``."""

    def __init__(self, codegen: bool = True, tiered: bool = False) -> None:
        self.codegen = bool(codegen)
        self.tiered = bool(tiered)  # build_kernels(tiered=...): for long-lived processes (nodes)
        self.warnings: list = []
        self._kernels: dict = {}
        # progress(text): told what a kernel build is doing (a large model's symbolic build and
        # compile take minutes); `sooc plan` prints it, the planner node logs it
        self.progress: Optional[Callable[[str], None]] = None

    def upgrade(self) -> bool:
        """Swap in the optimised kernels of tiered builds whose background compile is done;
        True if any were (Solvers made from the old ones keep them: re-make those)."""
        done = False
        for key, k in list(self._kernels.items()):
            new = k.upgraded()
            if new is not None:
                self._kernels[key] = new
                done = True
        return done

    def kernels(self, problem: Problem, substeps: int = 1, codegen: Optional[bool] = None) -> StageKernels:
        codegen = self.codegen if codegen is None else bool(codegen)
        key = (structure_signature(problem, substeps), codegen)
        if key not in self._kernels:
            try:
                self._kernels[key] = build_kernels(problem, substeps, codegen=codegen,
                                                   tiered=self.tiered and codegen, progress=self.progress)
            except CompileError as exc:  # no compiler / compile failed: the same kernels interpreted
                self.warnings.append(f"code generation failed, solving without it: {exc}")
                self._kernels[key] = build_kernels(problem, substeps, codegen=False)
            finally:
                while codegen_warnings:  # the compile cache's: a damaged library, an unwritable folder
                    self.warnings.append(codegen_warnings.pop(0))
        return self._kernels[key]

    def has(self, problem: Problem, substeps: int = 1, codegen: Optional[bool] = None) -> bool:
        """Whether kernels serving problem's structure are built already (no build, no compile)."""
        codegen = self.codegen if codegen is None else bool(codegen)
        return (structure_signature(problem, substeps), codegen) in self._kernels

    def solver(self, problem: Problem, **options):
        """A Solver of problem with these Solver options (``codegen`` among them overrides the
        cache's default for this problem)."""
        codegen = options.pop("codegen", None)
        if options.get("transcription", "multiple_shooting") != "multiple_shooting" \
                or not options.get("structured", True):
            return Solver(problem, codegen=self.codegen if codegen is None else bool(codegen), **options)
        return Solver(problem, kernels=self.kernels(problem, options.get("substeps", 1), codegen),
                      **options)
