"""The Riccati recursion of the Newton step of a multiple-shooting NLP (see core.newton for the LQ
problem it solves, core.ipm for its use with a barrier Hessian).

The per-stage pieces (:func:`stage_kernels`) depend on the stage's sparsity only and are compiled
with the model's kernels (core.kernels); :func:`step_function` chains them over the N stages of an
assembled NLP (core.structured) at run time, without a compiler.
"""
from __future__ import annotations

import casadi as ca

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


def _stage_sx(nz: int, m: int, nT: int, Jz_sparsity: ca.Sparsity, Hs_sparsity: ca.Sparsity):
    """Backward and forward per-stage SX functions of the Riccati recursion. sig (m) is added to
    the diagonal of H_uu (an interior-point method's barrier Hessian) and delta to the whole
    diagonal of H (inertia correction); the backward pass also returns the smallest LDL' pivot of
    its reduced H_uu, the number of negative pivots and the smallest |pivot|."""
    P, pv, G = ca.SX.sym("P", nz, nz), ca.SX.sym("p", nz), ca.SX.sym("G", nz, nT)
    J = ca.SX.sym("J", Jz_sparsity)              # dF/d(z, u)
    H = ca.SX.sym("H", Hs_sparsity)              # triu Hessian of the stage Lagrangian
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
    return bwd, _forward_sx(nz, m, nT, Jz_sparsity)


def _forward_sx(nz: int, m: int, nT: int, Jz_sparsity: ca.Sparsity) -> ca.Function:
    """The forward stage: dz_{k+1}, its sensitivity M to the terminal multipliers, du_k and duM."""
    J, f = ca.SX.sym("J", Jz_sparsity), ca.SX.sym("f", nz)
    A, B = J[:, :nz], J[:, nz:]
    dz, M = ca.SX.sym("dz", nz), ca.SX.sym("M", nz, nT)
    Ks, ks, Es = ca.SX.sym("K", m, nz), ca.SX.sym("k", m), ca.SX.sym("E", m, nT)
    du, duM = Ks @ dz + ks, Ks @ M + Es
    return ca.Function("riccati_fwd", [dz, M, Ks, ks, Es, J, f],
                       [A @ dz + B @ du + f, A @ M + B @ duM, du, duM], {"cse": True})


def _post_sx(nz: int, m: int, nT: int, Jz_sparsity: ca.Sparsity, Hs_sparsity: ca.Sparsity) -> dict:
    """Per-node and per-stage recovery of the step and multipliers once nu is known."""
    a, M, nu = ca.SX.sym("a", nz), ca.SX.sym("M", nz, nT), ca.SX.sym("nu", nT)
    P, pv, G = ca.SX.sym("P", nz, nz), ca.SX.sym("p", nz), ca.SX.sym("G", nz, nT)
    dz = a + M @ nu
    node = ca.Function("newton_node", [a, M, P, pv, G, nu], [dz, -(P @ dz + pv + G @ nu)])
    du0, duM = ca.SX.sym("du0", m), ca.SX.sym("duM", m, nT)
    dzk, lam = ca.SX.sym("dz", nz), ca.SX.sym("lam", nz)
    J, H = ca.SX.sym("J", Jz_sparsity), ca.SX.sym("H", Hs_sparsity)
    g, d = ca.SX.sym("g", nz + m), ca.SX.sym("d", m)
    du = du0 + duM @ nu
    Hf = ca.densify(_full(H))
    # bound multipliers of held controls: stationarity of the LQ Lagrangian in du_k
    r = Hf[nz:, :nz] @ dzk + Hf[nz:, nz:] @ du + g[nz:] - ca.densify(J[:, nz:]).T @ lam
    stage = ca.Function("newton_stage", [du0, duM, nu, dzk, lam, J, H, g, d], [du, -(1 - d) * r])
    return {"node": node, "stage": stage}


def stage_kernels(nz: int, m: int, nT: int, Jz_sparsity: ca.Sparsity, Hs_sparsity: ca.Sparsity,
                  numeric: bool = False) -> dict:
    """riccati_bwd, riccati_fwd, newton_node and newton_stage for a stage with these sizes and
    the sparsities of its dynamics Jacobian and Lagrangian Hessian (triu). numeric: riccati_bwd
    is core.riccati_dense's stage on numeric blocks (its symbolic form is never built)."""
    if numeric:
        from .riccati_dense import stage_function

        bwd = stage_function(nz, m, nT, Jz_sparsity, Hs_sparsity)
        fwd = _forward_sx(nz, m, nT, Jz_sparsity)
    else:
        bwd, fwd = _stage_sx(nz, m, nT, Jz_sparsity, Hs_sparsity)
    post = _post_sx(nz, m, nT, Jz_sparsity, Hs_sparsity)
    return {"riccati_bwd": bwd, "riccati_fwd": fwd, "newton_node": post["node"],
            "newton_stage": post["stage"]}


def step_function(st: StructuredNLP, ng: int) -> ca.Function:
    """The Newton step. Inputs: jac_g (its sparsity), hess_lag (triu, at the current multipliers),
    grad_f, g (constraint values, whose initial rows carry the new z0), free-control mask (m, N),
    sigma (m, N: added to the diagonal of each H_uu, an interior-point barrier Hessian), delta
    (added to the whole diagonal of H), delta_c (subtracted from the diagonal of the terminal
    constraints' block: Ipopt's delta_c, for constraints whose Jacobian loses rank). Outputs: dx
    (nw), lam_g (ng), lam_x (nw) of the LQ problem; the smallest LDL' pivot of the reduced H_uu
    over the stages (> 0: every stage's reduced Hessian is positive definite), the number of
    negative pivots, the smallest |pivot| and S (nT x nT), the terminal constraints' Schur
    complement (C dz_N / d nu, less delta_c I): the KKT matrix has the inertia of an LQ problem
    that is strictly convex on its constraints exactly when S has as many positive eigenvalues as
    there are negative pivots, and none zero (Haynsworth inertia additivity; S is negative
    definite when every reduced H_uu is positive definite)."""
    nz, m, N, nT = st.nz, st.m, st.N, st.nT
    nZ, nw = nz * (N + 1), st.nw
    jac_in = ca.MX.sym("jac", st.jac_sparsity)
    hess_in = ca.MX.sym("hess", st.hess_sparsity)
    jac_nz, hess_nz = jac_in.nz, hess_in.nz
    grad, gval = ca.MX.sym("grad", nw), ca.MX.sym("g", ng)
    free = ca.MX.sym("free", m, N)
    sigma, delta, delta_c = ca.MX.sym("sigma", m, N), ca.MX.sym("delta"), ca.MX.sym("delta_c")
    K = st.kernels
    bwd, fwd = K["riccati_bwd"], K["riccati_fwd"]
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
    S = C @ Ms[:, (N - 1) * nT:] - delta_c * ca.MX.eye(nT)  # delta_c: rank-deficient constraints
    nu = ca.solve(S, -cT - C @ dzs[:, N - 1], "qr") if nT else ca.MX(0, 1)
    dZ, lam_cost = K["newton_node"].map(N + 1)(ca.horzcat(r0, dzs), ca.horzcat(ca.MX(nz, nT), Ms),
                                           Pf, pf, Gf, nu)
    lam_init = lam_cost[:, 0]
    lam_cont = lam_cost[:, 1:]                    # multiplier of z_{k+1} - F_k
    dU, lam_U = K["newton_stage"].map(N)(du0, duM, nu, dZ[:, :N], lam_cont, Jst, Hst, Gst, free)
    dx = ca.vertcat(ca.vec(dZ), ca.vec(dU))
    lam_g = ca.vertcat(lam_init, ca.vec(lam_cont), nu)
    lam_x = ca.vertcat(ca.MX(nZ, 1), ca.vec(lam_U))
    return ca.Function("newton_step", [jac_in, hess_in, grad, gval, free, sigma, delta, delta_c],
                       [ca.densify(dx), ca.densify(lam_g), ca.densify(lam_x), ca.mmin(pivots),
                        ca.sum2(nnegs), ca.mmin(minabs), ca.densify(S if nT else ca.MX(0, 0))],
                       ["jac", "hess", "grad", "g", "free", "sigma", "delta", "delta_c"],
                       ["dx", "lam_g", "lam_x", "min_pivot", "neg_pivots", "min_abs_pivot", "S"])


def residual_function(st: StructuredNLP, ng: int) -> ca.Function:
    """(jac_g, grad_f, g, lam_g, lam_x, lbg, ubg) -> (max constraint violation, max |grad L|)."""
    J = ca.MX.sym("jac", st.jac_sparsity)
    grad, g, lam_g = ca.MX.sym("grad", st.nw), ca.MX.sym("g", ng), ca.MX.sym("lam_g", ng)
    lam_x, lbg, ubg = ca.MX.sym("lam_x", st.nw), ca.MX.sym("lbg", ng), ca.MX.sym("ubg", ng)
    primal = ca.mmax(ca.fmax(ca.fmax(lbg - g, g - ubg), 0))
    dual = ca.mmax(ca.fabs(grad + ca.mtimes(J.T, lam_g) + lam_x))
    return ca.Function("kkt_residual", [J, grad, g, lam_g, lam_x, lbg, ubg], [primal, dual])


