"""The transcribed NLP of a SOOC problem over N intervals, built once and solved by core.methods.

Decision vector ``w = [vec(Z) (nz (N+1)), vec(U) (m N)]`` (collocation appends its interior
points), Z column k = z_k = (m_k, vech P_k). Parameter vector ``p = [z0 (nz), h (1), parameters]``
where h = T / N and the parameters are the problem's then the system's (core.params): every number
a user may change is a run-time value. The structured multiple-shooting NLP (the default) is
assembled around a model's compiled kernels (core.kernels) in milliseconds and never compiles;
collocation and the unstructured NLP build the whole NLP from SX (compiled per N with codegen).
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Mapping, Optional

import casadi as ca
import numpy as np

from .errors import InvalidProblem
from . import validation as V
from .covariance import n_vech, unvech
from .fastcall import bind
from .kernels import StageKernels, build_kernels, interval_rk4, terminal_constraints
from .moments import moment_rhs, pack
from .params import call_with_params, layout, split
from .plan import Plan
from .problem import Problem

TRANSCRIPTIONS = ("multiple_shooting", "collocation")


@dataclass(frozen=True)
class Layout:
    """Sizes of the NLP: N intervals, n states, m controls, nz = n + n(n+1)/2 moment entries,
    nw decision variables (nZ = nz (N+1) node values, then nU = m N controls), ng constraints."""

    N: int
    n: int
    m: int
    nz: int
    nZ: int
    nU: int
    nw: int
    ng: int


class NLP:
    """The NLP of ``problem`` (see the module docstring), its bounds and layout.

    transcription: ``multiple_shooting`` (RK4 with ``substeps`` per interval) or ``collocation``
    (Legendre, ``degree``). structured: (multiple shooting) exact Jacobian and Hessian from the
    per-interval derivatives (core.structured), assembled around ``kernels`` (built now when not
    given, compiled with ``codegen``). threads: the per-interval derivatives on this many threads.
    expand / codegen (collocation, unstructured): evaluate the NLP as SX / compile it whole.
    """

    def __init__(self, problem: Problem, transcription: str = "multiple_shooting", substeps: int = 1,
                 degree: int = 3, structured: bool = True, threads: int = 1, codegen: bool = False,
                 expand: bool = True, kernels: Optional[StageKernels] = None) -> None:
        if transcription not in TRANSCRIPTIONS:
            raise InvalidProblem(f"transcription must be one of {TRANSCRIPTIONS}, got {transcription!r}")
        if transcription != "multiple_shooting" and problem.covariance_step != "rk4":
            raise InvalidProblem(f"covariance_step {problem.covariance_step!r} needs the "
                                 f"multiple_shooting transcription, not {transcription!r}")
        self.problem = problem
        self.transcription = transcription
        self.substeps = V.positive_int(substeps, "substeps")
        self.degree = V.positive_int(degree, "degree")
        s = problem.system
        self.n, self.m = s.n, s.m
        self.nz = s.n + n_vech(s.n)
        self.param_layout = layout(problem.all_parameters)
        self.np_user = sum(sz for _, sz in self.param_layout.values())
        self._n_problem_params = sum(v.size for v in problem.parameters.values())
        self.kernels = kernels
        self._terms_lock, self._terms_call = threading.Lock(), None  # (_terms)
        if kernels is not None:
            if transcription != "multiple_shooting" or not structured:
                raise InvalidProblem("kernels serve the structured multiple-shooting transcription only")
            why = kernels.serves(problem, self.substeps)
            if why:
                raise InvalidProblem(why)
        self.rhs = moment_rhs(s, problem.propagation)
        self._running = problem.cost_terms("running")
        self._terminal = problem.cost_terms("terminal")
        self.codegen = bool(codegen)
        self.structured = bool(structured)
        self.threads = V.positive_int(threads, "threads")
        self.compile_time, self.compiled_now = 0.0, False  # by this build (its kernels or NLP)
        self._riccati = None
        self._stagewise = None
        self.ipms: dict = {}  # core.methods: the Riccati IPM of each option set
        self._refined = None
        t0 = time.perf_counter()
        self._build(expand)
        self.build_time = time.perf_counter() - t0
        self.layout = Layout(N=problem.N, n=self.n, m=self.m, nz=self.nz, nZ=self._nZ, nU=self._nU,
                             nw=self._nw, ng=int(self.lbg.size))

    def parameter_values(self, pvec: np.ndarray) -> dict:
        """{name: values} of the parameters in a parameter vector (the inverse of
        parameter_vector's parameter part)."""
        return split(np.asarray(pvec, float)[self.nz + 1:], self.param_layout)

    def grid_error(self, plan: Plan, pvec: np.ndarray, refine: int = 8) -> dict:
        """A discretisation-error estimate of a plan of this NLP: its piecewise-constant controls
        re-integrated with ``refine`` RK4 steps per interval (the plan's grid has ``substeps``),
        and how far that moves the cost and the final mean and covariance. The plan's own numbers
        carry about that error from integrating on its grid (the optimum's error from the control
        grid is not in it). Keys: cost_refined, cost_abs, cost_rel, final_cov_rel (Frobenius),
        final_mean_abs (max), refine."""
        refine = V.positive_int(refine, "refine")
        if self._refined is None or self._refined[0] != refine:
            F = interval_rk4(self.problem, refine * self.substeps).mapaccum(self.problem.N)
            zN, p = ca.SX.sym("zN", self.nz), ca.SX.sym("p", self.np_user)
            pd = split(p, self.param_layout)
            terms = [ca.SX(t) for t in self._terminal_costs(zN, pd)]
            T = ca.Function("terminal_terms", [zN, p], [ca.vertcat(*terms) if terms else ca.SX(0, 1)])
            self._refined = (refine, F, T)
        _, F, Tf = self._refined
        N, nz, n = self.problem.N, self.nz, self.n
        h, pu = float(pvec[nz]), pvec[nz + 1:]
        tk = h * np.arange(N, dtype=float)
        Zs, Ls = F(pvec[:nz], plan.u.T, tk[None, :], h, np.tile(pu[:, None], (1, N)))
        Zs, Ls = np.asarray(Zs), np.asarray(Ls)
        zN = Zs[:, -1]
        cost = float(np.sum(Ls)) + float(np.sum(np.asarray(Tf(zN, pu))))
        P_ref, P = unvech(zN[n:], n), plan.cov[-1]
        return {"refine": refine, "cost_refined": cost, "cost_abs": abs(cost - plan.cost),
                "cost_rel": abs(cost - plan.cost) / max(abs(cost), 1e-300),
                "final_cov_rel": float(np.linalg.norm(P_ref - P) / max(np.linalg.norm(P_ref), 1e-300)),
                "final_mean_abs": float(np.max(np.abs(zN[:n] - plan.mean[-1])))}

    def riccati_functions(self) -> dict:
        """The Newton step (core.riccati) and the KKT residual of this NLP, assembled once on first
        use (ValueError naming why where the NLP does not have the structure they need)."""
        if self.riccati_refusal:
            raise InvalidProblem(f"the Riccati recursion cannot solve this NLP: {self.riccati_refusal}")
        if self._riccati is None:
            from .riccati import residual_function, step_function

            ng = self.lbg.size
            self._riccati = {"step": step_function(self._structured, ng),
                             "residual": residual_function(self._structured, ng)}
            if self._stagewise is not None:
                self._stagewise.serve("step", self._riccati["step"])
        return self._riccati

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
        pd = split(p, self.param_layout)
        terms = [ca.SX(call_with_params(fn, (m, P, u, t), pd)) for fn in self._running.values()]
        return ca.Function("L", [z, u, t, p], [ca.vertcat(*terms) if terms else ca.SX(0, 1)])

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
    def _build(self, expand: bool) -> None:
        self.functions: dict = {}
        pb, n, nz, N, m = self.problem, self.n, self.nz, self.problem.N, self.m
        npar = nz + 1 + self.np_user
        P_ = ca.MX.sym("p", npar)  # (z0, h, parameters): every number a user may change
        z0, hsym, pu = P_[:nz], P_[nz], P_[nz + 1:]
        pd = split(pu, self.param_layout)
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
        F1 = self.kernels["stage"] if structured else interval_rk4(pb, self.substeps)  # (z, u, t, h, p) -> (z_next, l, ...)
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
            Fc = self._interval_collocation(self._running_fn()).map(N)
            Zc = ca.MX.sym("Zc", nz, self.degree * N)
            blocks.append(ca.vec(Zc))
            defects, Znext, l = Fc(Z[:, :-1], Zc, U, tk, hsym, pu)
            add(defects, 0.0, 0.0, "collocation")
        add(Z[:, 1:] - Znext, 0.0, 0.0, "continuity")
        for expr, lb, ub, name in terminal_constraints(pb, Z[:, -1], pd):
            add(expr, lb, ub, name)
        self.riccati_refusal = "it is not the structured multiple-shooting NLP"
        path = []
        for c in pb.path_constraints:
            zs, us, ts = ca.MX.sym("z", nz), ca.MX.sym("u", m), ca.MX.sym("t")
            ps = ca.MX.sym("p", self.np_user)
            hc = ca.vec(call_with_params(c.fn, (zs[:n], us, ts), split(ps, self.param_layout)))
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
        for bound, out in ((pb.mean_lb, lbw), (pb.mean_ub, ubw)):  # m(t_k), k = 1..N (Z column-major)
            if bound is not None:
                out[:self._nZ].reshape(N + 1, nz)[1:, :n] = bound
        self.lbw, self.ubw = lbw, ubw
        # whether any mean state is bounded: the Riccati IPM keeps such bounds, Newton re-planning not
        self.bounds_states = bool(np.any(np.isfinite(lbw[:self._nZ])) or np.any(np.isfinite(ubw[:self._nZ])))
        common = {"print_time": False, "error_on_fail": False}
        self.term_names = list(self._running) + list(self._terminal)
        if structured:
            self.riccati_refusal = None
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
                make = lambda o, extra=None: ca.nlpsol("sooc", "ipopt", source,  # noqa: E731
                                                       {**common, **(extra or {}), "ipopt": o})
            else:
                make = lambda o, extra=None: ca.nlpsol("sooc", "ipopt", nlp, {  # noqa: E731
                    **common, **(extra or {}), "expand": expand, "ipopt": o})
        # (Ipopt options, nlpsol options such as iteration_callback) -> an nlpsol instance of this NLP
        self.make_ipopt = make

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
        # Riccati steps need: no path constraints, equality g (bounds on controls and mean states)
        if pb.path_constraints:
            self.riccati_refusal = "it has path constraints"
        elif not np.all(self.lbg == self.ubg):
            self.riccati_refusal = "it has inequality terminal constraints"
        else:
            self.riccati_refusal = None
        self._structured = st
        self.functions = dict(fns)  # nlp, grad_f, jac_g, hess_lag (+ riccati_functions())
        self._stagewise = None
        if self.riccati_refusal is None and self.kernels.compiled:
            from .stagewise import register  # compiled loops for the IPM and Newton (core.fastcall.bind)

            self._stagewise = register(st, {**self.functions, "terms": self._terms_fn}, self.lbg.size,
                                       self.threads)
        nlp = fns.pop("nlp")
        # lam_p would need derivatives of the nlp itself; parameter multipliers are unused
        extra = {"calc_lam_p": False, "no_nlp_grad": True}
        return lambda o, more=None: ca.nlpsol("sooc", "ipopt", nlp, {**common, **fns, **extra, **(more or {}),
                                                                     "ipopt": o})

    # ---------------------------------------------------------------- values
    def parameter_vector(self, m0=None, P0=None, params: Optional[Mapping] = None) -> np.ndarray:
        pb = self.problem
        m0 = pb.m0 if m0 is None else V.as_vector(m0, self.n, "m0")
        P0 = pb.P0 if P0 is None else V.as_covariance(P0, self.n, "P0")
        values = dict(pb.all_parameters)
        for name, value in dict(params or {}).items():
            if name not in self.param_layout:
                raise InvalidProblem(f"unknown parameter {name!r}; declared: {sorted(self.param_layout)}")
            arr = np.atleast_1d(np.asarray(value, float)).reshape(-1)
            if arr.size != self.param_layout[name][1] or not np.all(np.isfinite(arr)):
                raise InvalidProblem(f"parameter {name!r} must be {self.param_layout[name][1]} finite numbers")
            values[name] = arr
        user = [values[k] for k in self.param_layout]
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

    def _terms(self, w: np.ndarray, pvec: np.ndarray) -> np.ndarray:
        """Each cost term's value at w (core.fastcall.bind on buffers bound once: compiled loops
        where the kernels are, CasADi's evaluation without DM conversions elsewhere)."""
        with self._terms_lock:
            if self._terms_call is None:
                fn = self._terms_fn
                ins = [np.zeros(fn.nnz_in(0)), np.zeros(fn.nnz_in(1))]
                out = np.zeros(fn.nnz_out(0))
                self._terms_call = (bind(fn, ins, [out]), ins, out)
            call, (x, p), out = self._terms_call
            x[:] = w
            p[:] = pvec
            call()
            return out.copy()

    def plan(self, sol, stats, pvec, wall, method: str) -> Plan:
        """The Plan of a solution (x, lam_x, lam_g as DM or numpy) and its solver statistics: the one
        place a Plan is made."""
        pb, n, N = self.problem, self.n, self.problem.N
        dms = all(isinstance(v, ca.DM) for v in sol.values())
        w, lam_x, lam_g = (np.array(v.full() if isinstance(v, ca.DM) else v, float).reshape(-1)
                           for v in (sol["x"], sol["lam_x"], sol["lam_g"]))
        terms = self._terms(w, pvec)  # at the solution as returned (before the clipping below)
        # controls onto their bounds: Ipopt relaxes bounds by 1e-8 (bound_relax_factor), Newton
        # keeps them to 1e-9; a consumer checking u_min <= u <= u_max exactly must not see 1+1e-9
        w[self._nZ:self._nZ + self._nU] = np.clip(w[self._nZ:self._nZ + self._nU],
                                                  self.lbw[self._nZ:self._nZ + self._nU],
                                                  self.ubw[self._nZ:self._nZ + self._nU])
        Z = w[:self._nZ].reshape((self.nz, N + 1), order="F").T.copy()
        Z[0] = pvec[:self.nz]  # z(0) = (m0, vech P0) is an equality constraint; report it exactly
        U = w[self._nZ:self._nZ + self._nU].reshape((self.m, N), order="F").T
        status = str(stats.get("return_status", "unknown"))
        ok = bool(stats.get("success", False)) and np.all(np.isfinite(w))
        plan = Plan(
            t=pb.t, u=U, mean=Z[:, :n], cov=unvech(Z[:, n:], n), cost=float(np.sum(terms)),
            cost_terms={k: float(v) for k, v in zip(self.term_names, terms)},
            success=bool(ok), status=status, iterations=int(stats.get("iter_count", -1)),
            solve_time=float(wall), propagation=pb.propagation,
            state_names=tuple(pb.system.state_names), control_names=tuple(pb.system.control_names),
            w=w, lam_x=lam_x, lam_g=lam_g)
        plan.meta["method"] = method
        if dms:  # warm starts from this plan reuse the solver's DMs while its arrays are the same
            plan._dm = (sol["x"], sol["lam_x"], sol["lam_g"], plan.w, plan.lam_x, plan.lam_g)
        return plan


