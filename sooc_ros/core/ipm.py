"""A primal-dual interior-point method whose Newton steps are Riccati recursions.

Ipopt solves the arm's cold plan in 28 iterations of ~4 ms, of which its own work (a sparse LDL'
of the 2,072-row KKT matrix by MUMPS and the bookkeeping around it) is ~2.4 ms plus ~10 ms per
solve. The KKT matrix of a multiple-shooting NLP whose only inequalities are bounds on the
controls is that of an LQ problem once the bound multipliers are eliminated: the barrier adds
Sigma_k = z_L/(u - lb) + z_U/(ub - u) to the diagonal of each H_uu (Wachter & Biegler 2006,
eq. 13), so the step is the Riccati recursion of core.newton (0.55 ms, compiled) with sigma as
an input. The algorithm is Ipopt's: the barrier problem

    min f(x) - mu sum log(u - lb) - mu sum log(ub - u)   s.t.  c(x) = 0

for a decreasing sequence mu_j (monotone Fiacco-McCormick: mu <- max(tol/10, min(0.2 mu,
mu^1.5)) once the barrier error is below 10 mu), fraction-to-the-boundary step rules, the filter
line search on (theta = ||c||_1, phi = barrier objective) with Ipopt's constants, least-squares
initial multipliers, and inertia correction by delta_w I (Ipopt's schedule) when the KKT matrix
has the wrong inertia, read off the recursion: its negative LDL' pivots against the positive
eigenvalues of the terminal constraints' Schur complement. Terminal constraints whose Jacobian
has lost rank (a zero eigenvalue of that Schur complement) get Ipopt's delta_c = 1e-8 mu^0.25
first. (Requiring every stage's reduced H_uu
to be positive definite instead, on N = 24: 16 regularisations instead of 7, 37 iterations
against Ipopt's 31.) On the arm it takes Ipopt's iteration count within 1 to the same optimum (N = 12..80,
q_var = 1e2, 1e4). Ipopt's problem scaling (nlp_scaling_method gradient-based or none) as
RiccatiIPM's docstring says. Second-order corrections as Ipopt's (max_soc 4, kappa_soc 0.99).
Where the line search finds no acceptable step, a feasibility restoration (RiccatiIPM._restore:
Gauss-Newton steps to the nearest point of the linearised constraints, the same recursion without
second derivatives) takes over until the filter accepts a point, as Ipopt's restoration phase
does; where that stalls (a point of locally least infeasibility), at the iteration limit or
without an inertia correction, this returns None with the reason and the caller runs Ipopt. Only
problems qualify whose inequalities are all control bounds (as for Newton re-planning).
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional

import casadi as ca
import numpy as np

from .fastcall import bind
from .newton import KKTPoint

# Ipopt's defaults (Wachter & Biegler 2006, Section 3; Ipopt options of the same names)
KAPPA_EPS, KAPPA_MU, THETA_MU, TAU_MIN = 10.0, 0.2, 1.5, 0.99
KAPPA_SIGMA, S_MAX = 1e10, 100.0
GAMMA_THETA, GAMMA_PHI, DELTA, S_THETA, S_PHI, ETA_PHI = 1e-5, 1e-8, 1.0, 1.1, 2.3, 1e-8
GAMMA_ALPHA = 0.05
THETA_MAX_FACT = 1e4  # theta_max_fact: the filter's largest constraint violation, times max(1, theta_0)
CONSTR_VIOL_TOL, DUAL_INF_TOL, COMPL_INF_TOL = 1e-4, 1.0, 1e-4  # Ipopt's absolute criteria
SCALING_MAX_GRADIENT, SCALING_MIN_VALUE = 100.0, 1e-8  # nlp_scaling_max_gradient, _min_value
DELTA_W0, DELTA_W_MIN, DELTA_W_MAX = 1e-4, 1e-20, 1e40
BOUND_PUSH, BOUND_FRAC, CONSTR_MULT_INIT_MAX = 1e-2, 1e-2, 1e3
DELTA_C, KAPPA_C = 1e-8, 0.25  # jacobian_regularization_value, _exponent
MAX_SOC, KAPPA_SOC = 4, 0.99   # max_soc, kappa_soc
KAPPA_RESTO = 0.9  # kappa_resto: restoration ends once the violation is below this fraction of its start
RESTO_ARMIJO, RESTO_MIN_STEP = 1e-4, 1e-10  # the restoration's sufficient decrease of theta, shortest step
# Ipopt's acceptable point: the scaled optimality error within acceptable_tol and the unscaled
# residuals within their acceptable_* bounds, acceptable_iter iterations running or where the line
# search and the restoration find no step (acceptable_tol, _iter, _dual_inf_tol,
# _constr_viol_tol, _compl_inf_tol)
ACCEPTABLE_TOL, ACCEPTABLE_ITER = 1e-6, 15
# iterative refinement of the Newton step where mean states are bounded (their barrier Hessian,
# up to mu / s^2, enters the recursion's value matrices and costs it digits near a bound): while
# the step's KKT residual exceeds REFINE_FRACTION * tol, at most REFINE_STEPS corrections, each
# the same recursion with the residual as its right-hand side (Ipopt refines its LDL' likewise)
REFINE_FRACTION, REFINE_STEPS = 0.1, 2
ACCEPTABLE_DUAL_INF, ACCEPTABLE_CONSTR_VIOL, ACCEPTABLE_COMPL_INF = 1e10, 1e-2, 1e-2



def bounded_start(lbx: np.ndarray, ubx: np.ndarray, nZ: int) -> int:
    """Where the entries of x that may have bounds begin: nZ (the controls) unless a state is
    bounded, then 0 (every entry; those without a bound get no barrier term)."""
    states = np.any(np.isfinite(lbx[:nZ])) or np.any(np.isfinite(ubx[:nZ]))
    return 0 if states else nZ


def helper_functions(lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray, nZ: int, m: int, N: int,
                     jac_sparsity: ca.Sparsity) -> dict:
    """The vector algebra of one interior-point iteration as compiled functions, so that the
    Python loop only passes buffers and scalars between compiled calls (numpy <-> DM conversions
    of the 1,200-vectors cost ~0.1 ms each, a tenth of an iteration). MX, not SX: MX vector
    operations become loops in C, SX ones straight-line code that took gcc 60 s to compile.
    Bounds are constants; an infinite bound has mask 0 and slack 1 (no barrier term). The bounded
    entries are x[start:] (bounded_start): the controls, or every entry where a state is bounded;
    the barrier Hessian of the controls goes to the step as sigma, that of the states (sigma_z)
    onto the Hessian's diagonal (RiccatiIPM)."""
    nw, ng = lbx.size, lbg.size
    start = bounded_start(lbx, ubx, nZ)
    nU = nw - start
    lb, ub = np.asarray(lbx[start:], float), np.asarray(ubx[start:], float)
    mLn, mUn = np.isfinite(lb).astype(float), np.isfinite(ub).astype(float)
    mL, mU = ca.DM(mLn), ca.DM(mUn)
    lbf, ubf = ca.DM(np.where(mLn > 0, lb, 0.0)), ca.DM(np.where(mUn > 0, ub, 0.0))
    lbg_c = ca.DM(np.asarray(lbg, float))
    inf = ca.inf
    x, dx, grad = ca.MX.sym("x", nw), ca.MX.sym("dx", nw), ca.MX.sym("grad", nw)
    g, lam, dcs = ca.MX.sym("g", ng), ca.MX.sym("lam", ng), ca.MX.sym("dcs", ng)
    J = ca.MX.sym("J", jac_sparsity)
    zL, zU, dzL, dzU = (ca.MX.sym(k, nU) for k in ("zL", "zU", "dzL", "dzU"))
    f, mu, tau, a_z = (ca.MX.sym(k) for k in ("f", "mu", "tau", "a_z"))

    def slacks(xx):
        u = xx[start:]
        return mL * (u - lbf) + (1 - mL), mU * (ubf - u) + (1 - mU)

    def barrier(ff, sL, sU, mu_):
        return ff - mu_ * (ca.sum1(mL * ca.log(sL)) + ca.sum1(mU * ca.log(sU)))

    def fmin(v, mask):
        return ca.mmin(ca.vertcat(inf, ca.if_else(mask, v, inf)))

    def fmax(v, mask):
        return ca.mmax(ca.vertcat(-inf, ca.if_else(mask, v, -inf)))

    def frac(s_, ds, mask):
        """Largest step in (0, 1] keeping s + a ds >= (1 - tau) s where mask (fraction to boundary)."""
        return ca.mmin(ca.vertcat(1, ca.if_else(mask * (ds < 0), -tau * s_ / ds, 1)))

    sL, sU = slacks(x)
    c = g - lbg_c
    cs = dcs * c  # the constraints as Ipopt's scaled problem has them (dcs: its row scaling)
    lam_x = ca.densify(ca.vertcat(ca.MX(start, 1), zU - zL))  # nlpsol's sign: + on an active upper bound
    dual = grad + ca.mtimes(J.T, lam) + lam_x
    cL, cU = mL * sL * zL, mU * sU * zU
    comp = ca.vertcat(cL, cU)
    mask2 = ca.vertcat(mL, mU)
    kkt = ca.Function("ipm_kkt", [x, grad, J, g, lam, zL, zU, dcs], [
        ca.mmax(ca.fabs(cs)), ca.mmax(ca.fabs(dual)), ca.sum1(ca.fabs(cs)), fmin(comp, mask2),
        fmax(comp, mask2), ca.sum1(ca.fabs(lam / dcs)), ca.sum1(zL) + ca.sum1(zU), ca.sum1(comp),
        ca.mmax(ca.fabs(c)), c, lam_x], ["x", "grad", "J", "g", "lam", "zL", "zU", "dcs"],
        ["primal_inf", "dual_inf", "theta", "comp_min", "comp_max", "sum_lam", "sum_z", "comp_sum",
         "primal_inf_unscaled", "c", "lam_x"])
    gb = grad + ca.vertcat(ca.MX(start, 1), -mL * mu / sL + mU * mu / sU)  # barrier gradient
    sig_all = mL * zL / sL + mU * zU / sU                                  # eq. 13: z / s
    sigma = ca.reshape(sig_all[nZ - start:], m, N)
    rhs = ca.Function("ipm_rhs", [x, f, grad, zL, zU, mu], [gb, sigma, barrier(f, sL, sU, mu),
                                                             sig_all[:nZ - start]],
                      ["x", "f", "grad", "zL", "zU", "mu"], ["gb", "sigma", "phi", "sigma_z"])
    du = dx[start:]
    dzL_e = mL * (mu / sL - zL - zL / sL * du)
    dzU_e = mU * (mu / sU - zU + zU / sU * du)
    dirs = ca.Function("ipm_dirs", [x, dx, zL, zU, mu, tau, grad], [
        dzL_e, dzU_e, ca.fmin(frac(sL, du, mL), frac(sU, -du, mU)),
        ca.fmin(frac(zL, dzL_e, mL), frac(zU, dzU_e, mU)), ca.dot(gb, dx),
        ca.mmax(ca.fabs(dx) / (1 + ca.fabs(x)))],
        ["x", "dx", "zL", "zU", "mu", "tau", "grad"], ["dzL", "dzU", "a_max", "a_z", "dphi", "rel_step"])
    merit = ca.Function("ipm_merit", [x, f, g, mu, dcs], [
        ca.sum1(ca.fabs(cs)), barrier(f, sL, sU, mu), ca.fmin(fmin(sL, mL), fmin(sU, mU))],
        ["x", "f", "g", "mu", "dcs"], ["theta", "phi", "min_slack"])
    # accepted step: multipliers updated and kept within kappa_sigma of mu / s (eq. 16)
    zLn, zUn = zL + a_z * dzL, zU + a_z * dzU
    zLn = mL * ca.fmin(ca.fmax(zLn, mu / (KAPPA_SIGMA * sL)), KAPPA_SIGMA * mu / sL)
    zUn = mU * ca.fmin(ca.fmax(zUn, mu / (KAPPA_SIGMA * sU)), KAPPA_SIGMA * mu / sU)
    accept = ca.Function("ipm_accept", [x, zL, zU, dzL, dzU, a_z, mu], [zLn, zUn],
                         ["x", "zL", "zU", "dzL", "dzU", "a_z", "mu"], ["zL_next", "zU_next"])
    return {"ipm_kkt": kkt, "ipm_rhs": rhs, "ipm_dirs": dirs, "ipm_merit": merit,
            "ipm_accept": accept}


class _RestorationFailed(Exception):
    """The feasibility restoration gave up (its message says why)."""


@dataclass
class IPMResult(KKTPoint):
    """The interior-point result (lam_x = z_U - z_L, unscaled residuals), with the final
    complementarity and barrier parameter, status ('converged' or 'timeout'), how many times
    the Hessian was regularised and how many times feasibility was restored."""

    compl_inf: float
    mu: float
    status: str  # 'converged', 'acceptable' (Ipopt's acceptable point) or 'timeout'
    regularisations: int
    restorations: int = 0  # how many times feasibility was restored


class RiccatiIPM:
    """Cold solves of a structured multiple-shooting NLP (only control bounds, equality g).

    fns: the compiled ``nlp`` ((x, p) -> (f, g)), ``grad_f``, ``jac_g``, ``hess_lag`` (nlpsol
    signatures), the ``step`` function of :func:`core.newton.step_function` and those of
    :func:`helper_functions`. :meth:`solve` returns None (``failure`` says why) where the
    feasibility restoration stalls, when the iteration limit is hit or the Hessian cannot be made
    positive definite on the controls; the caller then runs Ipopt. Every array lives in a
    buffer bound to the compiled calls once (one solve at a time: not thread-safe).
    """

    def __init__(self, fns: dict, lbx: np.ndarray, ubx: np.ndarray, nZ: int, m: int, N: int,
                 tol: float = 1e-8, max_iter: int = 200, max_wall_time: float = float("inf"),
                 mu_init: float = 0.1, barrier_tol_factor: float = KAPPA_EPS,
                 mu_linear_decrease_factor: float = KAPPA_MU,
                 mu_superlinear_decrease_power: float = THETA_MU, lbg: Optional[np.ndarray] = None,
                 max_soc: int = MAX_SOC, nlp_scaling_method: str = "gradient-based",
                 nlp_scaling_max_gradient: float = SCALING_MAX_GRADIENT,
                 nlp_scaling_min_value: float = SCALING_MIN_VALUE, obj_scaling_factor: float = 1.0,
                 constr_viol_tol: float = CONSTR_VIOL_TOL, dual_inf_tol: float = DUAL_INF_TOL,
                 compl_inf_tol: float = COMPL_INF_TOL, theta_max_fact: float = THETA_MAX_FACT,
                 acceptable_tol: float = ACCEPTABLE_TOL, acceptable_iter: float = ACCEPTABLE_ITER,
                 acceptable_dual_inf_tol: float = ACCEPTABLE_DUAL_INF,
                 acceptable_constr_viol_tol: float = ACCEPTABLE_CONSTR_VIOL,
                 acceptable_compl_inf_tol: float = ACCEPTABLE_COMPL_INF) -> None:
        """The barrier, scaling and termination options are Ipopt's of the same names (and
        defaults). lbg: the constraints' bounds (all equalities), for the second-order corrections
        (max_soc of them; none without lbg).

        nlp_scaling_method ``gradient-based`` (Ipopt's default) or ``none``: as Ipopt, the solve
        works on the problem scaled at the starting point, the objective by df = min(1,
        max_gradient / max |grad f|) (times obj_scaling_factor) and, when a constraint's gradient
        is larger than max_gradient, every constraint by its own such factor (at least min_value).
        The iterates run on df f (the multipliers in its units); the row scaling changes only the
        measures (the filter's constraint violation, the optimality error, the multipliers'
        size), not the Newton step, which does not depend on it. tol then applies to the scaled
        problem, and the absolute criteria (constr_viol_tol, dual_inf_tol, compl_inf_tol) to the
        unscaled one; results are unscaled."""
        if nlp_scaling_method not in ("gradient-based", "none"):
            raise ValueError(f"nlp_scaling_method {nlp_scaling_method!r}: the Riccati IPM follows "
                             "'gradient-based' and 'none'")
        self.scaling = nlp_scaling_method
        self.max_gradient, self.min_scale = float(nlp_scaling_max_gradient), float(nlp_scaling_min_value)
        self.obj_factor = float(obj_scaling_factor)
        self.theta_max_fact = float(theta_max_fact)
        self.abs_tols = (float(constr_viol_tol), float(dual_inf_tol), float(compl_inf_tol))
        # Ipopt's acceptable point (acceptable_iter 0: none): tol, then the unscaled residuals
        self.acceptable = (float(acceptable_tol), float(acceptable_constr_viol_tol),
                           float(acceptable_dual_inf_tol), float(acceptable_compl_inf_tol))
        self.acceptable_iter = int(acceptable_iter)
        self.nZ, self.m, self.N = nZ, m, N
        self.tol, self.max_iter, self.max_wall_time, self.mu_init = tol, max_iter, max_wall_time, mu_init
        self.kappa_eps, self.kappa_mu = barrier_tol_factor, mu_linear_decrease_factor
        self.theta_mu = mu_superlinear_decrease_power
        # the bounded entries x[b0:] (bounded_start): the controls, or all where states are bounded
        self.b0 = b0 = bounded_start(np.asarray(lbx, float), np.asarray(ubx, float), nZ)
        self.lb, self.ub = np.asarray(lbx[b0:], float), np.asarray(ubx[b0:], float)
        self.fl, self.fu = np.isfinite(self.lb), np.isfinite(self.ub)
        self.ncomp = int(self.fl.sum() + self.fu.sum())
        nlp = fns["nlp"]
        nw, ng, npar = nlp.nnz_in(0), nlp.nnz_out(1), nlp.nnz_in(1)
        nB, nU = nw - b0, nw - nZ
        self.ng = ng
        z = np.zeros
        b = self.buf = {k: z(n) for k, n in dict(
            x=nw, xt=nw, p=npar, f=1, g=ng, ft=1, gt=ng, J=fns["jac_g"].nnz_out(1), grad=nw,
            H=fns["hess_lag"].nnz_out(0), one=1, lam=ng, zL=nB, zU=nB, zL2=nB, zU2=nB, lam_x=nw,
            c=ng, mu=1, gb=nw, sigma=nU, phi=1, ones=nU, delta=1, dx=nw, lam_new=ng,
            tau=1, dzL=nB, dzU=nB, a_max=1, a_z=1, dphi=1, rel=1, theta_t=1, phi_t=1, smin=1,
            a_z_in=1, nneg=1, minabs=1, S=fns["step"].nnz_out(6), H0=fns["hess_lag"].nnz_out(0), c0=ng, sigma0=nU, one_d=1, gls=nw,
            delta_c=1, zero=1, c_soc=ng, dx_soc=nw, lam_soc=ng, dzL_s=nB, dzU_s=nB, a_max_s=1,
            sigma_z=nZ - b0, Hb=fns["hess_lag"].nnz_out(0), H0b=fns["hess_lag"].nnz_out(0),
            a_z_s=1, dphi_s=1, rel_s=1, dcs=ng).items()}
        self.lbg = None if lbg is None else np.asarray(lbg, float).reshape(-1)
        self.max_soc = int(max_soc) if self.lbg is not None else 0
        b["one_d"][0] = 1.0
        b["one"][0] = 1.0  # the Hessian's objective factor: df
        b["dcs"][:] = 1.0
        self.df = 1.0
        self._lbg0 = np.zeros(ng) if self.lbg is None else self.lbg
        for k, n in (("gb_r", nw), ("c_r", ng), ("sigma_r", nU), ("delta_r", 1), ("delta_c_r", 1),
                     ("dx_r", nw), ("S_r", fns["step"].nnz_out(6))):
            b[k] = z(n)
        jrows = np.asarray(fns["jac_g"].sparsity_out(1).get_triplet()[0], dtype=np.intp)
        self._jac_rows = jrows  # the row of each Jacobian non-zero
        b["ones"][:] = 1.0
        self._kkt_out = [z(1) for _ in range(9)]
        B = lambda k, ins, outs: bind(fns[k], [b[i] for i in ins], [b[o] if o else None for o in outs])  # noqa: E731
        self._nlp_x = B("nlp", ["x", "p"], ["f", "g"])
        self._nlp_t = B("nlp", ["xt", "p"], ["ft", "gt"])
        self._jac = B("jac_g", ["x", "p"], ["g", "J"])
        self._grad = B("grad_f", ["x", "p"], ["f", "grad"])
        # the same without f and g, which the line search has just evaluated at the accepted point
        self._jac_only = B("jac_g", ["x", "p"], [None, "J"])
        self._grad_only = B("grad_f", ["x", "p"], [None, "grad"])
        self._hess = B("hess_lag", ["x", "p", "one", "lam"], ["H"])
        self._kkt = bind(fns["ipm_kkt"], [b[k] for k in ("x", "grad", "J", "g", "lam", "zL", "zU", "dcs")],
                         self._kkt_out + [b["c"], b["lam_x"]])
        self._rhs = B("ipm_rhs", ["x", "f", "grad", "zL", "zU", "mu"], ["gb", "sigma", "phi", "sigma_z"])
        # bounded mean states: their barrier Hessian sigma_z on the Hessian's diagonal (Hb = H +
        # diag sigma_z at those entries; H0b likewise in the restoration); the step reads Hb, H0b
        zb = np.flatnonzero(np.isfinite(self.lb[:nZ - b0]) | np.isfinite(self.ub[:nZ - b0])) if b0 == 0 \
            else np.zeros(0, int)
        hr, hc = (np.asarray(v, int) for v in fns["hess_lag"].sparsity_out(0).get_triplet())
        at = {int(r): k for k, (r, c) in enumerate(zip(hr, hc)) if r == c}
        missing = [int(j) for j in zb if int(j) not in at]
        if missing:
            raise ValueError(f"the Hessian has no diagonal entry for the bounded state x[{missing[0]}]")
        self._zb, self._hdiag = zb, np.array([at[int(j)] for j in zb], dtype=np.intp)
        hb, h0b = ("Hb", "H0b") if zb.size else ("H", "H0")
        if zb.size:  # the KKT residual of a step, for its iterative refinement (_refine)
            jr, jc = (np.asarray(v, dtype=np.intp) for v in fns["jac_g"].sparsity_out(1).get_triplet())
            self._kkt_index = (hr.astype(np.intp), hc.astype(np.intp), hr != hc, jr, jc)
            for k, n in (("r1", nw), ("r2", ng), ("dx_ref", nw), ("lam_ref", ng)):
                b[k] = z(n)
            self._step_ref = B("step", ["J", hb, "r1", "r2", "ones", "sigma", "delta", "delta_c"],
                               ["dx_ref", "lam_ref", None, None, None, None, None])
        self._step = B("step", ["J", hb, "gb", "c", "ones", "sigma", "delta", "delta_c"],
                       ["dx", "lam_new", None, None, "nneg", "minabs", "S"])
        self.nT = fns["step"].size1_out(6)
        self._dirs = B("ipm_dirs", ["x", "dx", "zL", "zU", "mu", "tau", "grad"],
                       ["dzL", "dzU", "a_max", "a_z", "dphi", "rel"])
        self._merit_x = B("ipm_merit", ["x", "f", "g", "mu", "dcs"], ["theta_t", "phi_t", "smin"])
        self._merit_t = B("ipm_merit", ["xt", "ft", "gt", "mu", "dcs"], ["theta_t", "phi_t", "smin"])
        # least-squares multipliers: the LQ step of min 1/2 |dx|^2 + (grad f - z)' dx, J dx = 0
        self._ls = B("step", ["J", "H0", "gls", "c0", "ones", "sigma0", "one_d", "zero"],
                     [None, "lam_new", None, None, None, None, None])
        # second-order corrections: the same KKT matrix, the constraint residual corrected
        self._step_soc = B("step", ["J", hb, "gb", "c_soc", "ones", "sigma", "delta", "delta_c"],
                           ["dx_soc", "lam_soc", None, None, None, None, None])
        self._dirs_soc = B("ipm_dirs", ["x", "dx_soc", "zL", "zU", "mu", "tau", "grad"],
                           ["dzL_s", "dzU_s", "a_max_s", "a_z_s", "dphi_s", "rel_s"])
        # feasibility restoration: the step of min zeta/2 |x + dx - x_R|^2 - mu sum log(s) subject
        # to the linearised constraints (the Hessian's buffer H0 stays zero)
        self._step_r = B("step", ["J", h0b, "gb_r", "c_r", "ones", "sigma_r", "delta_r", "delta_c_r"],
                         ["dx_r", None, None, None, None, None, "S_r"])
        self._accept = B("ipm_accept", ["x", "zL", "zU", "dzL", "dzU", "a_z_in", "mu"], ["zL2", "zU2"])
        # set to a list to record per iteration (it, mu, theta, phi, dual_inf, alpha, alpha_max,
        # alpha_z, delta_w, f-type step, max |alpha dx|)
        self.trace: Optional[list] = None
        self.failure = ""  # why the last solve returned None (one sentence), "" after a result

    def _kkt_residual(self) -> float:
        """The Newton step's KKT residual into r1, r2 (r1 = (H + Sigma + delta I) dx + J' lam +
        gb, r2 = J dx + c - delta_c lam on the terminal rows): its largest entry."""
        b = self.buf
        hr, hc, off, jr, jc = self._kkt_index
        H, J, dx, lam = b["Hb"], b["J"], b["dx"], b["lam_new"]
        nw, ng, nZ = dx.size, lam.size, self.nZ
        r1, r2 = b["r1"], b["r2"]
        r1[:] = np.bincount(hr, H * dx[hc], minlength=nw)
        r1 += np.bincount(hc[off], H[off] * dx[hr[off]], minlength=nw)
        r1[nZ:] += b["sigma"] * dx[nZ:]
        r1 += b["delta"][0] * dx
        r1 += np.bincount(jc, J * lam[jr], minlength=nw)
        r1 += b["gb"]
        r2[:] = np.bincount(jr, J * dx[jc], minlength=ng)
        r2 += b["c"]
        if self.nT and b["delta_c"][0]:
            r2[ng - self.nT:] -= b["delta_c"][0] * lam[ng - self.nT:]
        return max(float(np.max(np.abs(r1), initial=0.0)), float(np.max(np.abs(r2), initial=0.0)))

    def _refine(self) -> None:
        """Iterative refinement of the step in dx, lam_new (REFINE_STEPS at most): each
        correction solves the same KKT system for minus its residual, kept while it shrinks."""
        b = self.buf
        res = self._kkt_residual()
        for _ in range(REFINE_STEPS):
            if not (res > REFINE_FRACTION * self.tol):
                return
            dx0, lam0 = b["dx"].copy(), b["lam_new"].copy()
            self._step_ref()
            b["dx"] += b["dx_ref"]
            b["lam_new"] += b["lam_ref"]
            new = self._kkt_residual()
            if not new < res:  # no better: the step as it was
                b["dx"][:], b["lam_new"][:] = dx0, lam0
                return
            res = new

    def _inertia_ok(self) -> bool:
        """Whether the step's KKT matrix has Ipopt's wanted inertia (n positive, m negative
        eigenvalues): the Riccati recursion is a block LDL' of the reduced Hessian R in the
        controls, the terminal constraints add their Schur complement S = -C R^-1 C' (Haynsworth),
        so S must have as many positive eigenvalues as R has negative pivots, and none zero."""
        b = self.buf
        nneg, minabs = b["nneg"][0], b["minabs"][0]
        if not (np.isfinite(minabs) and minabs > 1e-14 and np.all(np.isfinite(b["dx"]))):
            return False
        if self.nT == 0:
            return nneg == 0
        if nneg == 0:  # the usual case: S must be negative definite (a Cholesky test, ~5 us)
            return self._schur_negative(b["S"])
        S = b["S"].reshape(self.nT, self.nT)
        ev = np.linalg.eigvalsh(0.5 * (S + S.T))
        if np.min(np.abs(ev)) <= 1e-12 * max(1.0, np.max(np.abs(ev))):
            return False
        return int(np.sum(ev > 0)) == int(round(nneg))

    def _constraints_singular(self) -> bool:
        """Whether the terminal constraints' Schur complement S has a (numerically) zero
        eigenvalue: their Jacobian has lost rank (e.g. two constraints on one quantity), which
        delta_w cannot fix and Ipopt's delta_c does."""
        if self.nT == 0:
            return False
        S = self.buf["S"].reshape(self.nT, self.nT)
        if not np.all(np.isfinite(S)):
            return False
        ev = np.abs(np.linalg.eigvalsh(0.5 * (S + S.T)))
        return bool(ev.min() <= 1e-10 * max(1.0, ev.max()))

    def _second_order_correction(self, alpha: float, judge, theta_trial: float):
        """Ipopt's second-order corrections (Wachter & Biegler 2006, A-5.5 to A-5.9) after the full
        trial step alpha was rejected with no less constraint violation: steps with the same KKT
        matrix whose constraint residual is alpha c(x) + c(x_trial), accumulated, at most max_soc,
        given up once one does not reduce the violation by kappa_soc. On success the trial point is
        in xt, its multipliers' steps in lam_new, dzL, dzU; returns (step, alpha_z, f-type)."""
        b = self.buf
        c_soc = b["c_soc"]
        np.multiply(b["c"], alpha, out=c_soc)
        c_soc += b["gt"] - self.lbg
        theta_old = theta_trial
        for _ in range(self.max_soc):
            self._step_soc()
            self._dirs_soc()
            a_soc = float(b["a_max_s"][0])
            if not (np.isfinite(a_soc) and np.all(np.isfinite(b["dx_soc"]))):
                return None
            np.multiply(b["dx_soc"], a_soc, out=b["xt"])
            b["xt"] += b["x"]
            self._eval_t()
            self._merit_t()
            accepted, f_type, theta_t = judge(alpha)
            if accepted:
                b["lam_new"][:] = b["lam_soc"]
                b["dzL"][:], b["dzU"][:] = b["dzL_s"], b["dzU_s"]
                return a_soc, float(b["a_z_s"][0]), f_type
            if not theta_t <= KAPPA_SOC * theta_old:
                return None
            theta_old = theta_t
            c_soc *= a_soc
            c_soc += b["gt"] - self.lbg
        return None

    def _scale(self) -> None:
        """Ipopt's scaling of the problem at the current x (the starting point): df, and the
        constraint rows' factors dcs (all 1 unless a constraint gradient exceeds max_gradient)."""
        b = self.buf
        df, b["dcs"][:] = self.obj_factor, 1.0
        if self.scaling == "gradient-based":
            self._jac()
            self._grad()
            gmax = float(np.max(np.abs(b["grad"]), initial=0.0))
            if gmax > self.max_gradient:
                df *= max(self.max_gradient / gmax, self.min_scale)
            rowmax = np.zeros(self.ng)
            np.maximum.at(rowmax, self._jac_rows, np.abs(b["J"]))
            if np.max(rowmax, initial=0.0) > self.max_gradient:
                b["dcs"][:] = np.clip(self.max_gradient / np.maximum(rowmax, 1e-300), self.min_scale, 1.0)
        if not (np.isfinite(df) and np.all(np.isfinite(b["dcs"]))):
            raise RuntimeError("the objective's or the constraints' gradient is not finite at the start")
        self.df = df
        b["one"][0] = df

    def _eval_x(self) -> None:
        """f and g at x (f scaled)."""
        self._nlp_x()
        if self.df != 1.0:
            self.buf["f"] *= self.df

    def _eval_t(self) -> None:
        """f and g at the trial point xt (f scaled)."""
        self._nlp_t()
        if self.df != 1.0:
            self.buf["ft"] *= self.df

    def _eval_grad(self) -> None:
        """f and its gradient at x (both scaled)."""
        self._grad()
        if self.df != 1.0:
            self.buf["f"] *= self.df
            self.buf["grad"] *= self.df

    def _derivatives_at_trial(self) -> None:
        """At x = the accepted trial point: f and g from the trial's evaluation, then J and the
        gradient (scaled) alone."""
        b = self.buf
        b["f"][:] = b["ft"]
        b["g"][:] = b["gt"]
        self._jac_only()
        self._grad_only()
        if self.df != 1.0:
            b["grad"] *= self.df

    def _push(self, u: np.ndarray, push: float = BOUND_PUSH) -> np.ndarray:
        """Ipopt's initial point: strictly inside the bounds (bound_push, bound_frac)."""
        lb, ub = np.where(self.fl, self.lb, -np.inf), np.where(self.fu, self.ub, np.inf)
        width = np.where(self.fl & self.fu, ub - lb, np.inf)
        frac = min(BOUND_FRAC, push)
        pl = np.minimum(push * np.maximum(1.0, np.abs(np.where(self.fl, lb, 0))), frac * width)
        pu = np.minimum(push * np.maximum(1.0, np.abs(np.where(self.fu, ub, 0))), frac * width)
        u = np.where(self.fl, np.maximum(u, lb + pl), u)
        return np.where(self.fu, np.minimum(u, ub - pu), u)

    def _restore(self, it: int, mu: float, filt: list, theta_max: float, t_end: float,
                 progress: Optional[Callable[[int, float, float], None]]) -> int:
        """Feasibility restoration, entered where the filter line search finds no acceptable step
        (Wachter & Biegler 2006, Section 3.3, with a Gauss-Newton restoration in place of Ipopt's
        slack-augmented interior-point one: any method that reduces theta may restore, Section
        2.3). From x_R = x, each step is the point nearest x_R (weight zeta = sqrt(mu), and the
        barrier -mu log(s) on the control bounds) on the linearised constraints: the same Riccati
        recursion with the Lagrangian's Hessian replaced by zeta I, so an iteration needs the
        Jacobian but no second derivatives. Its line search asks only that the constraint
        violation theta = |c|_1 decrease (Armijo) inside the bounds (fraction to the boundary).
        It ends as Ipopt's does: once theta <= kappa_resto theta(x_R) at a point the filter
        accepts; the bound multipliers are then reset to mu / s (the constraint multipliers
        are re-initialised by the caller). Returns the iteration count; raises _RestorationFailed
        with the reason (no decrease: a point of locally minimal infeasibility; the iteration
        limit; the deadline)."""
        b = self.buf
        x, xt, b0, nz_b = b["x"], b["xt"], self.b0, self.nZ - self.b0
        lb, ub, fl, fu = self.lb, self.ub, self.fl, self.fu
        xR = x.copy()
        self._nlp_x()
        theta_R = float(np.sum(np.abs(b["dcs"] * (b["g"] - self._lbg0))))
        viol_R = float(np.max(np.abs(b["g"] - self._lbg0), initial=0.0))  # max |c|, as reported
        mu_main, mu = mu, max(mu, viol_R)  # Ipopt's restoration barrier: far from feasible, far from the bounds
        start = it
        while True:
            if it >= self.max_iter:
                self._nlp_x()
                raise _RestorationFailed(
                    f"the iteration limit {self.max_iter} came during feasibility restoration (constraint "
                    f"violation {viol_R:.2e} -> {np.max(np.abs(b['g'] - self._lbg0), initial=0.0):.2e})")
            if time.perf_counter() > t_end:
                raise _RestorationFailed("the deadline came during feasibility restoration")
            self._jac()
            c_r = b["c_r"]
            np.subtract(b["g"], self._lbg0, out=c_r)
            theta = float(np.sum(np.abs(b["dcs"] * c_r)))
            viol = float(np.max(np.abs(c_r), initial=0.0))
            if progress is not None:
                progress(it, viol, float("nan"))
            mu = max(mu_main, min(mu, viol))  # the barrier and the proximity weight shrink with theta
            zeta = float(np.sqrt(mu))
            tau = max(TAU_MIN, 1.0 - mu)
            b["delta_r"][0] = zeta
            u = x[b0:]
            sL, sU = np.where(fl, u - lb, 1.0), np.where(fu, ub - u, 1.0)
            gb = b["gb_r"]
            np.subtract(x, xR, out=gb)
            gb *= zeta
            gb[b0:] += np.where(fl, -mu / sL, 0.0) + np.where(fu, mu / sU, 0.0)
            sig = np.where(fl, mu / sL ** 2, 0.0) + np.where(fu, mu / sU ** 2, 0.0)
            b["sigma_r"][:] = sig[nz_b:]
            if self._zb.size:
                b["H0b"][self._hdiag] = sig[self._zb]
            b["delta_c_r"][0] = 0.0
            self._step_r()
            if self.nT and not self._schur_negative(b["S_r"]):  # dependent constraints: Ipopt's delta_c
                b["delta_c_r"][0] = DELTA_C * mu ** KAPPA_C
                self._step_r()
            dx = b["dx_r"]
            if not np.all(np.isfinite(dx)):
                raise _RestorationFailed(f"the restoration step is not finite at iteration {it}")
            du = dx[b0:]
            with np.errstate(divide="ignore", invalid="ignore"):
                lim = np.concatenate([np.where(fl & (du < 0), -tau * sL / du, np.inf),
                                      np.where(fu & (du > 0), tau * sU / du, np.inf)])
            alpha = min(1.0, float(np.min(lim, initial=np.inf)))
            while True:
                np.multiply(dx, alpha, out=xt)
                xt += x
                self._eval_t()
                self._merit_t()
                # phi_t: the main problem's barrier objective (buf mu stays the main one), as the filter's
                theta_t, phi_t, smin = (float(b[k][0]) for k in ("theta_t", "phi_t", "smin"))
                if smin > 0 and np.isfinite(theta_t) and np.isfinite(phi_t) \
                        and theta_t <= (1.0 - RESTO_ARMIJO * alpha) * theta:
                    break
                alpha *= 0.5
                if alpha < RESTO_MIN_STEP:
                    raise _RestorationFailed(
                        f"feasibility restoration stalled after {it - start} iterations: no step reduces "
                        f"the constraint violation {viol:.2e} ({viol_R:.2e} when it began), a point of "
                        "locally least infeasibility: the constraints (e.g. the target) may not be "
                        "reachable")
            if self.trace is not None:
                self.trace.append((it, mu, theta, float("nan"), float("nan"), alpha, alpha, float("nan"),
                                   zeta, "restoration", float(np.max(np.abs(xt - x)))))
            x[:] = xt
            it += 1
            if theta_t <= KAPPA_RESTO * theta_R and theta_t <= theta_max \
                    and not any(theta_t >= th and phi_t >= ph for th, ph in filt):
                u = x[b0:]
                b["zL"][:] = np.where(fl, mu_main / np.where(fl, u - lb, 1.0), 0.0)
                b["zU"][:] = np.where(fu, mu_main / np.where(fu, ub - u, 1.0), 0.0)
                return it

    @staticmethod
    def _schur_negative(S_flat: np.ndarray) -> bool:
        """Whether the terminal constraints' Schur complement is negative definite (a Cholesky test)."""
        n = int(round(np.sqrt(S_flat.size)))
        S = S_flat.reshape(n, n)
        if not np.all(np.isfinite(S)):
            return False
        try:
            np.linalg.cholesky(-0.5 * (S + S.T))
            return True
        except np.linalg.LinAlgError:
            return False

    def solve(self, x0: np.ndarray, p: np.ndarray, lam_g: Optional[np.ndarray] = None,
              lam_x: Optional[np.ndarray] = None, mu_init: Optional[float] = None,
              bound_push: float = BOUND_PUSH, t_end: Optional[float] = None,
              progress: Optional[Callable[[int, float, float], None]] = None) -> Optional[IPMResult]:
        """Solve from the primal guess x0 (nw) for the parameter vector p. A warm start also gives
        the multipliers of a nearby solution (lam_g; lam_x with nlpsol's signs: its bound
        multipliers, kept at least mu_init), a small mu_init and bound_push (Ipopt's
        warm_start_init_point, with warm_start_bound_push = bound_push). t_end: a
        time.perf_counter() deadline before max_wall_time (the iterate then has status 'timeout').
        progress(iteration, primal_inf, dual_inf): called at each iterate (it may raise, e.g.
        errors.Cancelled, to stop the solve)."""
        b = self.buf
        nZ, ncomp, ng = self.nZ, self.ncomp, self.ng
        t_end = min(time.perf_counter() + self.max_wall_time, float("inf") if t_end is None else t_end)
        x, xt, lam, zL, zU, dx, lam_new = b["x"], b["xt"], b["lam"], b["zL"], b["zU"], b["dx"], b["lam_new"]
        mu = self.mu_init if mu_init is None else float(mu_init)
        x[:] = x0
        b["p"][:] = p
        self._scale()  # at the starting point, as Ipopt
        df, dcs = self.df, b["dcs"]
        b0 = self.b0
        x[b0:] = self._push(x[b0:], bound_push)
        if lam_x is None:
            zL[:] = self.fl  # bound_mult_init_val = 1
            zU[:] = self.fu
        else:
            lu = df * np.asarray(lam_x, float)[b0:]
            zL[:] = np.where(self.fl, np.maximum(-lu, mu), 0.0)
            zU[:] = np.where(self.fu, np.maximum(lu, mu), 0.0)
        lam[:] = 0.0 if lam_g is None else df * np.asarray(lam_g, float)
        b["mu"][0] = mu
        self._eval_x()
        self._merit_x()
        theta0 = float(b["theta_t"][0])
        theta_max, theta_min = self.theta_max_fact * max(1.0, theta0), 1e-4 * max(1.0, theta0)
        filt: list[tuple[float, float]] = []
        delta_last, n_reg, it, n_resto, reset_lam, n_acc = 0.0, 0, 0, 0, False, 0
        ko = self._kkt_out
        tol_p, tol_d, tol_c = self.abs_tols
        at_trial = False  # x is the line search's accepted trial point, f and g evaluated there
        while True:
            if at_trial:
                self._derivatives_at_trial()
            else:
                self._jac()
                self._eval_grad()
            at_trial = False
            if (it == 0 and lam_g is None) or reset_lam:  # Ipopt's initial multipliers (constr_mult_init_max = 1000)
                reset_lam = False
                lam[:] = 0.0
                gls = b["gls"]
                gls[:] = b["grad"]
                gls[b0:] += zU - zL
                self._ls()
                if np.all(np.isfinite(lam_new)) and \
                        np.max(np.abs(lam_new / dcs), initial=0.0) <= CONSTR_MULT_INIT_MAX:
                    lam[:] = lam_new
            self._kkt()
            primal_inf, dual_inf, theta, cmin, cmax, sum_lam, sum_z, _, primal_u = (float(v[0]) for v in ko)
            # Ipopt's scaled optimality error (Wachter & Biegler 2006, eq. 5)
            s_d = max(S_MAX, (sum_lam + sum_z) / (ng + ncomp)) / S_MAX
            s_c = max(S_MAX, sum_z / max(ncomp, 1)) / S_MAX

            def err(mu_):
                comp = max(cmax - mu_, mu_ - cmin, 0.0)
                return max(dual_inf / s_d, primal_inf, comp / s_c), comp

            e0, compl_inf = err(0.0)
            dual_u, compl_u = dual_inf / df, compl_inf / df  # the unscaled problem's
            if progress is not None:
                progress(it, primal_u, dual_u)
            done = e0 <= self.tol and primal_u <= tol_p and dual_u <= tol_d and compl_u <= tol_c
            a_tol, a_p, a_d, a_c = self.acceptable
            acceptable = e0 <= a_tol and primal_u <= a_p and dual_u <= a_d and compl_u <= a_c
            n_acc = n_acc + 1 if acceptable else 0

            def result(status: str) -> IPMResult:
                self.failure = ""
                return IPMResult(x.copy(), lam / df, b["lam_x"] / df, it, primal_u, dual_u, compl_u,
                                 mu, status, n_reg, n_resto)

            if not done and self.acceptable_iter > 0 and n_acc >= self.acceptable_iter:
                return result("acceptable")  # acceptable for acceptable_iter iterations running
            if done or it >= self.max_iter or time.perf_counter() > t_end:
                if not done and it >= self.max_iter:
                    self.failure = (f"iteration limit {self.max_iter} (constraint violation {primal_u:.2e}, "
                                    f"dual infeasibility {dual_u:.2e})")
                    return None
                return result("converged" if done else "timeout")
            # monotone barrier update (eq. 7): possibly several times at one iterate
            mu_changed = False
            while err(mu)[0] <= self.kappa_eps * mu and mu > self.tol / 10:
                mu = max(self.tol / 10, min(self.kappa_mu * mu, mu ** self.theta_mu))
                mu_changed = True
            if mu_changed:
                filt = []  # the barrier objective changed
            b["mu"][0] = mu
            tau = max(TAU_MIN, 1.0 - mu)
            b["tau"][0] = tau
            self._hess()
            self._rhs()
            if self._zb.size:
                np.copyto(b["Hb"], b["H"])
                b["Hb"][self._hdiag] += b["sigma_z"][self._zb]
            phi = float(b["phi"][0])
            # inertia correction (Ipopt's delta_w schedule) until every reduced H_uu is PD; singular
            # terminal constraints first get Ipopt's delta_c = 1e-8 mu^0.25 (jacobian_regularization)
            delta = 0.0
            b["delta_c"][0] = 0.0
            while True:
                b["delta"][0] = delta
                self._step()
                if self._inertia_ok():
                    break
                if b["delta_c"][0] == 0.0 and self._constraints_singular():
                    b["delta_c"][0] = DELTA_C * mu ** KAPPA_C
                    n_reg += 1
                    continue
                n_reg += 1
                if delta == 0.0:
                    delta = DELTA_W0 if delta_last == 0.0 else max(DELTA_W_MIN, delta_last / 3)
                else:
                    delta *= 100.0 if delta_last == 0.0 else 8.0
                if delta > DELTA_W_MAX:
                    self.failure = (f"no inertia correction up to delta_w {DELTA_W_MAX:g} made the KKT "
                                    f"matrix's inertia right at iteration {it}")
                    return None
            if delta > 0:
                delta_last = delta
            if self._zb.size:
                self._refine()
            self._dirs()
            a_max, a_z, dphi, rel = (float(b[k][0]) for k in ("a_max", "a_z", "dphi", "rel"))
            if not (np.isfinite(dphi) and np.isfinite(rel)):
                self.failure = f"the Newton step is not finite at iteration {it}"
                return None
            # filter line search (Wachter & Biegler 2006, Section 2.3) with second-order corrections
            a_min = GAMMA_ALPHA * min(GAMMA_THETA, -GAMMA_PHI * theta / dphi if dphi < 0 else np.inf,
                                      DELTA * theta ** S_THETA / (-dphi) ** S_PHI if dphi < 0 else np.inf)
            tiny = rel < 10 * np.finfo(float).eps

            def judge(alpha_):
                """(accepted, f-type, theta) of the trial point in xt for the step length alpha_."""
                theta_t, phi_t, smin = float(b["theta_t"][0]), float(b["phi_t"][0]), float(b["smin"][0])
                ok = smin > 0 and np.isfinite(phi_t) and np.isfinite(theta_t)
                switching = dphi < 0 and alpha_ * (-dphi) ** S_PHI > DELTA * theta ** S_THETA
                f_type_ = switching and theta <= theta_min
                if ok and tiny:
                    return True, f_type_, theta_t
                if not ok or theta_t > theta_max or any(theta_t >= th and phi_t >= ph for th, ph in filt):
                    return False, f_type_, theta_t
                if f_type_:
                    return phi_t <= phi + ETA_PHI * alpha_ * dphi, f_type_, theta_t
                return (theta_t <= (1 - GAMMA_THETA) * theta or phi_t <= phi - GAMMA_PHI * theta), f_type_, theta_t

            alpha = a_max
            first = True
            while True:
                np.multiply(dx, alpha, out=xt)
                xt += x
                self._eval_t()
                self._merit_t()
                accepted, f_type, theta_t = judge(alpha)
                if accepted:
                    step = alpha
                    break
                if first and theta_t >= theta and self.max_soc:
                    soc = self._second_order_correction(alpha, judge, theta_t)
                    if soc is not None:
                        step, a_z, f_type = soc
                        break
                first = False
                alpha *= 0.5
                if alpha < a_min:
                    break
            if alpha < a_min:  # no acceptable step: restore feasibility (the filter keeps this point)
                filt.append(((1 - GAMMA_THETA) * theta, phi - GAMMA_PHI * theta))
                try:
                    it = self._restore(it, mu, filt, theta_max, t_end, progress)
                except _RestorationFailed as exc:
                    if acceptable:  # as Ipopt: no step from an acceptable point, which then stands
                        return result("acceptable")
                    self.failure = (f"line search: no acceptable step longer than {a_min:.1e} at iteration "
                                    f"{it} (constraint violation {primal_u:.2e}, dual infeasibility "
                                    f"{dual_u:.2e}), and {exc}")
                    return None
                n_resto += 1
                reset_lam = True
                continue
            if not f_type:
                filt.append(((1 - GAMMA_THETA) * theta, phi - GAMMA_PHI * theta))
            if self.trace is not None:
                self.trace.append((it, mu, theta, phi, dual_inf, step, a_max, a_z, delta, f_type,
                                   float(np.max(np.abs(xt - x)))))
            x[:] = xt
            lam += step * (lam_new - lam)
            b["a_z_in"][0] = a_z
            self._accept()
            zL[:], zU[:] = b["zL2"], b["zU2"]
            at_trial = True
            it += 1
