"""Direct transcription of the (m, P) optimal control problem and its solution with Ipopt.

A :class:`Solver` builds the NLP once for a problem structure; :meth:`Solver.solve` re-solves it
for new initial conditions (m0, P0) and parameter values, optionally warm-started from a Plan.
"""
from __future__ import annotations

import threading
import time
from typing import Mapping, Optional

import casadi as ca
import numpy as np

from . import validation as V
from .covariance import n_vech, unvech
from .kernels import StageKernels, build_kernels, terminal_constraints
from .moments import moment_rhs, pack
from .params import call_with_params, layout, split
from .plan import Plan
from .problem import Problem

TRANSCRIPTIONS = ("multiple_shooting", "collocation")
IPM_HELPERS = ("ipm_kkt", "ipm_rhs", "ipm_dirs", "ipm_merit", "ipm_accept")
# Ipopt options the Riccati IPM follows (the other ones it takes are tol, max_iter, max_wall_time)
IPM_IPOPT_OPTIONS = ("mu_init", "barrier_tol_factor", "mu_linear_decrease_factor",
                     "mu_superlinear_decrease_power")

DEFAULT_WARM_IPOPT = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-6,
    "warm_start_slack_bound_push": 1e-6,
    "warm_start_mult_bound_push": 1e-6,
    "mu_init": 1e-6,
    "mu_strategy": "adaptive",  # measured: 6 iterations for a +-2 deg re-plan of the arm, 21 without
}

DEFAULT_IPOPT = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-8,
    "hessian_approximation": "exact",
}


class Solver:
    """The NLP of a :class:`Problem`, built once and re-solved many times.

    transcription: ``multiple_shooting`` (RK4 with ``substeps`` per interval) or ``collocation``
    (Legendre, ``degree``). ipopt: options merged over :data:`DEFAULT_IPOPT`. expand: evaluate the
    NLP as SX (faster per iteration for these small dense systems). codegen: generate C for the
    NLP (kept as a map over intervals) and compile it once, cached on disk (see core.codegen);
    about 5x faster solves after a one-time compile of ~20 s. warm_ipopt: extra Ipopt options used
    when a warm start with multipliers is given (default: warm_start_init_point and small pushes).
    structured: (multiple shooting) exact Jacobian and Hessian from per-interval derivatives
    scattered into the NLP's sparsity (core.structured) instead of CasADi's whole-NLP colouring;
    same values, 3.5x (Jacobian) and 1.7x (Hessian) cheaper compiled.
    newton: (structured, no path constraints, equality terminal constraints) re-plan from a
    warm start by Newton's method on the KKT conditions with a Riccati recursion (core.newton),
    falling back to the warm Ipopt instance when it does not converge; 3-6 iterations instead of 7.
    ipm: (structured, the same problems as newton, nlp_scaling_method none) solve cold starts by
    Ipopt's interior-point algorithm with Riccati-recursion steps (core.ipm): Ipopt's iterates and
    iteration counts at a third of the time; Ipopt solves where it gives up.
    threads: (structured) evaluate the per-interval Jacobian and Hessian on this many threads
    (OpenMP in the generated C, CasADi threads interpreted); on the 2-core arm benchmark 2 threads
    halve the Hessian time and cut a cold solve by ~15 %. 1 (default) leaves cores to other nodes.
    """

    def __init__(self, problem: Problem, transcription: str = "multiple_shooting", substeps: int = 1,
                 degree: int = 3, ipopt: Optional[Mapping] = None, expand: bool = True,
                 max_solve_time: Optional[float] = None, codegen: bool = False,
                 warm_ipopt: Optional[Mapping] = None, structured: bool = True,
                 threads: int = 1, newton: bool = True, ipm: bool = True,
                 kernels: Optional[StageKernels] = None) -> None:
        if transcription not in TRANSCRIPTIONS:
            raise ValueError(f"transcription must be one of {TRANSCRIPTIONS}, got {transcription!r}")
        self.problem = problem
        self.transcription = transcription
        self.substeps = V.positive_int(substeps, "substeps")
        self.degree = V.positive_int(degree, "degree")
        s = problem.system
        self.n, self.m = s.n, s.m
        self.nz = s.n + n_vech(s.n)
        self.layout = layout(problem.all_parameters)
        self.np_user = sum(sz for _, sz in self.layout.values())
        self._n_problem_params = sum(v.size for v in problem.parameters.values())
        self.kernels = kernels
        if kernels is not None:
            if transcription != "multiple_shooting" or not structured:
                raise ValueError("kernels serve the structured multiple-shooting transcription only")
            why = kernels.serves(problem, self.substeps)
            if why:
                raise ValueError(why)
        self.rhs = moment_rhs(s, problem.propagation)
        self._running = problem.cost_terms("running")
        self._terminal = problem.cost_terms("terminal")
        opts = dict(DEFAULT_IPOPT)
        opts.update(dict(ipopt or {}))
        if max_solve_time is not None:
            opts["max_wall_time"] = V.positive(max_solve_time, "max_solve_time")
        self.codegen = bool(codegen)
        self.structured = bool(structured)
        self.threads = V.positive_int(threads, "threads")
        self.newton = None  # core.newton.NewtonReplanner when the problem qualifies
        self.ipm = None  # core.ipm.RiccatiIPM for cold solves, when the problem qualifies
        self._want_newton = bool(newton)
        self._want_ipm = bool(ipm)
        self._max_iter = int(opts.get("max_iter", 3000))
        self._max_wall = float(opts.get("max_wall_time", float("inf")))
        self._tol = float(opts.get("tol", 1e-8))
        self._nlp_scaling = str(opts.get("nlp_scaling_method", "gradient-based"))
        self._ipopt_opts = dict(opts)
        self.compile_time, self.compiled_now = 0.0, False  # by this Solver (its kernels or NLP)
        self.warm_opts = {**opts, **DEFAULT_WARM_IPOPT, **dict(warm_ipopt or {})}
        t0 = time.perf_counter()
        self._build(opts, expand)
        self.build_time = time.perf_counter() - t0
        self._bounds_dm = None
        self._lock = threading.Lock()

    # ---------------------------------------------------------------- building blocks
    def _sys_params(self, p):
        """The system's part of the parameter vector (it comes after the problem's)."""
        return p[self._n_problem_params:]

    def _running_fn(self) -> ca.Function:
        """(z, u, t, p) -> vector of running-cost integrands, one per term."""
        n = self.n
        z = ca.SX.sym("z", self.nz)
        u = ca.SX.sym("u", self.m)
        t = ca.SX.sym("t")
        p = ca.SX.sym("p", self.np_user)
        m, P = z[:n], unvech(z[n:], n)
        pd = split(p, self.layout)
        terms = [ca.SX(call_with_params(fn, (m, P, u, t), pd)) for fn in self._running.values()]
        return ca.Function("L", [z, u, t, p], [ca.vertcat(*terms) if terms else ca.SX(0, 1)])

    def _interval_rk4(self, L: ca.Function) -> ca.Function:
        """One interval of RK4 on (z, running-cost quadrature): (z, u, t0, h, p) -> (z_next, l)."""
        z = ca.SX.sym("z", self.nz)
        u = ca.SX.sym("u", self.m)
        t0, hi = ca.SX.sym("t0"), ca.SX.sym("h")
        p = ca.SX.sym("p", self.np_user)
        h = hi / self.substeps
        nl = L.size1_out(0)
        ps = self._sys_params(p)

        def ode(zz, tt):
            return ca.vertcat(self.rhs(zz, u, tt, ps), L(zz, u, tt, p))

        y = ca.vertcat(z, ca.SX.zeros(nl))
        for i in range(self.substeps):
            tt = t0 + i * h
            zz = y[:self.nz]
            k1 = ode(zz, tt)
            k2 = ode(zz + h / 2 * k1[:self.nz], tt + h / 2)
            k3 = ode(zz + h / 2 * k2[:self.nz], tt + h / 2)
            k4 = ode(zz + h * k3[:self.nz], tt + h)
            y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("F", [z, u, t0, hi, p], [y[:self.nz], y[self.nz:]])

    def _interval_collocation(self, L: ca.Function) -> ca.Function:
        """(z_k, Zc, u, t0, h, p) -> (defects, z_end, l) for Legendre collocation of given degree."""
        d, nz = self.degree, self.nz
        tau = [0.0] + ca.collocation_points(d, "legendre")
        C = np.zeros((d + 1, d + 1))
        D = np.zeros(d + 1)
        B = np.zeros(d + 1)
        for j in range(d + 1):
            coeff = np.poly1d([1.0])
            for r in range(d + 1):
                if r != j:
                    coeff *= np.poly1d([1.0, -tau[r]]) / (tau[j] - tau[r])
            D[j] = coeff(1.0)
            dcoeff = np.polyder(coeff)
            for r in range(d + 1):
                C[j, r] = dcoeff(tau[r])
            B[j] = np.polyint(coeff)(1.0)
        zk = ca.SX.sym("zk", nz)
        Zc = ca.SX.sym("Zc", nz, d)
        u = ca.SX.sym("u", self.m)
        t0, h = ca.SX.sym("t0"), ca.SX.sym("h")
        p = ca.SX.sym("p", self.np_user)
        ps = self._sys_params(p)
        Zall = [zk] + [Zc[:, j] for j in range(d)]
        defects, l = [], ca.SX.zeros(L.size1_out(0))
        z_end = D[0] * zk
        for j in range(1, d + 1):
            zp = sum(C[r, j] * Zall[r] for r in range(d + 1))
            tj = t0 + tau[j] * h
            defects.append(h * self.rhs(Zall[j], u, tj, ps) - zp)
            z_end = z_end + D[j] * Zall[j]
            l = l + B[j] * h * L(Zall[j], u, tj, p)
        return ca.Function("Fc", [zk, Zc, u, t0, h, p], [ca.vertcat(*defects), z_end, l])

    def _terminal_costs(self, zN, pd) -> list:
        n = self.n
        mT, PT = zN[:n], unvech(zN[n:], n)
        return [call_with_params(fn, (mT, PT), pd) for fn in self._terminal.values()]

    # ---------------------------------------------------------------- NLP
    def _build(self, opts: dict, expand: bool) -> None:
        pb, n, nz, N, m = self.problem, self.n, self.nz, self.problem.N, self.m
        npar = nz + 1 + self.np_user
        P_ = ca.MX.sym("p", npar)  # (z0, h, parameters): every number a user may change
        z0, hsym, pu = P_[:nz], P_[nz], P_[nz + 1:]
        pd = split(pu, self.layout)
        Z = ca.MX.sym("Z", nz, N + 1)
        U = ca.MX.sym("U", m, N)
        tk = hsym * ca.DM(np.arange(N, dtype=float)).T
        blocks = [ca.vec(Z), ca.vec(U)]
        g, lbg, ubg, gnames = [], [], [], []

        def add(expr, lb, ub, name):
            expr = ca.vec(expr)
            g.append(expr)
            lbg.append(np.broadcast_to(np.asarray(lb, float), (expr.shape[0],)).copy())
            ubg.append(np.broadcast_to(np.asarray(ub, float), (expr.shape[0],)).copy())
            gnames.extend([name] * expr.shape[0])

        structured = self.transcription == "multiple_shooting" and self.structured
        if structured and self.kernels is None:  # else the caller's kernels: nothing compiles
            self.kernels = build_kernels(pb, self.substeps, codegen=self.codegen)
            self.compiled_now, self.compile_time = self.kernels.compiled_now, self.kernels.compile_time
        if structured:
            F1 = self.kernels["stage"]  # (z, u, t, h, p) -> (z_next, l, h_path)
            L = None
        else:
            L = self._running_fn()
            F1 = self._interval_rk4(L)
        nterms = len(self._running)
        # default initial guess: forward rollout of the moment dynamics, one call for all N steps
        zr, Ur, pr = ca.MX.sym("z0", nz), ca.MX.sym("U", m, N), ca.MX.sym("p", 1 + self.np_user)
        tr = pr[0] * ca.DM(np.arange(N, dtype=float)).T
        Zr = F1.mapaccum(N)(zr, Ur, tr, pr[0], ca.repmat(pr[1:], 1, N))[0]
        self._rollout = ca.Function("rollout", [zr, Ur, pr], [Zr])

        add(Z[:, 0] - z0, 0.0, 0.0, "initial")
        if structured:
            Znext = ca.MX.sym("unused", nz, N)  # g comes from core.structured; bounds only here
        elif self.transcription == "multiple_shooting":
            Znext, l = F1.map(N)(Z[:, :-1], U, tk, hsym, pu)
        else:
            Fc = self._interval_collocation(L).map(N)
            Zc = ca.MX.sym("Zc", nz, self.degree * N)
            blocks.append(ca.vec(Zc))
            defects, Znext, l = Fc(Z[:, :-1], Zc, U, tk, hsym, pu)
            add(defects, 0.0, 0.0, "collocation")
        add(Z[:, 1:] - Znext, 0.0, 0.0, "continuity")
        for expr, lb, ub, name in terminal_constraints(pb, Z[:, -1], pd):
            add(expr, lb, ub, name)
        path = []
        for c in pb.path_constraints:
            zs, us, ts = ca.MX.sym("z", nz), ca.MX.sym("u", m), ca.MX.sym("t")
            ps = ca.MX.sym("p", self.np_user)
            hc = ca.vec(call_with_params(c.fn, (zs[:n], us, ts), split(ps, self.layout)))
            H = ca.Function("h", [zs, us, ts, ps], [hc]).map(N)
            nh = hc.shape[0]
            per_node = [np.tile(np.broadcast_to(np.asarray(b, float).reshape(-1), (nh,)), N)
                        for b in (c.lb, c.ub)]  # bounds given per node, repeated over k
            path.append((H, per_node, c.name))
        if structured and path:
            # core.structured orders path constraints node-major: h(z_k, u_k) of every constraint
            nhs = [pn[0].size // N for _, pn, _ in path]
            for k in range(N):
                for (H, (lb, ub), name), nh in zip(path, nhs):
                    add(ca.MX.zeros(nh), lb[k * nh:(k + 1) * nh], ub[k * nh:(k + 1) * nh], name)
        else:
            for H, per_node, name in path:
                add(H(Z[:, :-1], U, tk, pu), *per_node, name)

        w = ca.vertcat(*blocks)
        self._nw = w.shape[0]
        self._nZ, self._nU = nz * (N + 1), m * N
        self.gnames = gnames
        self.lbg, self.ubg = np.concatenate(lbg), np.concatenate(ubg)
        lbw = np.full(self._nw, -np.inf)
        ubw = np.full(self._nw, np.inf)
        lbw[self._nZ:self._nZ + self._nU] = np.tile(pb.u_min, N)
        ubw[self._nZ:self._nZ + self._nU] = np.tile(pb.u_max, N)
        self.lbw, self.ubw = lbw, ubw
        common = {"print_time": False, "error_on_fail": False}
        self.term_names = list(self._running) + list(self._terminal)
        if structured:
            make = self._structured_maker(w, P_, z0, hsym, pu, common)
        else:
            running = ca.sum2(l) if nterms else ca.MX(0, 1)
            terminal = self._terminal_costs(Z[:, -1], pd)
            terms = ca.vertcat(running, *terminal) if (nterms or terminal) else ca.MX(0)
            nlp = {"x": w, "p": P_, "f": ca.sum1(terms), "g": ca.vertcat(*g)}
            # SX: ~10x cheaper to evaluate per plan than the MX graph (it runs after every solve)
            self._terms_fn = ca.Function("terms", [w, P_], [terms]).expand()
            if self.codegen:  # the whole NLP in C: compiled per N (the structured path is not)
                from .codegen import generate_and_compile, nlp_dependencies

                plain = ca.nlpsol("sooc_nlp", "ipopt", nlp, {**common, "expand": False})
                lib, self.compiled_now, self.compile_time = generate_and_compile(
                    nlp_dependencies(plain), "sooc_nlp")
                source = str(lib)
                make = lambda o: ca.nlpsol("sooc", "ipopt", source, {**common, "ipopt": o})  # noqa: E731
            else:
                make = lambda o: ca.nlpsol("sooc", "ipopt", nlp, {**common, "expand": expand, "ipopt": o})  # noqa: E731
        self.nlp_solver = make(opts)
        self._make_warm = lambda: make(self.warm_opts)
        self._warm_solver = None

    def _structured_maker(self, w, P_, z0, h, pu, common):
        """nlpsol factory whose Jacobian/Hessian come from per-interval derivatives (core.structured)."""
        from .structured import StructuredNLP

        mode = "serial" if self.threads == 1 else "thread"
        st = StructuredNLP(self.kernels, self.problem.N, w, P_, z0, h, pu,
                           parallel=(mode, self.threads))
        if st.ng != self.lbg.size:
            raise RuntimeError(f"structured NLP has {st.ng} constraints, expected {self.lbg.size}")
        self._terms_fn = ca.Function("terms", [w, P_], [st.terms])
        fns = st.functions()
        pb = self.problem
        # Riccati steps need: no path constraints, equality g, bounds on the controls only
        riccati = (not pb.path_constraints and np.all(self.lbg == self.ubg)
                   and not np.any(np.isfinite(self.lbw[:self._nZ]))
                   and not np.any(np.isfinite(self.ubw[:self._nZ])))
        newton_ok = self._want_newton and riccati
        # the IPM is Ipopt's algorithm on the unscaled NLP: it stands in for Ipopt only without
        # Ipopt's gradient-based scaling
        ipm_ok = self._want_ipm and riccati and self._nlp_scaling == "none"
        if newton_ok or ipm_ok:
            from .riccati import step_function

            fns["step"] = step_function(st, self.lbg.size)
        if newton_ok:
            from .riccati import residual_function

            fns["residual"] = residual_function(st, self.lbg.size)
        if ipm_ok:
            from .ipm import helper_functions

            fns.update(helper_functions(self.lbw, self.ubw, self.lbg, self._nZ, self.m, pb.N,
                                        st.jac_sparsity))
        if ipm_ok:
            from .ipm import RiccatiIPM

            self.ipm = RiccatiIPM(
                {k: fns[k] for k in ("nlp", "jac_g", "grad_f", "hess_lag", "step") + IPM_HELPERS},
                self.lbw, self.ubw, self._nZ, self.m, pb.N, tol=self._tol,
                max_iter=min(200, self._max_iter), max_wall_time=self._max_wall,
                **{k: float(v) for k, v in self._ipopt_opts.items() if k in IPM_IPOPT_OPTIONS})
        if newton_ok:
            from .newton import NewtonReplanner

            self.newton = NewtonReplanner(
                {k: fns[k] for k in ("jac_g", "grad_f", "hess_lag", "step", "residual")}, self.lbw, self.ubw,
                self.lbg, self.ubg, self._nZ, self.m, pb.N, max_total_iter=min(20, self._max_iter),
                max_wall_time=self._max_wall, tol_dual=self._tol,
                gradient_scaling=self._nlp_scaling != "none")
        self.functions = dict(fns)  # the assembled NLP functions (for measurements and tests)
        for k in ("step", "residual") + IPM_HELPERS:
            fns.pop(k, None)
        nlp = fns.pop("nlp")
        # lam_p would need derivatives of the nlp itself; parameter multipliers are unused
        extra = {"calc_lam_p": False, "no_nlp_grad": True}
        return lambda o: ca.nlpsol("sooc", "ipopt", nlp, {**common, **fns, **extra, "ipopt": o})

    def warm_solver(self) -> ca.Function:
        """The Ipopt instance with warm-start options (Ipopt options are per instance), made once."""
        if self._warm_solver is None:
            self._warm_solver = self._make_warm()
        return self._warm_solver

    # ---------------------------------------------------------------- solve
    def parameter_vector(self, m0=None, P0=None, params: Optional[Mapping] = None) -> np.ndarray:
        pb = self.problem
        m0 = pb.m0 if m0 is None else V.as_vector(m0, self.n, "m0")
        P0 = pb.P0 if P0 is None else V.as_covariance(P0, self.n, "P0")
        values = dict(pb.all_parameters)
        for name, value in dict(params or {}).items():
            if name not in self.layout:
                raise ValueError(f"unknown parameter {name!r}; declared: {sorted(self.layout)}")
            arr = np.atleast_1d(np.asarray(value, float)).reshape(-1)
            if arr.size != self.layout[name][1] or not np.all(np.isfinite(arr)):
                raise ValueError(f"parameter {name!r} must be {self.layout[name][1]} finite numbers")
            values[name] = arr
        user = [values[k] for k in self.layout]
        return np.concatenate([pack(m0, P0), [pb.dt]] + user)

    def initial_guess(self, pvec: np.ndarray) -> np.ndarray:
        """Forward rollout of the moment dynamics under u_guess (default: 0 clipped to bounds)."""
        pb, N = self.problem, self.problem.N
        if pb.u_guess is not None:
            Ug = np.asarray(pb.u_guess, float)
        else:
            Ug = np.tile(np.clip(0.0, pb.u_min, pb.u_max), (N, 1))
        z0 = pvec[:self.nz]
        Z = np.asarray(self._rollout(z0, Ug.T, pvec[self.nz:]))  # (h, parameters)
        if np.all(np.isfinite(Z)) and np.max(np.abs(Z)) <= 1e6:
            Z = np.column_stack([z0, Z])
        else:  # the uncontrolled moments diverge: start from z0 everywhere
            Z = np.tile(z0[:, None], (1, N + 1))
        w0 = np.concatenate([Z.reshape(-1, order="F"), Ug.T.reshape(-1, order="F")])
        if self.transcription == "collocation":
            Zc = np.repeat(Z[:, :-1], self.degree, axis=1)
            w0 = np.concatenate([w0, Zc.reshape(-1, order="F")])
        return w0

    def solve(self, m0=None, P0=None, params: Optional[Mapping] = None,
              warm_start: Optional[Plan] = None) -> Plan:
        """Solve for the given initial mean/covariance and parameters; returns a :class:`Plan`.
        Calls from several threads are serialised (the IPM and Newton work in fixed buffers)."""
        pvec = self.parameter_vector(m0, P0, params)
        with self._lock:
            return self._solve(pvec, warm_start)

    def _solve(self, pvec: np.ndarray, warm_start: Optional[Plan]) -> Plan:
        # numpy -> DM costs ~120 ns per element, a list half, a DM nothing: on a warm re-plan of
        # the arm the conversions of seven 1,000-vectors were 1 ms, a tenth of the solve
        if self._bounds_dm is None:
            self._bounds_dm = {k: ca.DM(v.tolist()) for k, v in
                               (("lbx", self.lbw), ("ubx", self.ubw), ("lbg", self.lbg), ("ubg", self.ubg))}
        p_dm = ca.DM(pvec.tolist())
        args = dict(p=p_dm, **self._bounds_dm)
        solver, newton_wall = self.nlp_solver, 0.0
        if warm_start is not None and warm_start.w is not None and warm_start.w.shape == (self._nw,):
            cached = getattr(warm_start, "_dm", None)
            if cached and not (cached[3] is warm_start.w and cached[4] is warm_start.lam_x
                               and cached[5] is warm_start.lam_g):
                cached = None  # the plan's arrays were replaced since the solve
            args["x0"] = cached[0] if cached else ca.DM(warm_start.w.tolist())
            if warm_start.lam_x is not None and warm_start.lam_g is not None \
                    and warm_start.lam_g.shape == self.lbg.shape:
                if self.newton is not None:
                    t0 = time.perf_counter()
                    try:
                        res = self.newton.solve(warm_start.w, pvec, warm_start.lam_g, warm_start.lam_x)
                    except RuntimeError:  # an evaluation error (e.g. NaN) is Ipopt's to handle
                        res = None
                    if res is not None:
                        wall = time.perf_counter() - t0
                        sol = {"x": res.x, "lam_x": res.lam_x, "lam_g": res.lam_g}
                        stats = {"success": True, "return_status": "Newton_Converged",
                                 "iter_count": res.iterations}
                        plan = self._plan(sol, stats, pvec, wall, p_dm)
                        plan.meta["method"] = "newton"
                        plan.meta["replan"] = {"method": "newton", "primal_inf": res.primal_inf,
                                               "dual_inf": res.dual_inf,
                                               "active_set_changes": res.active_set_changes}
                        return plan
                    newton_wall = time.perf_counter() - t0
                args["lam_x0"] = cached[1] if cached else ca.DM(warm_start.lam_x.tolist())
                args["lam_g0"] = cached[2] if cached else ca.DM(warm_start.lam_g.tolist())
                solver = self.warm_solver()
        else:
            t0 = time.perf_counter()
            guess = self.initial_guess(pvec)
            newton_wall = time.perf_counter() - t0  # the default guess is part of a cold solve
            if self.ipm is not None:
                plan, newton_wall = self._solve_ipm(guess, p_dm, pvec, newton_wall)  # a failed try counts
                if plan is not None:
                    return plan
            args["x0"] = ca.DM(guess.tolist())
        t0 = time.perf_counter()
        sol = solver(**args)
        wall = time.perf_counter() - t0 + newton_wall  # a failed Newton/IPM try and the guess count
        stats = solver.stats()
        plan = self._plan(sol, stats, pvec, wall, p_dm)
        plan.meta["method"] = "ipopt"
        return plan

    def _solve_ipm(self, guess: np.ndarray, p_dm: ca.DM, pvec: np.ndarray, spent: float = 0.0
                   ) -> tuple[Optional[Plan], float]:
        """Cold solve by the Riccati interior-point method: (plan or None where Ipopt has to take
        over, seconds spent including ``spent`` before)."""
        t0 = time.perf_counter() - spent
        try:
            res = self.ipm.solve(guess, pvec)
        except RuntimeError:  # an evaluation error (e.g. NaN): Ipopt has the means to recover
            res = None
        wall = time.perf_counter() - t0
        if res is None:
            return None, wall
        sol = {"x": res.x, "lam_x": res.lam_x, "lam_g": res.lam_g}
        converged = res.status == "converged"
        stats = {"success": converged, "iter_count": res.iterations,
                 "return_status": "IPM_Converged" if converged else "Maximum_WallTime_Exceeded"}
        plan = self._plan(sol, stats, pvec, wall, p_dm)
        plan.meta["method"] = "riccati_ipm"
        plan.meta["ipm"] = {"primal_inf": res.primal_inf, "dual_inf": res.dual_inf,
                            "compl_inf": res.compl_inf, "regularisations": res.regularisations}
        return plan, wall

    def _plan(self, sol, stats, pvec, wall, p_dm=None) -> Plan:
        pb, n, N = self.problem, self.n, self.problem.N
        dms = all(isinstance(v, ca.DM) for v in sol.values())
        w, lam_x, lam_g = (np.array(v.full() if isinstance(v, ca.DM) else v, float).reshape(-1)
                           for v in (sol["x"], sol["lam_x"], sol["lam_g"]))
        # controls onto their bounds: Ipopt relaxes bounds by 1e-8 (bound_relax_factor), Newton
        # keeps them to 1e-9; a consumer checking u_min <= u <= u_max exactly must not see 1+1e-9
        w[self._nZ:self._nZ + self._nU] = np.clip(w[self._nZ:self._nZ + self._nU],
                                                  self.lbw[self._nZ:self._nZ + self._nU],
                                                  self.ubw[self._nZ:self._nZ + self._nU])
        Z = w[:self._nZ].reshape((self.nz, N + 1), order="F").T.copy()
        Z[0] = pvec[:self.nz]  # z(0) = (m0, vech P0) is an equality constraint; report it exactly
        U = w[self._nZ:self._nZ + self._nU].reshape((self.m, N), order="F").T
        terms = self._terms_fn(sol["x"], p_dm if p_dm is not None else pvec).full().reshape(-1)
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False)) and np.all(np.isfinite(w))
        plan = Plan(
            t=pb.t, u=U, mean=Z[:, :n], cov=unvech(Z[:, n:], n), cost=float(np.sum(terms)),
            cost_terms={k: float(v) for k, v in zip(self.term_names, terms)},
            success=bool(ok), status=status, iterations=int(stats.get("iter_count", -1)),
            solve_time=float(wall), propagation=pb.propagation,
            state_names=tuple(pb.system.state_names), control_names=tuple(pb.system.control_names),
            w=w, lam_x=lam_x, lam_g=lam_g)
        if dms:  # warm starts from this plan reuse the solver's DMs while its arrays are the same
            plan._dm = (sol["x"], sol["lam_x"], sol["lam_g"], plan.w, plan.lam_x, plan.lam_g)
        return plan


def fastest_threads(problem: Problem, kernels: StageKernels, candidates=(1, 2), repeats: int = 15,
                    **options) -> tuple["Solver", dict]:
    """Build the NLP with each thread count and time one iteration's derivative evaluations
    (constraint Jacobian, gradient, Lagrangian Hessian) at the default initial guess, here and now:
    which count is fastest depends on the CPU and on what else runs (one 2-core Xeon was faster
    with 1 thread, an EPYC with 2). Returns (the fastest Solver, {threads: median seconds})."""
    from .fastcall import bind

    timings, solvers = {}, {}
    for c in candidates:
        s = Solver(problem, kernels=kernels, threads=int(c), **options)
        fns = s.functions
        p = s.parameter_vector()
        x = s.initial_guess(p)
        one, lam = np.ones(1), np.full(s.lbg.size, 0.1)
        out = lambda f, i: np.zeros(fns[f].nnz_out(i))  # noqa: E731
        calls = [bind(fns["jac_g"], [x, p], [out("jac_g", 0), out("jac_g", 1)]),
                 bind(fns["grad_f"], [x, p], [out("grad_f", 0), out("grad_f", 1)]),
                 bind(fns["hess_lag"], [x, p, one, lam], [out("hess_lag", 0)])]
        times = []
        for i in range(repeats + 3):  # 3 warm-up rounds
            t0 = time.perf_counter()
            for call in calls:
                call()
            if i >= 3:
                times.append(time.perf_counter() - t0)
        timings[int(c)], solvers[int(c)] = float(np.median(times)), s
    best = min(timings, key=timings.get)
    return solvers[best], timings


def solve(problem: Problem, warm_start: Optional[Plan] = None, **solver_options) -> Plan:
    """Build the NLP of ``problem`` and solve it once (see :class:`Solver` for options)."""
    return Solver(problem, **solver_options).solve(warm_start=warm_start)
