"""Stage-wise exact derivatives of the multiple-shooting NLP, assembled into sparse matrices.

CasADi's automatic Jacobian and Hessian of the whole NLP colour the columns of a 1,200-variable
problem and sweep the mapped interval function once per colour: on the arm that cost 1.8 ms
(Jacobian) and 2.5 ms (Hessian) per Ipopt iteration, 45x and 65x one constraint evaluation. The
Lagrangian of a multiple-shooting NLP is separable by interval, so the exact derivatives are the
derivatives of one interval (an SX function of 20 inputs, expanded and differentiated once),
mapped over the N intervals and scattered into the NLP's sparsity with one non-zero gather.

Layout of the decision vector (as in :class:`~sooc_ros.core.transcription.Solver`):
``w = [vec(Z) (nz (N+1)), vec(U) (m N)]``, Z column k = z_k = (m_k, vech P_k), U column k = u_k.
Constraint vector: ``[z_0 - z0 (nz), vec(Z[:,1:] - F(Z[:,:-1], U)) (nz N), c_T(z_N) (nT),
vec(h(z_k, u_k)) (nh N)]``.
"""
from __future__ import annotations

import casadi as ca
import numpy as np


def _triplets(sp: ca.Sparsity):
    r, c = sp.get_triplet()
    return np.asarray(r, int), np.asarray(c, int)


def _assemble(shape, rows, cols, values: ca.MX) -> tuple[ca.MX, np.ndarray]:
    """Sparse MX of ``shape`` whose entry (rows[i], cols[i]) is values[i] (no duplicates), and
    for each value i the index of its non-zero in the result."""
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    sp, order = ca.Sparsity.triplet(int(shape[0]), int(shape[1]), rows.tolist(), cols.tolist(), False)
    if sp.nnz() != rows.size:
        raise RuntimeError("structured derivative assembly: duplicate entries")
    where = np.empty(rows.size, int)
    where[np.asarray(order, int)] = np.arange(rows.size)
    return ca.MX(sp, values[list(order)]), where


class StructuredNLP:
    """f, g, grad_f, jac_g and hess_lag of the multiple-shooting NLP from per-interval derivatives.

    Each function has the signature nlpsol expects of its ``grad_f`` / ``jac_g`` / ``hess_lag``
    options; :meth:`functions` returns them together with the plain (x, p) -> (f, g) function.
    """

    def __init__(self, kernels, N: int, w: ca.MX, p: ca.MX, z0: ca.MX, h: ca.MX, pu: ca.MX,
                 parallel: tuple = ("serial", 1)) -> None:
        """kernels: core.kernels.StageKernels; w, p: the NLP's decision and parameter symbols, z0,
        h, pu the parts of p (initial node, interval length, parameter vector). parallel: (CasADi
        map parallelization, threads) for the per-interval derivatives, e.g. ("thread", 2)."""
        nz, m = kernels.nz, kernels.m
        mode, threads = parallel

        def pmap(fn: ca.Function) -> ca.Function:
            return fn.map(N) if mode == "serial" or threads <= 1 else fn.map(N, mode, int(threads))

        self.kernels = kernels
        self.nz, self.m, self.N = nz, m, N
        nZ, nU = nz * (N + 1), m * N
        nw = nZ + nU
        self.nw = nw
        K = kernels
        nh, nT = K.nh, K.nT
        self.nh, self.nT = nh, nT
        ng = nz + nz * N + nT + nh * N
        self.ng = ng
        tk = h * ca.DM(np.arange(N, dtype=float)).T  # interval start times

        Z = ca.reshape(w[:nZ], nz, N + 1)
        U = ca.reshape(w[nZ:], m, N)
        Znext, l, hp = K["stage"].map(N)(Z[:, :-1], U, tk, h, pu)
        phi, cT = K["terminal"](Z[:, -1], pu)
        f = ca.sum2(l) + phi
        g = ca.vertcat(Z[:, 0] - z0, ca.vec(Z[:, 1:] - Znext), cT, ca.vec(hp))
        self.terms = ca.vertcat(ca.sum2(K["stage_terms"].map(N)(Z[:, :-1], U, tk, h, pu)),
                                K["terminal_terms"](Z[:, -1], pu))
        self.rollout_parts = (K["stage"], tk)

        # ---- per-interval derivatives (compiled once per structure, core.kernels)
        Jz, Jh, Hs = K.sparsity["Jz"], K.sparsity["Jh"], K.sparsity["Hs"]
        dS = K["stage_jac"].map(N)  # serial: threads cost more than they save on the Jacobian (0.38 vs 0.41 ms, arm N = 60)
        gS = K["stage_grad"].map(N)
        hS = pmap(K["stage_hess"])
        dT, hT = K["term_jac"], K["term_hess"]
        HT_sp, JcT_sp = K.sparsity["HT"], K.sparsity["JcT"]

        def zcol(k):  # w index of z_k entries
            return k * nz + np.arange(nz)

        def ucol(k):
            return nZ + k * m + np.arange(m)

        # ---- gradient of f (dense)
        GL = gS(Z[:, :-1], U, tk, h, pu)                  # (nz+m, N)
        gphi, JcT = dT(Z[:, -1], pu)
        # dense: Ipopt's interface copies the non-zeros of grad_f as a dense vector
        grad = ca.densify(ca.vertcat(ca.vec(ca.horzcat(GL[:nz, :], gphi)), ca.vec(GL[nz:, :])))

        # ---- Jacobian of g
        JZm, JHm = dS(Z[:, :-1], U, tk, h, pu)
        rz, cz = _triplets(Jz)
        rh, ch = _triplets(Jh)
        rT, cTc = _triplets(JcT_sp)
        eye = np.arange(nz)
        ones = ca.MX(ca.DM.ones(nz))
        idx = lambda k: np.concatenate([zcol(k), ucol(k)])  # noqa: E731
        rows, cols, vals = [eye], [zcol(0)], [ones]
        negJ, nnzJ = -JZm.nz[:], rz.size
        for k in range(N):  # continuity row block k: +I on z_{k+1}, -dF/d(z_k, u_k)
            r0 = nz + k * nz
            rows += [r0 + eye, r0 + rz]
            cols += [zcol(k + 1), idx(k)[cz]]
            vals += [ones, negJ[k * nnzJ:(k + 1) * nnzJ]]
        rT0 = nz + nz * N
        rows.append(rT0 + rT), cols.append(zcol(N)[cTc]), vals.append(JcT.nz[:])
        rH0 = rT0 + nT
        nnzH = rh.size
        Jhn = JHm.nz[:]
        for k in range(N):
            rows.append(rH0 + k * nh + rh), cols.append(idx(k)[ch])
            vals.append(Jhn[k * nnzH:(k + 1) * nnzH])
        jac, jac_where = _assemble((ng, nw), rows, cols, ca.vertcat(*vals))
        # non-zeros of jac holding -dF_k/d(z_k, u_k), stage-major (value layout above)
        stride = nz + nnzJ
        self.jac_stage_nz = np.concatenate([jac_where[nz + k * stride + nz + np.arange(nnzJ)]
                                            for k in range(N)])
        self.jac_terminal_nz = jac_where[nz + N * stride + np.arange(rT.size)]
        # non-zeros of jac holding the +I of z_0 and of each z_{k+1} (constant ones)
        self.jac_identity_nz = np.concatenate([jac_where[:nz]] + [jac_where[nz + k * stride + eye]
                                                                  for k in range(N)])
        self.Jz_sparsity, self.JcT_sparsity = Jz, JcT_sp

        # ---- Hessian of the Lagrangian (upper triangle)
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", ng)
        lam_cont = ca.reshape(lam_g[nz:nz + nz * N], nz, N)
        lam_T = lam_g[rT0:rT0 + nT]
        mu = ca.reshape(lam_g[rH0:rH0 + nh * N], nh, N) if nh else ca.MX(0, N)
        # on their declared sparsity: a kernel whose output is constant (a zero diagonal entry of
        # the mean, core.covariance.mean_diagonal) is folded by the MX call into fewer non-zeros
        HSm = ca.project(hS(Z[:, :-1], U, tk, h, pu, lam_cont, mu, lam_f), hS.sparsity_out(0))
        HTv = ca.project(hT(Z[:, -1], pu, lam_T, lam_f), HT_sp)
        rs, cs = _triplets(Hs)
        rt, ct = _triplets(HT_sp)
        hrows, hcols, hvals = [], [], []
        nnzS = rs.size
        HSn = HSm.nz[:]
        for k in range(N):
            ik = idx(k)
            hrows.append(ik[rs]), hcols.append(ik[cs]), hvals.append(HSn[k * nnzS:(k + 1) * nnzS])
        hrows.append(zcol(N)[rt]), hcols.append(zcol(N)[ct]), hvals.append(HTv.nz[:])
        hess, hess_where = _assemble((nw, nw), hrows, hcols, ca.vertcat(*hvals))
        self.hess_stage_nz = hess_where[:N * nnzS]
        self.hess_terminal_nz = hess_where[N * nnzS:]
        self.Hs_sparsity, self.HT_sparsity = Hs, HT_sp
        self.jac_sparsity, self.hess_sparsity = jac.sparsity(), hess.sparsity()

        self.f, self.g = f, g
        self._fns = {
            "nlp": ca.Function("nlp", [w, p], [f, g], ["x", "p"], ["f", "g"]),
            "grad_f": ca.Function("nlp_grad_f", [w, p], [f, grad], ["x", "p"], ["f", "grad_f_x"]),
            "jac_g": ca.Function("nlp_jac_g", [w, p], [g, jac], ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("nlp_hess_l", [w, p, lam_f, lam_g], [hess],
                                    ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"]),
        }

    def functions(self) -> dict:
        return dict(self._fns)
