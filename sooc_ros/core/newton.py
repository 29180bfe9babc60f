"""Newton re-planning: the KKT system of the multiple-shooting NLP solved by a Riccati recursion.

A re-plan after a small change of (m0, P0, target) starts next to the previous optimum, where an
interior-point method still needs ~7 iterations (its barrier is re-centred from mu = 1e-6). Newton's
method on the KKT conditions with the previous plan's active set of control bounds converges
quadratically instead: 4-5 steps on the arm's +-2 deg re-plans, one active-set correction
included (7.6 ms on 2 threads, 10.8 ms on 1, against Ipopt's 38-79 ms). Each step is the
equality-constrained LQ problem

    min  sum_k 1/2 [dz;du]' H_k [dz;du] + g_k'[dz;du] + 1/2 dz_N' H_N dz_N + g_N' dz_N
    s.t. dz_0 = z0 - z_0,  dz_{k+1} = A_k dz_k + B_k du_k + f_k,  C dz_N + c = 0,
         du_k[i] = 0 for the controls held at a bound,

with H the exact Hessian of the Lagrangian and A, B, C, g from the compiled NLP derivatives
(structured.py). It is solved by a backward Riccati recursion carrying the terminal multiplier
nu affinely (p_k = p0_k + Gamma_k nu), a forward pass, and a (nT x nT) solve for nu; the new
multipliers are the LQ costates. A step whose result violates a bound, or leaves a bound multiplier
with the wrong sign, changes the active set (primal-dual active set) and is repeated; if that does
not settle, the caller falls back to Ipopt. Only problems without path constraints whose terminal
constraints are all equalities qualify (the arm reaching task does). The same step, with a
barrier Hessian added to H_uu, is the Newton step of the cold-start interior-point method
(core.ipm).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Optional

import casadi as ca
import numpy as np

from .fastcall import bind
from .structured import StructuredNLP


def _full(triu: ca.SX) -> ca.SX:
    return triu + triu.T - ca.diag(ca.diag(triu))


def _ldl_solve(Q: ca.SX, R: ca.SX) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """Q^-1 R for a small symmetric SX matrix by an unrolled LDL' factorisation (no pivoting),
    the smallest pivot, the number of negative pivots and the smallest |pivot|: by Sylvester's
    law of inertia the pivots' signs are those of Q's eigenvalues, which is what an
    interior-point method's inertia test needs."""
    n = Q.shape[0]
    L = [[None] * n for _ in range(n)]
    D = []
    for j in range(n):
        D.append(Q[j, j] - sum((L[j][k] ** 2 * D[k] for k in range(j)), ca.SX(0)))
        for i in range(j + 1, n):
            L[i][j] = (Q[i, j] - sum((L[i][k] * L[j][k] * D[k] for k in range(j)), ca.SX(0))) / D[j]
    Y = []
    for i in range(n):
        row = R[i, :]
        for k in range(i):
            row = row - L[i][k] * Y[k]
        Y.append(row)
    X = [None] * n
    for i in range(n - 1, -1, -1):
        row = Y[i] / D[i]
        for k in range(i + 1, n):
            row = row - L[k][i] * X[k]
        X[i] = row
    Dv = ca.vertcat(*D)
    return ca.vertcat(*X), ca.mmin(Dv), ca.sum1(Dv < 0), ca.mmin(ca.fabs(Dv))


def _stage_sx(st: StructuredNLP):
    """Backward and forward per-stage SX functions of the Riccati recursion. sig (m) is added to
    the diagonal of H_uu (an interior-point method's barrier Hessian) and delta to the whole
    diagonal of H (inertia correction); the backward pass also returns the smallest LDL' pivot of
    its reduced H_uu, the number of negative pivots and the smallest |pivot|."""
    nz, m, nT = st.nz, st.m, st.nT
    P, pv, G = ca.SX.sym("P", nz, nz), ca.SX.sym("p", nz), ca.SX.sym("G", nz, nT)
    J = ca.SX.sym("J", st.Jz_sparsity)           # dF/d(z, u)
    H = ca.SX.sym("H", st.Hs_sparsity)           # triu Hessian of the stage Lagrangian
    g, f, d = ca.SX.sym("g", nz + m), ca.SX.sym("f", nz), ca.SX.sym("d", m)
    sig, delta = ca.SX.sym("sig", m), ca.SX.sym("delta")
    # structural zeros kept (the mean does not depend on P under taylor1: 40 of A's 196 entries,
    # the Hessian's PP block), symmetric products formed once: 22.7k -> 19.4k operations per stage
    A, B = J[:, :nz], J[:, nz:]
    Hf = _full(H)
    Hzz, Hzu, Huu = Hf[:nz, :nz], Hf[:nz, nz:], ca.densify(Hf[nz:, nz:])
    Huu = Huu + ca.diag(sig) + delta * ca.SX.eye(m)
    PA, PB = P @ A, P @ B
    s = P @ f + pv
    Qzz_u = ca.triu(Hzz + A.T @ PA) + delta * ca.SX.eye(nz)  # upper triangle only
    Quz = ca.densify(Hzu.T + B.T @ PA)
    Quu = Huu + B.T @ PB
    qz, qu = g[:nz] + A.T @ s, g[nz:] + B.T @ s
    Gz, Gu = A.T @ G, B.T @ G
    D = ca.diag(d)                              # 1 = free control, 0 = held at its bound
    Quu_m = D @ Quu @ D + ca.diag(1 - d)
    rhs = ca.horzcat(D @ Quz, d * qu, D @ Gu)
    X, pivot, nneg, minabs = _ldl_solve(Quu_m, rhs)
    K, kv, E = -X[:, :nz], -X[:, nz], -X[:, nz + 1:]
    Quz_m = D @ Quz
    Pn = ca.densify(_full(Qzz_u + ca.triu(Quz_m.T @ K)))  # symmetric by construction
    bwd = ca.Function("riccati_bwd", [P, pv, G, J, H, g, f, d, sig, delta],
                      [Pn, qz + Quz_m.T @ kv, Gz + Quz_m.T @ E, K, kv, E, pivot,
                       nneg, minabs],
                      {"cse": True})
    dz, M = ca.SX.sym("dz", nz), ca.SX.sym("M", nz, nT)
    Ks, ks, Es = ca.SX.sym("K", m, nz), ca.SX.sym("k", m), ca.SX.sym("E", m, nT)
    du, duM = Ks @ dz + ks, Ks @ M + Es
    fwd = ca.Function("riccati_fwd", [dz, M, Ks, ks, Es, J, f],
                      [A @ dz + B @ du + f, A @ M + B @ duM, du, duM], {"cse": True})
    return bwd, fwd


def _post_sx(st: StructuredNLP) -> dict:
    """Per-node and per-stage recovery of the step and multipliers once nu is known."""
    nz, m, nT = st.nz, st.m, st.nT
    a, M, nu = ca.SX.sym("a", nz), ca.SX.sym("M", nz, nT), ca.SX.sym("nu", nT)
    P, pv, G = ca.SX.sym("P", nz, nz), ca.SX.sym("p", nz), ca.SX.sym("G", nz, nT)
    dz = a + M @ nu
    node = ca.Function("newton_node", [a, M, P, pv, G, nu], [dz, -(P @ dz + pv + G @ nu)])
    du0, duM = ca.SX.sym("du0", m), ca.SX.sym("duM", m, nT)
    dzk, lam = ca.SX.sym("dz", nz), ca.SX.sym("lam", nz)
    J, H = ca.SX.sym("J", st.Jz_sparsity), ca.SX.sym("H", st.Hs_sparsity)
    g, d = ca.SX.sym("g", nz + m), ca.SX.sym("d", m)
    du = du0 + duM @ nu
    Hf = ca.densify(_full(H))
    # bound multipliers of held controls: stationarity of the LQ Lagrangian in du_k
    r = Hf[nz:, :nz] @ dzk + Hf[nz:, nz:] @ du + g[nz:] - ca.densify(J[:, nz:]).T @ lam
    stage = ca.Function("newton_stage", [du0, duM, nu, dzk, lam, J, H, g, d], [du, -(1 - d) * r])
    return {"node": node, "stage": stage}


def step_function(st: StructuredNLP, ng: int) -> ca.Function:
    """The Newton step. Inputs: jac_g (its sparsity), hess_lag (triu, at the current multipliers),
    grad_f, g (constraint values, whose initial rows carry the new z0), free-control mask (m, N),
    sigma (m, N: added to the diagonal of each H_uu, an interior-point barrier Hessian), delta
    (added to the whole diagonal of H). Outputs: dx (nw), lam_g (ng), lam_x (nw) of the LQ
    problem; the smallest LDL' pivot of the reduced H_uu over the stages (> 0: every stage's
    reduced Hessian is positive definite), the number of negative pivots, the smallest |pivot|
    and S (nT x nT), the terminal constraints' Schur complement (C dz_N / d nu): the KKT matrix
    has the inertia of an LQ problem that is strictly convex on its constraints exactly when S
    has as many positive eigenvalues as there are negative pivots, and none zero (Haynsworth
    inertia additivity; S is negative definite when every reduced H_uu is positive definite)."""
    nz, m, N, nT = st.nz, st.m, st.N, st.nT
    nZ, nw = nz * (N + 1), st.nw
    jac_in = ca.MX.sym("jac", st.jac_sparsity)
    hess_in = ca.MX.sym("hess", st.hess_sparsity)
    jac_nz, hess_nz = jac_in.nz, hess_in.nz
    grad, gval = ca.MX.sym("grad", nw), ca.MX.sym("g", ng)
    free = ca.MX.sym("free", m, N)
    sigma, delta = ca.MX.sym("sigma", m, N), ca.MX.sym("delta")
    bwd, fwd = _stage_sx(st)
    Jst = -ca.MX(ca.repmat(st.Jz_sparsity, 1, N), jac_nz[st.jac_stage_nz.tolist()])
    Hst = ca.MX(ca.repmat(st.Hs_sparsity, 1, N), hess_nz[st.hess_stage_nz.tolist()])
    C = ca.densify(ca.MX(st.JcT_sparsity, jac_nz[st.jac_terminal_nz.tolist()]))
    HN = ca.densify(ca.MX(st.HT_sparsity, hess_nz[st.hess_terminal_nz.tolist()]))
    HN = HN + HN.T - ca.diag(ca.diag(HN))
    GZ = ca.reshape(grad[:nZ], nz, N + 1)
    GU = ca.reshape(grad[nZ:], m, N)
    Gst = ca.vertcat(GZ[:, :N], GU)
    r0 = -gval[:nz]                               # dz_0 = z0 - z_0
    fst = -ca.reshape(gval[nz:nz + nz * N], nz, N)  # F_k - z_{k+1}
    cT = gval[nz + nz * N:nz + nz * N + nT]
    nzu = nz + m

    def cols(Mx, width, ks):
        return ca.horzcat(*[Mx[:, k * width:(k + 1) * width] for k in ks])

    rev = list(range(N - 1, -1, -1))
    back = bwd.mapaccum("riccati_back", N, 3)
    HN = HN + delta * ca.MX.eye(nz)
    Ps, ps, Gs, Ks, kvs, Es, pivots, nnegs, minabs = back(ca.densify(HN), GZ[:, N], C.T, cols(Jst, nzu, rev),
                                           cols(Hst, nzu, rev), cols(Gst, 1, rev),
                                           cols(fst, 1, rev), cols(free, 1, rev),
                                           cols(sigma, 1, rev), ca.repmat(delta, 1, N))
    # back outputs run k = N-1 .. 0; put them in forward order (value function V_k after stage k)
    Pf = ca.horzcat(cols(Ps, nz, rev), ca.densify(HN))
    pf = ca.horzcat(cols(ps, 1, rev), GZ[:, N])
    Gf = ca.horzcat(cols(Gs, nT, rev), C.T)
    Kf, kf, Ef = cols(Ks, nz, rev), cols(kvs, 1, rev), cols(Es, nT, rev)
    forward = fwd.mapaccum("riccati_forward", N, 2)
    dzs, Ms, du0, duM = forward(r0, ca.MX(nz, nT), Kf, kf, Ef, Jst, fst)
    S = C @ Ms[:, (N - 1) * nT:]
    nu = ca.solve(S, -cT - C @ dzs[:, N - 1], "qr") if nT else ca.MX(0, 1)
    post = _post_sx(st)
    dZ, lam_cost = post["node"].map(N + 1)(ca.horzcat(r0, dzs), ca.horzcat(ca.MX(nz, nT), Ms),
                                           Pf, pf, Gf, nu)
    lam_init = lam_cost[:, 0]
    lam_cont = lam_cost[:, 1:]                    # multiplier of z_{k+1} - F_k
    dU, lam_U = post["stage"].map(N)(du0, duM, nu, dZ[:, :N], lam_cont, Jst, Hst, Gst, free)
    dx = ca.vertcat(ca.vec(dZ), ca.vec(dU))
    lam_g = ca.vertcat(lam_init, ca.vec(lam_cont), nu)
    lam_x = ca.vertcat(ca.MX(nZ, 1), ca.vec(lam_U))
    return ca.Function("newton_step", [jac_in, hess_in, grad, gval, free, sigma, delta],
                       [ca.densify(dx), ca.densify(lam_g), ca.densify(lam_x), ca.mmin(pivots),
                        ca.sum2(nnegs), ca.mmin(minabs), ca.densify(S if nT else ca.MX(0, 0))],
                       ["jac", "hess", "grad", "g", "free", "sigma", "delta"],
                       ["dx", "lam_g", "lam_x", "min_pivot", "neg_pivots", "min_abs_pivot", "S"])


def residual_function(st: StructuredNLP, ng: int) -> ca.Function:
    """(jac_g, grad_f, g, lam_g, lam_x, lbg, ubg) -> (max constraint violation, max |grad L|)."""
    J = ca.MX.sym("jac", st.jac_sparsity)
    grad, g, lam_g = ca.MX.sym("grad", st.nw), ca.MX.sym("g", ng), ca.MX.sym("lam_g", ng)
    lam_x, lbg, ubg = ca.MX.sym("lam_x", st.nw), ca.MX.sym("lbg", ng), ca.MX.sym("ubg", ng)
    primal = ca.mmax(ca.fmax(ca.fmax(lbg - g, g - ubg), 0))
    dual = ca.mmax(ca.fabs(grad + ca.mtimes(J.T, lam_g) + lam_x))
    return ca.Function("kkt_residual", [J, grad, g, lam_g, lam_x, lbg, ubg], [primal, dual])


@dataclass
class KKTPoint:
    """x (nw), multipliers as CasADi's nlpsol reports them (lam_x > 0 at an active upper bound),
    iterations taken, the final residuals (max constraint violation, max |grad of the Lagrangian|)."""

    x: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    iterations: int
    primal_inf: float
    dual_inf: float


@dataclass
class NewtonResult(KKTPoint):
    """A KKT point reached by Newton steps, with the number of active-set corrections."""

    active_set_changes: int


class NewtonReplanner:
    """Newton iterations from a previous solution (x, lam_g, lam_x) for new parameters p.

    fns: the NLP's compiled ``jac_g``, ``grad_f`` and ``hess_lag`` (nlpsol signatures), the
    ``step`` function of :func:`step_function` and the ``residual`` one of
    :func:`residual_function`. :meth:`solve` returns None when it does not reach a KKT point within
    max_total_iter steps, max_active_set_changes corrections or max_wall_time seconds; the caller
    then solves with Ipopt.
    """

    def __init__(self, fns: dict, lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray, ubg: np.ndarray,
                 nZ: int, m: int, N: int, tol_primal: float = 1e-9, tol_dual: float = 1e-8,
                 max_active_set_changes: int = 3,
                 max_total_iter: int = 20, max_wall_time: float = float("inf"),
                 gradient_scaling: bool = True) -> None:
        self.fns = fns
        self.nZ, self.m, self.N = nZ, m, N
        self.tol_primal, self.tol_dual = tol_primal, tol_dual
        self.max_changes = max_active_set_changes
        self.max_total_iter, self.max_wall_time = max_total_iter, max_wall_time
        self.gradient_scaling = gradient_scaling  # as Ipopt's nlp_scaling_method
        self._lbu, self._ubu = lbx[nZ:], ubx[nZ:]
        # tuned on the arm re-plans (bench): active-set checks once the dual residual is below
        # check_dual * scale; the Hessian is re-used after steps smaller than reuse_hessian_below
        self.check_dual, self.check_primal, self.reuse_hessian_below = 1e-4, 1e-4, 1e-4
        # every array in a buffer bound once to the compiled calls (core.fastcall): a CasADi call
        # with DM conversions costs 30-100 us more per call, 2 ms per re-plan
        jac = fns["jac_g"]
        nw, npar, ng = jac.nnz_in(0), jac.nnz_in(1), jac.nnz_out(0)
        z = np.zeros
        b = self.buf = {k: z(n) for k, n in dict(
            x=nw, p=npar, g=ng, J=jac.nnz_out(1), f=1, grad=nw, H=fns["hess_lag"].nnz_out(0),
            one=1, lam=ng, lam_x=nw, dx=nw, gc=ng, free=m * N, sigma0=m * N, delta0=1,
            primal=1, dual=1, lbg=ng, ubg=ng).items()}
        b["one"][0] = 1.0
        b["lbg"][:], b["ubg"][:] = lbg, ubg
        self._lbg = np.asarray(lbg, float)

        def B(k, ins, outs):
            return bind(fns[k], [b[i] for i in ins], [b[o] if o else None for o in outs])
        self._jac = B("jac_g", ["x", "p"], ["g", "J"])
        self._grad = B("grad_f", ["x", "p"], ["f", "grad"])
        self._hess = B("hess_lag", ["x", "p", "one", "lam"], ["H"])
        # the step's multipliers overwrite lam and lam_x in place
        self._step = B("step", ["J", "H", "grad", "gc", "free", "sigma0", "delta0"],
                       ["dx", "lam", "lam_x", None, None, None, None])
        self._residual = B("residual", ["J", "grad", "g", "lam", "lam_x", "lbg", "ubg"], ["primal", "dual"])

    def solve(self, x0: np.ndarray, p: np.ndarray, lam_g: np.ndarray, lam_x: np.ndarray
              ) -> Optional[NewtonResult]:
        """Tolerances as Ipopt's: with its gradient-based scaling (default) the dual tolerance is
        tol_dual * max(1, max|grad f(x0)| / 100) (Ipopt scales f so its gradient is <= 100),
        without it (nlp_scaling_method none) tol_dual itself. p: the parameter vector."""
        nZ = self.nZ
        b = self.buf
        x, lam, lamx, dx, grad = b["x"], b["lam"], b["lam_x"], b["dx"], b["grad"]
        x[:] = x0
        b["p"][:] = np.asarray(p, float).ravel()
        lam[:] = lam_g
        lamx[:] = lam_x
        u = x[nZ:]
        lu = lamx[nZ:]
        # Ipopt's optimum is interior: u - lb ~ mu / |lam|. A bound is active where its multiplier
        # exceeds the distance to it (a distance threshold misclassifies the degenerate controls
        # at 1e-5..1e-3 whose multipliers are smaller still)
        at_lb = (lu < 0) & (u - self._lbu < -lu)
        at_ub = (lu > 0) & (self._ubu - u < lu) & ~at_lb
        scale = None
        total = 0
        t_end = time.perf_counter() + self.max_wall_time
        changes, have_H, last_step = 0, False, np.inf
        while True:
            held = at_lb | at_ub
            u = x[nZ:]
            u[at_lb] = self._lbu[at_lb]
            u[at_ub] = self._ubu[at_ub]
            self._jac()
            self._grad()
            if scale is None:
                gscale = max(1.0, float(np.max(np.abs(grad))) / 100.0)
                scale = gscale if self.gradient_scaling else 1.0
            tol_d = self.tol_dual * scale
            if total > 0:
                self._residual()
                primal, dual = float(b["primal"][0]), float(b["dual"][0])
                if not (np.isfinite(primal) and np.isfinite(dual)):
                    return None
                # primal-dual active set, checked once the iterate is close (so that early
                # multipliers do not flip controls back and forth): a free control past its
                # bound is held there, a held one whose multiplier pushes it inside is freed
                if dual <= self.check_dual * gscale and primal <= self.check_primal:
                    lu = lamx[nZ:]
                    tol_b = self.tol_primal * np.maximum(1.0, np.abs(u))
                    low = ~held & (u < self._lbu - tol_b)
                    high = ~held & (u > self._ubu + tol_b)
                    release = (at_lb & (lu > tol_d)) | (at_ub & (lu < -tol_d))
                    if low.any() or high.any() or release.any():
                        changes += 1
                        if changes > self.max_changes:
                            return None
                        at_lb, at_ub = (at_lb | low) & ~release, (at_ub | high) & ~release
                        if low.any() or high.any():
                            continue  # x moves onto the new bounds: evaluate there
                        held = at_lb | at_ub  # releases only: x is unchanged, step from here
                    if primal <= self.tol_primal and dual <= tol_d:
                        return NewtonResult(x.copy(), lam.copy(), lamx.copy(), total, primal, dual, changes)
            if total >= self.max_total_iter or time.perf_counter() > t_end:
                return None
            # near the solution the Hessian barely changes: reuse it (the step stays exact to
            # first order, the error still shrinks by orders of magnitude per step)
            if not have_H or last_step > self.reuse_hessian_below:
                self._hess()
                have_H = True
            np.subtract(b["g"], self._lbg, out=b["gc"])
            b["free"][:] = ~held  # (m, N) column-major = u's order in x
            self._step()
            if not np.all(np.isfinite(dx)):
                return None
            x += dx
            last_step = float(np.max(np.abs(dx)))
            total += 1
            # a free control clearly past its bound is held at once (holding only grows the set)
            u = x[nZ:]
            past_lb = ~held & (u < self._lbu - 1e-6)
            past_ub = ~held & (u > self._ubu + 1e-6)
            at_lb, at_ub = at_lb | past_lb, at_ub | past_ub
