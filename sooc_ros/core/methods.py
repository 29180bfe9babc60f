"""Solution methods of a built NLP (core.nlp), tried in order by core.transcription.Solver.

A method is made for one NLP (``Method(nlp, options)``); :meth:`Method.refusal` says before that
why it can never solve a given NLP (None: it can). :meth:`accepts` says whether it takes a given
start (cold from the default guess, or warm from a plan with or without multipliers), and
:meth:`solve` returns a Plan or None when it gives up (the next method then runs; its time counts
in the plan's solve time). Ipopt never gives up: its failures are plans with success False.

- ``newton``: Newton re-planning on the KKT conditions with Riccati steps (core.newton), from a
  warm start with multipliers; 3-6 iterations where warm Ipopt needs 7 or more.
- ``riccati_ipm``: Ipopt's interior-point algorithm with Riccati steps (core.ipm), cold starts;
  Ipopt's iteration counts at a fraction of the time, with Ipopt's problem scaling
  (``nlp_scaling_method`` gradient-based, its default, or none).
- ``riccati_ipm_warm``: the same from a plan's primal values with a small initial barrier
  parameter (WARM_MU_INIT), for the warm starts Newton gives up on.
- ``ipopt_warm``: Ipopt with warm-start options from a plan's primal and dual values.
- ``ipopt``: Ipopt from the default guess (or a plan's primal values without multipliers).

A solve may have a deadline (``Start.t_end``): Newton and the interior-point methods stop at it
and return their iterate (status ``Maximum_WallTime_Exceeded``, ``meta["deadline_iterate"]``:
the controls inside their bounds) if it is close to a solution (Newton: within its active-set
check's residuals; the IPM: constraint violation <= DEADLINE_PRIMAL), else they give up; a method
that gives up before the deadline leaves the rest to the next one, and Ipopt, which cannot be
stopped at it, does not run with a deadline. ``Start.interrupt`` ends a Newton solve the same way
when it says so (checked between steps; the other methods do not look at it).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Mapping, Optional

import casadi as ca
import numpy as np

from .nlp import NLP
from .plan import Plan

IPM_HELPERS = ("ipm_kkt", "ipm_rhs", "ipm_dirs", "ipm_merit", "ipm_accept")
# the warm interior-point start's barrier parameter: the re-plans Newton gave up on took the
# fewest iterations from 1e-3 (against 1e-1, 1e-2, 1e-4, and with the previous bound multipliers)
WARM_MU_INIT = 1e-3
# an interior-point iterate stopped by a deadline is returned only once its constraint violation
# (max |c|: the shooting gaps, the terminal constraints) is this small
DEADLINE_PRIMAL = 1e-4
# how far past a mean-state bound a Newton re-plan may end and still stand (Newton's steps keep
# the control bounds only; rounding)
STATE_BOUND_TOL = 1e-9
# a plan whose mean state is this near its bound (relative to max(1, |bound|)) holds it there:
# Newton re-planning, which keeps control bounds only, leaves such a plan to the next method
STATE_BOUND_GAP = 1e-6
# Ipopt options the Riccati IPM follows (the other ones it takes are tol, max_iter, max_wall_time)
IPM_IPOPT_OPTIONS = ("mu_init", "barrier_tol_factor", "mu_linear_decrease_factor",
                     "mu_superlinear_decrease_power", "nlp_scaling_max_gradient",
                     "nlp_scaling_min_value", "obj_scaling_factor", "constr_viol_tol", "dual_inf_tol",
                     "compl_inf_tol", "theta_max_fact", "acceptable_tol", "acceptable_iter",
                     "acceptable_dual_inf_tol", "acceptable_constr_viol_tol", "acceptable_compl_inf_tol")
IPM_SCALINGS = ("gradient-based", "none")  # the nlp_scaling_method values it follows

DEFAULT_WARM_IPOPT = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_slack_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "mu_init": 1e-6,
    "mu_strategy": "adaptive",  # measured: 6 iterations for a +-2 deg re-plan of the arm, 21 without
}


@dataclass
class Start:
    """Where a solve starts: the parameter vector, and the warm plan's values when given
    (w with the NLP's size; lam_g and lam_x when the plan has multipliers)."""

    pvec: np.ndarray
    p_dm: ca.DM
    plan: Optional[Plan] = None
    ng: int = -1  # the NLP's constraint count (multipliers of another size are not used)
    t_end: float = float("inf")  # time.perf_counter() deadline of the solve
    # called between Newton steps: True ends the solve as its deadline does (Newton only)
    interrupt: Optional[Callable[[], bool]] = None
    # called at each iteration of every method with (method, iteration, primal infeasibility,
    # dual infeasibility, objective; NaN where a method does not have it at hand: Newton's and the
    # interior-point methods' objective, Ipopt's dual infeasibility); it may raise
    # errors.Cancelled to stop the solve there
    progress: Optional[Callable[[str, int, float, float, float], None]] = None

    def left(self) -> float:
        """Seconds to the deadline (inf without one)."""
        return self.t_end - time.perf_counter()

    @property
    def warm(self) -> bool:
        return self.plan is not None

    @property
    def has_multipliers(self) -> bool:
        p = self.plan
        return p is not None and p.lam_x is not None and p.lam_g is not None \
            and p.lam_g.shape == (self.ng,)

    def dm(self, i: int, value: np.ndarray) -> ca.DM:
        """The plan's x (0), lam_x (1) or lam_g (2) as DM, reusing the solver's own while the
        plan's arrays are the ones it returned (a conversion of the arm's 1,200-vectors is 0.1 ms)."""
        cached = getattr(self.plan, "_dm", None)
        if cached and cached[3] is self.plan.w and cached[4] is self.plan.lam_x \
                and cached[5] is self.plan.lam_g:
            return cached[i]
        return ca.DM(value.tolist())


class Method:
    """See the module docstring. options: the Solver's Ipopt options (tol, max_iter, max_wall_time
    and the barrier options apply to every method)."""

    name = "method"

    @staticmethod
    def refusal(nlp: NLP, options: Mapping) -> Optional[str]:
        return None

    def __init__(self, nlp: NLP, options: Mapping) -> None:
        self.nlp = nlp
        self.options = dict(options)
        self.reason = ""  # why the last solve gave up (returned None)

    def accepts(self, start: Start) -> bool:
        raise NotImplementedError

    def solve(self, start: Start) -> Optional[Plan]:
        raise NotImplementedError

    def _progress(self, start: Start) -> Optional[Callable[..., None]]:
        """The start's progress callback for this method's iterations, (iteration, primal, dual,
        objective = NaN) (None without one)."""
        if start.progress is None:
            return None
        return lambda it, primal, dual, objective=float("nan"): start.progress(self.name, it, primal, dual, objective)


class NewtonMethod(Method):
    name = "newton"

    @staticmethod
    def refusal(nlp: NLP, options: Mapping) -> Optional[str]:
        return nlp.riccati_refusal and f"Newton re-planning needs Riccati steps, and {nlp.riccati_refusal}"

    def __init__(self, nlp: NLP, options: Mapping) -> None:
        super().__init__(nlp, options)
        from .newton import NewtonReplanner

        fns = {**nlp.functions, **nlp.riccati_functions()}
        L = nlp.layout
        self.replanner = NewtonReplanner(
            {k: fns[k] for k in ("jac_g", "grad_f", "hess_lag", "step", "residual")},
            nlp.lbw, nlp.ubw, nlp.lbg, nlp.ubg, L.nZ, L.m, L.N,
            max_total_iter=min(20, int(options.get("max_iter", 3000))),
            max_wall_time=float(options.get("max_wall_time", float("inf"))),
            tol_dual=float(options.get("tol", 1e-8)),
            gradient_scaling=str(options.get("nlp_scaling_method", "gradient-based")) != "none")

    def accepts(self, start: Start) -> bool:
        return start.has_multipliers

    def _crossed_state_bound(self, x: np.ndarray) -> str:
        """Why the re-plan x cannot stand where the NLP bounds mean states (Problem.mean_lb,
        mean_ub), which Newton's steps ignore: the first bound it crosses; "" where x keeps them
        all (x is then a KKT point of the bounded problem too, every state bound inactive)."""
        nlp = self.nlp
        if not nlp.bounds_states:
            return ""
        nZ, nz = nlp.layout.nZ, nlp.layout.nz
        z, lb, ub = x[:nZ], nlp.lbw[:nZ], nlp.ubw[:nZ]
        out = np.flatnonzero((z < lb - STATE_BOUND_TOL) | (z > ub + STATE_BOUND_TOL))
        if not out.size:
            return ""
        j = int(out[0])
        k, i = divmod(j, nz)
        name = nlp.problem.system.state_names[i]
        return (f"the re-plan crosses the bound on the mean state {name} at node {k} ({z[j]:.6g} outside "
                f"[{lb[j]:.6g}, {ub[j]:.6g}]), which Newton re-planning does not keep")

    def _active_state_bound(self, plan: Plan) -> str:
        """Why Newton cannot re-plan from ``plan`` where it holds a mean state on its bound
        (within STATE_BOUND_GAP): its steps keep control bounds only, so they would leave the
        bound (and end outside it, or not converge); "" otherwise."""
        nlp = self.nlp
        if not nlp.bounds_states or plan.w is None:
            return ""
        nZ = nlp.layout.nZ
        z, lb, ub = np.asarray(plan.w, float)[:nZ], nlp.lbw[:nZ], nlp.ubw[:nZ]
        with np.errstate(invalid="ignore"):
            gap = np.minimum(z - lb, ub - z) / np.maximum(1.0, np.minimum(np.abs(lb), np.abs(ub)))
        held = np.flatnonzero(gap <= STATE_BOUND_GAP)
        if not held.size:
            return ""
        k, i = divmod(int(held[0]), nlp.layout.nz)
        return (f"the plan it starts from holds the mean state {nlp.problem.system.state_names[i]} on its "
                f"bound at node {k}, which Newton re-planning does not keep")

    def solve(self, start: Start) -> Optional[Plan]:
        t0 = time.perf_counter()
        p = start.plan
        held = self._active_state_bound(p)
        if held:
            self.reason = held
            return None
        deadline = start.t_end < float("inf") or start.interrupt is not None
        try:
            res = self.replanner.solve(p.w, start.pvec, p.lam_g, p.lam_x, t_end=start.t_end,
                                       iterate_at_deadline=deadline, interrupt=start.interrupt,
                                       progress=self._progress(start))
        except RuntimeError as exc:  # an evaluation error (e.g. NaN) is the next method's to handle
            res, self.replanner.last_reason = None, f"evaluation error: {exc}"
        if res is None:
            self.reason = self.replanner.last_reason
            return None
        crossed = self._crossed_state_bound(res.x)
        if crossed:  # Newton keeps control bounds only: a point inside the state bounds is the answer
            self.reason = crossed
            return None
        sol = {"x": res.x, "lam_x": res.lam_x, "lam_g": res.lam_g}
        status = ("Maximum_WallTime_Exceeded" if not res.converged else
                  "Newton_Acceptable" if res.wrong_sign > 0 else "Newton_Converged")
        stats = {"success": res.converged, "iter_count": res.iterations, "return_status": status}
        plan = self.nlp.plan(sol, stats, start.pvec, time.perf_counter() - t0, self.name)
        plan.meta["replan"] = {"method": "newton", "primal_inf": res.primal_inf,
                               "dual_inf": res.dual_inf, "active_set_changes": res.active_set_changes,
                               "wrong_sign_multiplier": res.wrong_sign, "gradient_scale": res.gradient_scale}
        if not res.converged:
            plan.meta["deadline_iterate"] = True  # the Newton iterate at the solve's deadline
        return plan


class RiccatiIPMMethod(Method):
    name = "riccati_ipm"

    @staticmethod
    def refusal(nlp: NLP, options: Mapping) -> Optional[str]:
        if nlp.riccati_refusal:
            return f"the Riccati IPM needs Riccati steps, and {nlp.riccati_refusal}"
        scaling = str(options.get("nlp_scaling_method", "gradient-based"))
        if scaling not in IPM_SCALINGS:
            return (f"the Riccati IPM follows Ipopt's nlp_scaling_method {' and '.join(IPM_SCALINGS)}, "
                    f"not {scaling!r}")
        return None

    def __init__(self, nlp: NLP, options: Mapping) -> None:
        super().__init__(nlp, options)
        from .ipm import RiccatiIPM, helper_functions

        key = ("riccati_ipm", tuple(sorted((k, repr(v)) for k, v in options.items())))
        shared = nlp.ipms  # the cold and warm methods of one NLP share one IPM (its buffers)
        if key not in shared:
            L = nlp.layout
            fns = {**nlp.functions, **nlp.riccati_functions(),
                   **helper_functions(nlp.lbw, nlp.ubw, nlp.lbg, L.nZ, L.m, L.N,
                                      nlp.functions["jac_g"].sparsity_out(1))}
            shared[key] = RiccatiIPM(
                {k: fns[k] for k in ("nlp", "jac_g", "grad_f", "hess_lag", "step") + IPM_HELPERS},
                nlp.lbw, nlp.ubw, L.nZ, L.m, L.N, tol=float(options.get("tol", 1e-8)),
                max_iter=min(200, int(options.get("max_iter", 3000))),
                max_wall_time=float(options.get("max_wall_time", float("inf"))),
                lbg=nlp.lbg, nlp_scaling_method=str(options.get("nlp_scaling_method", "gradient-based")),
                **{k: float(v) for k, v in options.items() if k in IPM_IPOPT_OPTIONS})
        self.ipm = shared[key]

    def accepts(self, start: Start) -> bool:
        return not start.warm

    def _start(self, start: Start) -> tuple[np.ndarray, dict]:
        """The primal guess and the IPM's start options."""
        return self.nlp.initial_guess(start.pvec), {}

    def solve(self, start: Start) -> Optional[Plan]:
        t0 = time.perf_counter()
        guess, kw = self._start(start)
        deadline = start.t_end < float("inf")
        try:
            res = self.ipm.solve(guess, start.pvec, t_end=start.t_end if deadline else None,
                                 progress=self._progress(start), **kw)
        except RuntimeError as exc:  # an evaluation error (e.g. NaN): Ipopt has the means to recover
            res, self.reason = None, f"evaluation error: {exc}"
        else:
            self.reason = (self.ipm.failure or "gave up") if res is None else ""
        if res is None:
            return None
        converged = res.status in ("converged", "acceptable")
        if not converged and deadline and not (res.iterations > 0 and res.primal_inf <= DEADLINE_PRIMAL):
            self.reason = (f"deadline after {res.iterations} iterations, the iterate not yet feasible "
                           f"(primal {res.primal_inf:.1e} > {DEADLINE_PRIMAL:g})")
            return None
        sol = {"x": res.x, "lam_x": res.lam_x, "lam_g": res.lam_g}
        stats = {"success": converged, "iter_count": res.iterations,
                 "return_status": {"converged": "IPM_Converged", "acceptable": "IPM_Acceptable"}.get(
                     res.status, "Maximum_WallTime_Exceeded")}
        plan = self.nlp.plan(sol, stats, start.pvec, time.perf_counter() - t0, self.name)
        plan.meta["ipm"] = {"primal_inf": res.primal_inf, "dual_inf": res.dual_inf,
                            "compl_inf": res.compl_inf, "regularisations": res.regularisations,
                            "restorations": res.restorations}
        if not converged and deadline:
            plan.meta["deadline_iterate"] = True  # stopped at the solve's deadline, inside the bounds
        return plan


class RiccatiIPMWarmMethod(RiccatiIPMMethod):
    """The Riccati IPM from a plan's primal values, mu_init = WARM_MU_INIT (its multipliers are
    Ipopt's least-squares ones: starting from the plan's bound multipliers took more iterations)."""

    name = "riccati_ipm_warm"

    def accepts(self, start: Start) -> bool:
        return start.warm

    def _start(self, start: Start) -> tuple[np.ndarray, dict]:
        return np.asarray(start.plan.w, float), {"mu_init": WARM_MU_INIT}


class IpoptIterations(ca.Callback):
    """Ipopt's iteration callback (nlpsol's ``iteration_callback``, given once, when the instance
    is made): during a solve its ``hook(iteration, objective, primal_inf)`` is called at every
    Ipopt iteration, primal_inf being the largest bound or constraint violation of the iterate.
    An error the hook raises (errors.Cancelled from a progress callback) stops Ipopt there
    (User_Requested_Stop) and is kept in ``stopped`` for the solve to raise again."""

    def __init__(self, nlp: NLP, n_p: int) -> None:
        ca.Callback.__init__(self)
        nx, ng = nlp.lbw.size, nlp.lbg.size
        self._sparsity = [ca.Sparsity.dense(n, 1) for n in (nx, 1, ng, nx, ng, n_p)]  # nlpsol's outputs
        self._bounds = (nlp.lbw, nlp.ubw, nlp.lbg, nlp.ubg)
        self.hook: Optional[Callable[[int, float, float], None]] = None
        self.stopped: Optional[BaseException] = None
        self.iteration = 0
        self.construct("sooc_ipopt_iterations", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "stop"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return self._sparsity[i]

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, 1)

    def begin(self, hook: Optional[Callable[[int, float, float], None]]) -> None:
        self.hook, self.stopped, self.iteration = hook, None, 0

    def eval(self, arg):
        it, self.iteration = self.iteration, self.iteration + 1
        if self.hook is None or self.stopped is not None:
            return [0]
        x, g = np.asarray(arg[0], float).ravel(), np.asarray(arg[2], float).ravel()
        lbx, ubx, lbg, ubg = self._bounds
        primal = max(float(np.max(np.maximum(lbg - g, g - ubg), initial=0.0)),
                     float(np.max(np.maximum(lbx - x, x - ubx), initial=0.0)), 0.0)
        try:
            self.hook(it, float(arg[1]), primal)
        except Exception as exc:  # noqa: BLE001 - raised again by the solve, after Ipopt stops
            self.stopped = exc
            return [1]
        return [0]


class IpoptMethod(Method):
    """Ipopt from the default guess, or from a plan's primal values. A start's progress callback
    is called at each Ipopt iteration (the objective and primal infeasibility of the iterate; the
    dual infeasibility, which the iteration callback does not see, as NaN) and may stop it there."""

    name = "ipopt"

    def __init__(self, nlp: NLP, options: Mapping) -> None:
        super().__init__(nlp, options)
        self._instance = None
        self._iterations: Optional[IpoptIterations] = None
        # numpy -> DM costs ~120 ns per element, a list half, a DM nothing
        self._bounds = {k: ca.DM(v.tolist()) for k, v in
                        (("lbx", nlp.lbw), ("ubx", nlp.ubw), ("lbg", nlp.lbg), ("ubg", nlp.ubg))}

    def instance(self, n_p: Optional[int] = None) -> ca.Function:
        """The nlpsol instance (Ipopt options are per instance), made on first use with its
        iteration callback (n_p: the parameter vector's size; None: the default vector's)."""
        if self._instance is None:
            self._iterations = IpoptIterations(self.nlp, self.nlp.parameter_vector().size if n_p is None else n_p)
            self._instance = self.nlp.make_ipopt(self.options, {"iteration_callback": self._iterations})
        return self._instance

    def accepts(self, start: Start) -> bool:
        return True

    def _args(self, start: Start) -> dict:
        if start.warm:
            return {"x0": start.dm(0, start.plan.w)}
        return {"x0": ca.DM(self.nlp.initial_guess(start.pvec).tolist())}

    def solve(self, start: Start) -> Optional[Plan]:
        if start.t_end < float("inf"):
            self.reason = "Ipopt cannot be stopped at the solve's deadline"
            return None
        t0 = time.perf_counter()
        solver = self.instance(start.pvec.size)
        progress = self._progress(start)
        self._iterations.begin(None if progress is None else lambda it, f, primal: progress(it, primal, float("nan"), f))
        try:
            sol = solver(p=start.p_dm, **self._bounds, **self._args(start))
        finally:
            stopped, self._iterations.hook = self._iterations.stopped, None
        if stopped is not None:
            raise stopped
        return self.nlp.plan(sol, solver.stats(), start.pvec, time.perf_counter() - t0, "ipopt")


class IpoptWarmMethod(IpoptMethod):
    """Ipopt with warm-start options from a plan's primal and dual values."""

    name = "ipopt_warm"

    def __init__(self, nlp: NLP, options: Mapping, warm_options: Optional[Mapping] = None) -> None:
        super().__init__(nlp, {**options, **DEFAULT_WARM_IPOPT, **dict(warm_options or {})})

    def accepts(self, start: Start) -> bool:
        return start.has_multipliers

    def _args(self, start: Start) -> dict:
        p = start.plan
        return {"x0": start.dm(0, p.w), "lam_x0": start.dm(1, p.lam_x), "lam_g0": start.dm(2, p.lam_g)}


METHODS = {m.name: m for m in (NewtonMethod, RiccatiIPMMethod, RiccatiIPMWarmMethod,
                                IpoptWarmMethod, IpoptMethod)}
DEFAULT_METHODS = ("newton", "riccati_ipm", "riccati_ipm_warm", "ipopt_warm", "ipopt")


# Ipopt options a task file may not set: they name files Ipopt writes or reads
IPOPT_FILE_OPTIONS = ("output_file", "option_file_name")


_OPTION_VERDICTS: dict = {}  # (name, repr(value)) -> None or the refusal: each probed once


def ipopt_option_error(options: Mapping, where: str = "solver.ipopt") -> Optional[str]:
    """None when Ipopt takes every option (each tried once per process on a one-variable problem,
    its output silenced), else one sentence naming the first it refuses and why."""
    for name in options:
        if name in IPOPT_FILE_OPTIONS:
            return f"{where}.{name} is not taken from a task file (Ipopt would write or read that file)"
    for name, value in options.items():
        if isinstance(value, bool) or not isinstance(value, (int, float, str)):
            return f"{where}.{name} must be a number or a string, got {type(value).__name__}"
        key = (name, repr(value))
        if key not in _OPTION_VERDICTS:
            _OPTION_VERDICTS[key] = _probe_option(name, value)
        if _OPTION_VERDICTS[key]:
            return f"{where}{_OPTION_VERDICTS[key]}"
    return None


def _probe_option(name: str, value) -> Optional[str]:
    """None if Ipopt takes the option, else the refusal (after the field's path)."""
    from .quiet import silenced

    x = ca.MX.sym("x")
    try:
        with silenced(1):  # Ipopt lists a refused option's documentation on stdout
            probe = ca.nlpsol("ipopt_option_probe", "ipopt", {"x": x, "f": x ** 2},
                              {"ipopt": {"print_level": 0, "sb": "yes", name: value}, "print_time": False})
            probe(x0=1.0)
        if probe.stats().get("return_status", "") != "Invalid_Option":
            return None
    except RuntimeError as exc:
        text = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
        if "No such IPOPT option" in text:
            return f": no such Ipopt option {name!r}"
    return f".{name} = {str(value)[:60]!r} is refused by Ipopt (of the wrong type or outside its range)"
