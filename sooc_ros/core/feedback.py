"""Feedback around a SOOC plan: time-varying LQG gains K_k and the covariance they predict.

The plan's open-loop controls ū and mean m̄ are the nominal trajectory. Each interval k is
linearised along it: the mean's RK4 step from m̄_k under ū_k gives Φ_k = ∂m_{k+1}/∂m_k and
Γ_k = ∂m_{k+1}/∂u_k, and the noise the interval adds, W_k = ∫ Φ(t_{k+1}, s) G Gᵀ Φ(t_{k+1}, s)ᵀ ds
(core.integrate.rk4_congruent, with the first-order Taylor terms f, ∂f/∂x, G Gᵀ at the mean).
A deviation δx_k = x(t_k) − m̄_k fed back as u = ū_k + K_k δx_k, held over the interval (the
sample-and-hold a controller applies), evolves as δx_{k+1} = (Φ_k + Γ_k K_k) δx_k + w_k,
w_k ~ N(0, W_k), so the closed loop's covariance is

    P_{k+1} = (Φ_k + Γ_k K_k) P_k (Φ_k + Γ_k K_k)ᵀ + W_k,   P_0 = the plan's,

and K = 0 gives back the open-loop prediction (to the integrators' accuracy).

The weights are the task's own cost. The expected cost of a Gaussian state is a function of
(m, P, u): its coefficient of P is the state weight (E[xᵀQx] = mᵀQm + tr(QP): a cost's
∂/∂P is the quadratic weight of a deviation), its curvature in u the control weight and its
mixed (m, u) curvature the cross weight, each at the plan's (m̄_k, P̄_k, ū_k); the running cost
is integrated over the interval (times h), the terminal cost's ∂/∂P weights δx_N. The gains
minimise E[Σ_k h(δx_kᵀ Q_k δx_k + ½ δu_kᵀ R_k δu_k + δx_kᵀ S_k δu_k) + δx_Nᵀ Q_N δx_N] on the
linearisation (discrete-time Riccati recursion), with each stage's joint weight made positive
semidefinite (negative eigenvalues set to zero: see _psd). A control whose planned value lies on one of its
bounds gets no feedback on that interval (its row of K_k is zero): the bound is active, and a
feedback law may only move it inwards; the simulator clips what it applies to the bounds.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Optional

import casadi as ca
import numpy as np

from .errors import CompileError, InvalidProblem
from .integrate import rk4_congruent
from .params import call_with_params, layout, split
from .plan import Plan
from .problem import Problem

__all__ = ["FeedbackDesigner", "FeedbackLaw", "closed_loop_covariance", "riccati_gains"]

SUBSTEPS = 2  # RK4 steps per interval of the linearisation (the plan's own may be 1; test_feedback holds
# the closed-loop covariance against 8 substeps')
BOUND_TOL = 1e-6  # a planned control within this (relative to its range, or absolute) of a bound: on it


@dataclass
class FeedbackLaw:
    """u_k = clip(ū_k + K_k (x(t_k) − m̄_k), u_min, u_max), held on [t_k, t_k+1).

    gains (N, m, n); mean (N+1, n) and u (N, m): the plan's; cov (N+1, n, n): the closed loop's
    predicted covariance at the nodes; open_loop_cov (N+1, n, n): the same recursion with K = 0
    (the linearisation's own open-loop prediction, beside the plan's)."""

    gains: np.ndarray
    mean: np.ndarray
    u: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    cov: np.ndarray
    open_loop_cov: np.ndarray

    def clip_risk(self) -> float:
        """The fraction of the fed-back controls (u_k,i with a non-zero gain row) whose predicted
        closed-loop band u_k,i ± 2 std (std² = diag(K_k P_k K_kᵀ)) crosses a bound: where the law is
        clipped that often the closed loop is no longer the linear one its covariance predicts
        (the arm's activations near 0 and 1: feedback clipped on half the intervals does worse
        than the open loop)."""
        var = np.einsum("kin,knm,kim->ki", self.gains, self.cov[:-1], self.gains)
        sd = np.sqrt(np.clip(var, 0.0, None))
        fed = np.abs(self.gains).sum(axis=2) > 0
        if not fed.any():
            return 0.0
        crosses = (self.u - 2 * sd < self.u_min) | (self.u + 2 * sd > self.u_max)
        return float(np.mean(crosses[fed]))

    def controls(self, k: int, X: np.ndarray) -> np.ndarray:
        """The controls (S, m) of states X (S, n) at node k."""
        U = self.u[k] + (np.asarray(X, float) - self.mean[k]) @ self.gains[k].T
        return np.clip(U, self.u_min, self.u_max)


class _Mapped:
    """A mapped function called on numpy arrays with the map's axis first: each input (N, a) (an
    interval's vector, or its a x b matrix column-major), each output (N, rows, cols); compiled C
    on fixed buffers (core.fastcall) where asked, else CasADi's virtual machine."""

    def __init__(self, fn: ca.Function, compiled: bool) -> None:
        self.fn = fn
        self._call = None
        self.shapes = [fn.sparsity_out(i).shape for i in range(fn.n_out())]
        self.N = fn.size2_in(0)  # the map's count (input 0 is a vector per interval)
        self._outs = [(r, c // self.N) for r, c in self.shapes]
        if compiled:
            try:
                from .fastcall import CompiledFunction

                self._ins = [np.zeros((self.N, fn.size1_in(i))) for i in range(fn.n_in())]
                self._res = [np.zeros((self.N, c, r)) for r, c in self._outs]
                self._call = CompiledFunction(fn).bind(self._ins, self._res)
            except (CompileError, OSError):  # no working compiler: the virtual machine
                self._call = None

    def __call__(self, *inputs):
        if self._call is not None:
            for buf, a in zip(self._ins, inputs):
                buf[:] = a
            self._call()
            return [r.transpose(0, 2, 1).copy() for r in self._res]
        res = self.fn(*[np.asarray(a, float).T for a in inputs])
        res = res if isinstance(res, (list, tuple)) else [res]
        return [np.asarray(v).reshape(r, self.N, c).transpose(1, 0, 2) for v, (r, c) in zip(res, self._outs)]


def _interval_function(problem: Problem, substeps: int = 2) -> ca.Function:
    """(m, u, t, h, p_system) -> (m_next, Φ, Γ, W): the mean's RK4 step and its linearisation."""
    s = problem.system
    n, m = s.n, s.m
    x, u, t, h = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("t"), ca.SX.sym("h")
    ps = ca.SX.sym("p", int(s.default_parameter_vector().size))
    xs, us, ts = ca.SX.sym("xs", n), ca.SX.sym("us", m), ca.SX.sym("ts")
    f = s.f_p(xs, us, ts, ps)
    G = s.G_p(xs, us, ts, ps)
    terms = ca.Function("terms", [xs, us, ts, ps], [f, s.jacobian_x()(xs, us, ts, ps), G @ G.T])
    mn, Pn, _ = rk4_congruent(lambda mm, PP, tt: terms(mm, u, tt, ps), None, x, ca.SX.zeros(n, n),
                              t, h, substeps)
    Phi = ca.jacobian(mn, x)
    Gam = ca.jacobian(mn, u)
    return ca.Function("feedback_interval", [x, u, t, h, ps], [ca.densify(e) for e in (mn, Phi, Gam, Pn)])


def _weight_functions(problem: Problem):
    """(running (m, P, u, t, p) -> (Q, R, S), terminal (m, P, p) -> Q_N): the cost's weights."""
    s = problem.system
    n, m = s.n, s.m
    mm, P, u, t = ca.SX.sym("m", n), ca.SX.sym("P", n, n), ca.SX.sym("u", m), ca.SX.sym("t")
    lay = layout(problem.all_parameters)
    p = ca.SX.sym("p", sum(sz for _, sz in lay.values()))
    pd = split(p, lay)
    L = ca.SX(0)
    for fn in problem.cost_terms("running").values():
        L = L + ca.SX(call_with_params(fn, (mm, P, u, t), pd))
    Phi_T = ca.SX(0)
    for fn in problem.cost_terms("terminal").values():
        Phi_T = Phi_T + ca.SX(call_with_params(fn, (mm, P), pd))

    def dP(expr):  # ∂expr/∂P as a symmetric n x n matrix (P's entries are independent symbols)
        g = ca.reshape(ca.jacobian(expr, ca.vec(P)), n, n)
        return (g + g.T) / 2

    gu = ca.gradient(L, u)
    running = ca.Function("weights", [mm, ca.vec(P), u, t, p],
                          [ca.densify(e) for e in (dP(L), ca.jacobian(gu, u), ca.jacobian(gu, mm).T)])
    terminal = ca.Function("terminal_weight", [mm, ca.vec(P), p], [ca.densify(dP(Phi_T))])
    return running, terminal


def _parameter_vectors(problem: Problem, params: Optional[Mapping]) -> tuple[np.ndarray, np.ndarray]:
    """(all parameters in layout order, the system's) with params' values over the defaults."""
    values = dict(problem.all_parameters)
    for name, value in dict(params or {}).items():
        if name not in values:
            raise InvalidProblem(f"unknown parameter {name!r}; declared: {sorted(values)}")
        values[name] = np.atleast_1d(np.asarray(value, float)).reshape(-1)
    lay = layout(problem.all_parameters)
    full = np.concatenate([np.asarray(values[k], float).reshape(-1) for k in lay]) if lay else np.zeros(0)
    sl = problem.system.parameter_layout
    sysv = np.concatenate([np.asarray(values[k], float).reshape(-1) for k in sl]) if sl else np.zeros(0)
    return full, sysv


def closed_loop_covariance(Phi, Gam, W, gains, P0) -> np.ndarray:
    """P_k (N+1, n, n) of δx_{k+1} = (Φ_k + Γ_k K_k) δx_k + w_k from P_0."""
    N, n = Phi.shape[0], Phi.shape[1]
    P = np.empty((N + 1, n, n))
    P[0] = P0
    for k in range(N):
        Acl = Phi[k] + Gam[k] @ gains[k]
        Pk = Acl @ P[k] @ Acl.T + W[k]
        P[k + 1] = 0.5 * (Pk + Pk.T)
    return P


_PSD_DRIVER: list = []  # psd.c's sooc_psd_project, compiled on first use (or the CompileError)


def _psd_driver():
    """psd.c's sooc_psd_project (compiled once per machine, cached on disk), or None without a
    compiler."""
    if not _PSD_DRIVER:
        import ctypes
        from pathlib import Path

        from .codegen import compile_c

        try:
            lib, _, _ = compile_c(Path(__file__).with_name("psd.c"), ("-O3", "-march=native", "-fPIC", "-shared"), tag="sooc_psd")
            f = ctypes.CDLL(str(lib)).sooc_psd_project
            f.restype = ctypes.c_longlong
            f.argtypes = [ctypes.c_longlong, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p]
            _PSD_DRIVER.append(f)
        except (CompileError, OSError):
            _PSD_DRIVER.append(None)
    return _PSD_DRIVER[0]


def psd_project(J: np.ndarray, compiled: bool = True) -> np.ndarray:
    """The nearest positive semidefinite matrices (Frobenius) of the symmetric parts of J (K, d, d):
    negative eigenvalues set to zero. compiled: by psd.c's Jacobi rotations where a compiler is
    there, else numpy's eigh (the same matrices to rounding)."""
    J = np.array(J, float, order="C")
    f = _psd_driver() if compiled else None
    if f is not None and J.size:
        K, d = J.shape[0], J.shape[1]
        out, work = J.copy(), np.empty(d * d + 2 * d)  # psd.c's work: d^2 + 2 d doubles
        if f(K, d, out.ctypes.data, work.ctypes.data) >= 0:
            return out
        # no convergence (not seen): numpy below, on the matrices as given
    J = 0.5 * (J + J.transpose(0, 2, 1))
    w, U = np.linalg.eigh(J)
    return (U * np.clip(w, 0.0, None)[:, None, :]) @ U.transpose(0, 2, 1)


def _psd(Q, R, S, compiled: bool = True):
    """Each stage's joint weight [[Q, S], [Sᵀ, R]] with its negative eigenvalues set to zero:
    a cost curved downwards in some direction (the arm's hand-acceleration term is not convex in
    the activations) would make the gains exploit it; iLQR regularises its weights the same way."""
    n = Q.shape[1]
    J = np.concatenate([np.concatenate([Q, S], axis=2), np.concatenate([S.transpose(0, 2, 1), R], axis=2)], axis=1)
    J = psd_project(J, compiled)
    return J[:, :n, :n], J[:, n:, n:], J[:, :n, n:]


def riccati_gains(Phi, Gam, Q, R, S, V_N, free=None) -> np.ndarray:
    """K (N, m, n) minimising Σ_k (δx_kᵀ Q_k δx_k + δu_kᵀ R_k δu_k + 2 δx_kᵀ S_k δu_k) + δx_Nᵀ V_N δx_N
    subject to δx_{k+1} = Φ_k δx_k + Γ_k δu_k, with δu_k = K_k δx_k (the discrete-time Riccati
    recursion); free (N, m) bool: the controls fed back on each interval (the others' rows of K
    are zero)."""
    N, n, m = Gam.shape[0], Gam.shape[1], Gam.shape[2]
    free = np.ones((N, m), bool) if free is None else np.asarray(free, bool)
    K = np.zeros((N, m, n))
    V = np.asarray(V_N, float)
    solve, eye = np.linalg.solve, np.eye(m)
    for k in range(N - 1, -1, -1):
        V = 0.5 * (V + V.T)
        VPhi = V @ Phi[k]
        Vk = Q[k] + Phi[k].T @ VPhi
        f = free[k]
        nf = int(f.sum())
        if nf:
            G = Gam[k] if nf == m else Gam[k][:, f]
            Huu = (R[k] if nf == m else R[k][np.ix_(f, f)]) + G.T @ V @ G
            # Huu is positive semidefinite (the weights are, and so V); a relative 1e-9 makes it
            # definite where a control is weighed by neither the cost nor the plan
            Huu = 0.5 * (Huu + Huu.T) + (1e-9 * max(np.trace(Huu) / nf, 0.0) + 1e-300) * eye[:nf, :nf]
            Hux = (S[k] if nf == m else S[k][:, f]).T + G.T @ VPhi
            Kf = -solve(Huu, Hux)
            if not np.all(np.isfinite(Kf)):
                raise InvalidProblem(f"feedback gains: not finite on interval {k}")
            if nf == m:
                K[k] = Kf
            else:
                K[k][f] = Kf
            Vk = Vk + Hux.T @ Kf
        V = Vk
    return K


def _recursions(n: int, m: int, N: int) -> ca.Function:
    """(V_N, Φ, Γ, Q, R, S, mask, W, P_0) -> (K, P, P_open): riccati_gains (the mask: 1 where a
    control is fed back) and closed_loop_covariance with and without K, as one function of
    horzcat'ed stage blocks (stage 0 first) for compiled C: the same arithmetic, without numpy's
    per-call overhead of the N-step loops."""
    V, Phi, Gam, Q = ca.MX.sym("V", n, n), ca.MX.sym("Phi", n, n), ca.MX.sym("Gam", n, m), ca.MX.sym("Q", n, n)
    R, S, mask = ca.MX.sym("R", m, m), ca.MX.sym("S", n, m), ca.MX.sym("mask", m)
    D = ca.diag(mask)
    Huu = R + ca.mtimes([Gam.T, V, Gam])
    Huu = (Huu + Huu.T) / 2
    DH = ca.mtimes([D, Huu, D])
    nf = ca.fmax(ca.sum1(mask), 1)
    reg = 1e-9 * ca.fmax(ca.trace(DH) / nf, 0) + 1e-300
    H = DH + reg * D + (ca.DM.eye(m) - D)  # a held control: an identity row, a zero right-hand side
    VPhi = ca.mtimes(V, Phi)
    Hux = ca.mtimes(D, S.T + ca.mtimes(Gam.T, VPhi))
    K = -ca.solve(H, Hux, "qr")  # (casadi's sparse QR: a generated, pivoted factorisation)
    Vp = Q + ca.mtimes(Phi.T, VPhi) + ca.mtimes(Hux.T, K)
    back = ca.Function("riccati_stage", [V, Phi, Gam, Q, R, S, mask], [(Vp + Vp.T) / 2, K])
    P, Kk, W = ca.MX.sym("P", n, n), ca.MX.sym("K", m, n), ca.MX.sym("W", n, n)
    Acl = Phi + ca.mtimes(Gam, Kk)
    Pn = ca.mtimes([Acl, P, Acl.T]) + W
    fwd = ca.Function("covariance_stage", [P, Phi, Gam, Kk, W], [(Pn + Pn.T) / 2])
    # the backward pass runs stage N-1 first: its stage inputs in reverse, then K reversed back
    VN, P0 = ca.MX.sym("V_N", n, n), ca.MX.sym("P_0", n, n)
    blocks = {name: ca.MX.sym(name, r, c * N) for name, (r, c) in
              {"Phi": (n, n), "Gam": (n, m), "Q": (n, n), "R": (m, m), "S": (n, m), "mask": (m, 1), "W": (n, n)}.items()}

    def reverse(X, c):
        return ca.horzcat(*[X[:, k * c:(k + 1) * c] for k in range(N - 1, -1, -1)])

    acc = back.mapaccum("riccati", N, [0], [0])
    _, Krev = acc(VN, reverse(blocks["Phi"], n), reverse(blocks["Gam"], m), reverse(blocks["Q"], n),
                  reverse(blocks["R"], m), reverse(blocks["S"], m), reverse(blocks["mask"], 1))
    Kall = reverse(Krev, n)
    cov = fwd.mapaccum("covariance", N, [0], [0])
    Pall = ca.horzcat(P0, cov(P0, blocks["Phi"], blocks["Gam"], Kall, blocks["W"]))
    Popen = ca.horzcat(P0, cov(P0, blocks["Phi"], blocks["Gam"], ca.MX.zeros(m, n * N), blocks["W"]))
    ins = [VN, *blocks.values(), P0]
    return ca.Function(f"feedback_recursions_n{n}_m{m}_N{N}", ins, [Kall, Pall, Popen])


class _Recursions:
    """_recursions compiled (core.fastcall, cached on disk) on numpy buffers: arrays with the
    stage first, each stage's matrix as numpy holds it."""

    def __init__(self, n: int, m: int, N: int) -> None:
        from .fastcall import CompiledFunction

        self.n, self.m, self.N = n, m, N
        fn = _recursions(n, m, N)
        # column-major (r, c*N) blocks = C-order (N, c, r): stage k's matrix transposed
        self._ins = [np.zeros((n, n)), np.zeros((N, n, n)), np.zeros((N, m, n)), np.zeros((N, n, n)),
                     np.zeros((N, m, m)), np.zeros((N, m, n)), np.zeros((N, m)), np.zeros((N, n, n)),
                     np.zeros((n, n))]
        self._res = [np.zeros((N, n, m)), np.zeros((N + 1, n, n)), np.zeros((N + 1, n, n))]
        self._call = CompiledFunction(fn).bind(self._ins, self._res)

    def __call__(self, Phi, Gam, Q, R, S, V_N, free, W, P0):
        T = lambda a: np.asarray(a, float).transpose(0, 2, 1)  # noqa: E731
        for buf, a in zip(self._ins, (np.asarray(V_N, float).T, T(Phi), T(Gam), T(Q), T(R), T(S),
                                      np.asarray(free, float), T(W), np.asarray(P0, float).T)):
            buf[:] = a
        self._call()
        return self._res[0].transpose(0, 2, 1).copy(), T(self._res[1]).copy(), T(self._res[2]).copy()


class FeedbackDesigner:
    """The feedback law of any plan of one problem: its linearisation and weight functions are
    built once (``law`` then costs a mapped evaluation and an N-step recursion)."""

    def __init__(self, problem: Problem, compiled: Optional[bool] = None, substeps: int = SUBSTEPS) -> None:
        """compiled: evaluate the linearisation as compiled C (None: where a compiler is there and
        SOOC_NO_CODEGEN is unset; cached on disk by content), else by CasADi's virtual machine.
        substeps: RK4 steps per interval of the linearisation."""
        import os

        from .codegen import compiler

        self.problem = problem
        self.compiled = (compiler() is not None and os.environ.get("SOOC_NO_CODEGEN", "") == ""
                         if compiled is None else bool(compiled))
        s = problem.system
        self.n, self.m = s.n, s.m
        if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
            raise InvalidProblem(f"substeps must be an integer >= 1, got {substeps!r}")
        self._interval = _interval_function(problem, substeps)
        self._running, self._terminal = _weight_functions(problem)
        self._maps: dict = {}
        m = self.m
        self.u_min = np.array(np.broadcast_to(np.asarray(problem.u_min, float), (m,)))
        self.u_max = np.array(np.broadcast_to(np.asarray(problem.u_max, float), (m,)))
        span = np.where(np.isfinite(self.u_max - self.u_min), self.u_max - self.u_min, 1.0)
        self._tol = BOUND_TOL * np.maximum(span, 1.0)

    def _mapped(self, N: int):
        """(interval, weights) over N intervals and the terminal weight: each a call(inputs) ->
        outputs on arrays whose first axis is the interval (per interval: inputs as vectors,
        outputs as matrices)."""
        if N not in self._maps:
            self._maps[N] = (_Mapped(self._interval.map(N), self.compiled),
                             _Mapped(self._running.map(N), self.compiled),
                             _Mapped(self._terminal.map(1), self.compiled))
        return self._maps[N]

    def _compiled_recursions(self, N: int):
        """The gains' and covariances' recursions over N stages as compiled C, or None (numpy)."""
        if not self.compiled:
            return None
        key = ("recursions", N)
        if key not in self._maps:
            try:
                self._maps[key] = _Recursions(self.n, self.m, N)
            except (CompileError, OSError):
                self._maps[key] = None
        return self._maps[key]

    def linearise(self, plan: Plan, params: Optional[Mapping] = None):
        """(Φ (N, n, n), Γ (N, n, m), W (N, n, n)) along the plan (see the module docstring)."""
        return self._linearise(plan, _parameter_vectors(self.problem, params)[1])

    def _linearise(self, plan: Plan, sysv: np.ndarray):
        N = plan.N
        F, _, _ = self._mapped(N)
        t = np.asarray(plan.t, float)
        _, Phi, Gam, W = F(plan.mean[:-1], plan.u, t[:-1, None], np.diff(t)[:, None], np.tile(sysv, (N, 1)))
        return Phi, Gam, 0.5 * (W + W.transpose(0, 2, 1))

    def law(self, plan: Plan, params: Optional[Mapping] = None) -> FeedbackLaw:
        """The feedback law around ``plan`` (a plan of this problem, whose cost gives the weights)."""
        n, m, N = self.n, self.m, plan.N
        if plan.u.shape != (N, m) or plan.mean.shape != (N + 1, n) or plan.cov.shape != (N + 1, n, n):
            raise InvalidProblem(f"plan shapes do not fit the problem (n = {n}, m = {m})")
        full, sysv = _parameter_vectors(self.problem, params)
        Phi, Gam, W = self._linearise(plan, sysv)
        _, running, terminal = self._mapped(N)
        t = np.asarray(plan.t, float)
        h = np.diff(t)
        Wr, Rr, Sr = running(plan.mean[:-1], plan.cov[:-1].transpose(0, 2, 1).reshape(N, n * n), plan.u,
                             t[:-1, None], np.tile(full, (N, 1)))
        Q = Wr * h[:, None, None] * 2.0
        R = Rr * h[:, None, None]
        S = Sr * h[:, None, None]
        # the terminal weight as one more stage, [[2 dPhi_T/dP, 0], [0, 0]] (its projection is the
        # block's: the zero block stays zero)
        (VT,) = terminal(plan.mean[-1:], plan.cov[-1].T.reshape(1, -1), full[None])
        zm = np.zeros((1, m, m))
        Q, R, S = _psd(np.concatenate([Q, 2.0 * VT]), np.concatenate([R, zm]),
                       np.concatenate([S, np.zeros((1, n, m))]), self.compiled)
        V, Q, R, S = Q[N], Q[:N], R[:N], S[:N]
        free = (plan.u > self.u_min + self._tol) & (plan.u < self.u_max - self._tol)
        rec = self._compiled_recursions(N)
        if rec is not None:
            K, P, P_open = rec(Phi, Gam, Q, R, S, V, free, W, plan.cov[0])
            if not np.all(np.isfinite(K)):
                raise InvalidProblem("feedback gains: not finite")
        else:
            K = riccati_gains(Phi, Gam, Q, R, S, V, free)
            P = closed_loop_covariance(Phi, Gam, W, K, plan.cov[0])
            P_open = closed_loop_covariance(Phi, Gam, W, np.zeros_like(K), plan.cov[0])
        return FeedbackLaw(gains=K, mean=np.array(plan.mean), u=np.array(plan.u), u_min=self.u_min.copy(),
                           u_max=self.u_max.copy(), cov=P, open_loop_cov=P_open)
