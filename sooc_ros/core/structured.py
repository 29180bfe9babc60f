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

from dataclasses import dataclass

import casadi as ca
import numpy as np


@dataclass
class StageModel:
    """SX building blocks of one interval and of the terminal node.

    stage: (z, u, t, p) -> (z_next (nz), l (scalar running cost of the interval), h (nh))
    terminal: (z_N, p) -> (phi (scalar terminal cost), c_T (nT))
    """

    stage: ca.Function
    terminal: ca.Function
    nz: int
    m: int
    N: int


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

    def __init__(self, model: StageModel, w: ca.MX, p: ca.MX, z0: ca.MX, pu: ca.MX, tk,
                 parallel: tuple = ("serial", 1)) -> None:
        """parallel: (CasADi map parallelization, threads) for the per-interval derivatives, e.g.
        ("openmp", 2) in generated C (compile with -fopenmp) or ("thread", 2) interpreted."""
        nz, m, N = model.nz, model.m, model.N
        mode, threads = parallel

        def pmap(fn: ca.Function) -> ca.Function:
            return fn.map(N) if mode == "serial" or threads <= 1 else fn.map(N, mode, int(threads))

        self.nz, self.m, self.N = nz, m, N
        nZ, nU = nz * (N + 1), m * N
        nw = nZ + nU
        self.nw = nw
        S, T = model.stage, model.terminal
        nh = S.size1_out(2)
        nT = T.size1_out(1)
        self.nh, self.nT = nh, nT
        ng = nz + nz * N + nT + nh * N
        self.ng = ng

        Z = ca.reshape(w[:nZ], nz, N + 1)
        U = ca.reshape(w[nZ:], m, N)
        Sm = S.map(N)
        Znext, l, h = Sm(Z[:, :-1], U, tk, pu)
        phi, cT = T(Z[:, -1], pu)
        f = ca.sum2(l) + phi
        g = ca.vertcat(Z[:, 0] - z0, ca.vec(Z[:, 1:] - Znext), cT, ca.vec(h))

        # ---- per-interval derivatives (SX, differentiated once)
        zs, us = ca.SX.sym("z", nz), ca.SX.sym("u", m)
        ts, ps = ca.SX.sym("t"), ca.SX.sym("p", S.size1_in(3))
        zu = ca.vertcat(zs, us)
        zn_s, l_s, h_s = S(zs, us, ts, ps)
        lam_s, mu_s, sig_s = ca.SX.sym("lam", nz), ca.SX.sym("mu", nh), ca.SX.sym("sigma")
        Jz = ca.jacobian(zn_s, zu)                       # (nz, nz+m)
        Jh = ca.jacobian(h_s, zu)                        # (nh, nz+m)
        gl = ca.gradient(l_s, zu)                        # (nz+m,)
        lag = sig_s * l_s - ca.dot(lam_s, zn_s) + (ca.dot(mu_s, h_s) if nh else 0)
        Hs = ca.triu(ca.hessian(lag, zu)[0])             # z_k precedes u_k in w: triu stays triu
        cse = {"cse": True}  # common subexpressions: the arm's stage Hessian 71k -> 59k operations
        dS = pmap(ca.Function("stage_jac", [zs, us, ts, ps], [Jz, Jh], cse))
        gS = ca.Function("stage_grad", [zs, us, ts, ps], [gl], cse).map(N)
        hS = pmap(ca.Function("stage_hess", [zs, us, ts, ps, lam_s, mu_s, sig_s], [Hs], cse))
        zT = ca.SX.sym("zT", nz)
        pT = ca.SX.sym("p", T.size1_in(1))
        phi_s, cT_s = T(zT, pT)
        lamT, sigT = ca.SX.sym("lamT", nT), ca.SX.sym("sigma")
        dT = ca.Function("term_jac", [zT, pT], [ca.gradient(phi_s, zT), ca.jacobian(cT_s, zT)], cse)
        HT = ca.triu(ca.hessian(sigT * phi_s + (ca.dot(lamT, cT_s) if nT else 0), zT)[0])
        hT = ca.Function("term_hess", [zT, pT, lamT, sigT], [HT], cse)

        def zcol(k):  # w index of z_k entries
            return k * nz + np.arange(nz)

        def ucol(k):
            return nZ + k * m + np.arange(m)

        # ---- gradient of f (dense)
        GL = gS(Z[:, :-1], U, tk, pu)                    # (nz+m, N)
        gphi, JcT = dT(Z[:, -1], pu)
        # dense: Ipopt's interface copies the non-zeros of grad_f as a dense vector
        grad = ca.densify(ca.vertcat(ca.vec(ca.horzcat(GL[:nz, :], gphi)), ca.vec(GL[nz:, :])))

        # ---- Jacobian of g
        JZm, JHm = dS(Z[:, :-1], U, tk, pu)
        rz, cz = _triplets(Jz.sparsity())
        rh, ch = _triplets(Jh.sparsity())
        rT, cTc = _triplets(JcT.sparsity())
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
        self.Jz_sparsity, self.JcT_sparsity = Jz.sparsity(), JcT.sparsity()

        # ---- Hessian of the Lagrangian (upper triangle)
        lam_f = ca.MX.sym("lam_f")
        lam_g = ca.MX.sym("lam_g", ng)
        lam_cont = ca.reshape(lam_g[nz:nz + nz * N], nz, N)
        lam_T = lam_g[rT0:rT0 + nT]
        mu = ca.reshape(lam_g[rH0:rH0 + nh * N], nh, N) if nh else ca.MX(0, N)
        HSm = hS(Z[:, :-1], U, tk, pu, lam_cont, mu, lam_f)
        HTv = hT(Z[:, -1], pu, lam_T, lam_f)
        rs, cs = _triplets(Hs.sparsity())
        rt, ct = _triplets(HT.sparsity())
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
        self.Hs_sparsity, self.HT_sparsity = Hs.sparsity(), HT.sparsity()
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
