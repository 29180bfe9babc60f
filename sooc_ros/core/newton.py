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
from typing import Callable, Optional

import numpy as np

from .fastcall import bind
from .riccati import residual_function, step_function  # noqa: F401 (re-exported)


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
    """A KKT point reached by Newton steps, with the number of active-set corrections; converged
    False: the iterate at the caller's deadline (solve(..., t_end, iterate_at_deadline=True))."""

    active_set_changes: int
    converged: bool = True
    # the largest wrong-signed multiplier of a control kept on its bound (0: a KKT point to tol)
    wrong_sign: float = 0.0
    gradient_scale: float = 1.0  # max(1, max|grad f(x0)| / 100): sign_tol and the check scale by it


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
        # a control released from its bound that the next steps push back past it (a degenerate,
        # weakly active bound: the full steps overshoot) is not released again while its
        # wrong-signed multiplier is below sign_tol * the gradient scale; the result is then
        # acceptable (Ipopt's word), with that multiplier reported, instead of cycling until
        # max_active_set_changes (the cause of most failed closed-loop re-plans of the arm)
        self.sign_tol = 1e-3
        # the largest change of a control per step (closed-loop arm re-plans: 21 of 580 fell back
        # to the warm IPM with 0.7, 40 with full steps, 26 with 0.5, 59 with 0.2)
        self.max_control_step = 0.7
        # every array in a buffer bound once to the compiled calls (core.fastcall): a CasADi call
        # with DM conversions costs 30-100 us more per call, 2 ms per re-plan
        jac = fns["jac_g"]
        nw, npar, ng = jac.nnz_in(0), jac.nnz_in(1), jac.nnz_out(0)
        z = np.zeros
        b = self.buf = {k: z(n) for k, n in dict(
            x=nw, p=npar, g=ng, J=jac.nnz_out(1), f=1, grad=nw, H=fns["hess_lag"].nnz_out(0),
            one=1, lam=ng, lam_x=nw, dx=nw, gc=ng, free=m * N, sigma0=m * N, delta0=1, delta_c0=1,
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
        self._step = B("step", ["J", "H", "grad", "gc", "free", "sigma0", "delta0", "delta_c0"],
                       ["dx", "lam", "lam_x", None, None, None, None])
        self._residual = B("residual", ["J", "grad", "g", "lam", "lam_x", "lbg", "ubg"], ["primal", "dual"])

    def solve(self, x0: np.ndarray, p: np.ndarray, lam_g: np.ndarray, lam_x: np.ndarray,
              t_end: Optional[float] = None, iterate_at_deadline: bool = False,
              interrupt: Optional[Callable[[], bool]] = None,
              progress: Optional[Callable[[int, float, float], None]] = None) -> Optional[NewtonResult]:
        """Tolerances as Ipopt's: with its gradient-based scaling (default) the dual tolerance is
        tol_dual * max(1, max|grad f(x0)| / 100) (Ipopt scales f so its gradient is <= 100),
        without it (nlp_scaling_method none) tol_dual itself. p: the parameter vector. t_end: a
        time.perf_counter() deadline before max_wall_time; iterate_at_deadline: reaching it
        returns the current iterate (converged False, held controls on their bounds, free ones
        inside them to 1e-6) instead of None if it is close to a KKT point (residuals below the
        active-set check's, check_primal and check_dual). interrupt: called before each step after
        the first; True ends the solve as the deadline does (e.g. a re-planner's prediction that a
        measured state, which must not wait for it, has come). progress(step, primal, dual):
        called at each iterate (it may raise, e.g. errors.Cancelled, to stop the solve)."""
        nZ = self.nZ
        self.last_reason = ""  # why the last solve gave up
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
        t_end = min(time.perf_counter() + self.max_wall_time, float("inf") if t_end is None else t_end)
        changes, have_H, last_step = 0, False, np.inf
        released = np.zeros(u.size, bool)  # controls released from a bound in this solve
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
                    self.last_reason = "non-finite residual"
                    return None
                if progress is not None:
                    progress(total, primal, dual)
                # primal-dual active set, checked once the iterate is close (so that early
                # multipliers do not flip controls back and forth): a free control past its
                # bound is held there, a held one whose multiplier pushes it inside is freed
                if dual <= self.check_dual * gscale and primal <= self.check_primal:
                    lu = lamx[nZ:]
                    tol_b = self.tol_primal * np.maximum(1.0, np.abs(u))
                    low = ~held & (u < self._lbu - tol_b)
                    high = ~held & (u > self._ubu + tol_b)
                    wrong = (at_lb & (lu > tol_d)) | (at_ub & (lu < -tol_d))
                    release = wrong & ~(released & (np.abs(lu) <= self.sign_tol * gscale))
                    if low.any() or high.any() or release.any():
                        changes += 1
                        if changes > self.max_changes:
                            self.last_reason = f"more than {self.max_changes} active-set changes"
                            return None
                        at_lb, at_ub = (at_lb | low) & ~release, (at_ub | high) & ~release
                        released |= release
                        if low.any() or high.any():
                            continue  # x moves onto the new bounds: evaluate there
                        held = at_lb | at_ub  # releases only: x is unchanged, step from here
                    if primal <= self.tol_primal and dual <= tol_d:
                        kept = wrong & ~release
                        return NewtonResult(x.copy(), lam.copy(), lamx.copy(), total, primal, dual, changes,
                                            wrong_sign=float(np.max(np.abs(lu[kept]), initial=0.0)),
                                            gradient_scale=gscale)
            if total >= self.max_total_iter or time.perf_counter() > t_end or (
                    interrupt is not None and total > 0 and interrupt()):
                if iterate_at_deadline and 0 < total < self.max_total_iter:
                    # only an iterate in the region where the active set is checked: a Newton
                    # iterate further out may be anywhere (no line search), and its controls with it
                    if total > 0 and primal <= self.check_primal and dual <= self.check_dual * gscale:
                        return NewtonResult(x.copy(), lam.copy(), lamx.copy(), total, primal, dual,
                                            changes, converged=False, gradient_scale=gscale)
                    self.last_reason = (f"deadline after {total} steps, not close to a KKT point "
                                        f"(primal {primal:.1e}, dual {dual:.1e})")
                    return None
                self.last_reason = (f"{total} steps without convergence" if total >= self.max_total_iter
                                    else "max_wall_time")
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
                self.last_reason = "non-finite step"
                return None
            # a step that moves a control by more than max_control_step (far from the solution,
            # where the LQ model is poor) is shortened to it: a full one would clamp many controls
            # to their bounds at once and converge to a wrong active set
            big = float(np.max(np.abs(dx[nZ:]), initial=0.0))
            if big > self.max_control_step:
                dx *= self.max_control_step / big
            x += dx
            last_step = float(np.max(np.abs(dx)))
            total += 1
            # a free control clearly past its bound is held at once (holding only grows the set)
            u = x[nZ:]
            past_lb = ~held & (u < self._lbu - 1e-6)
            past_ub = ~held & (u > self._ubu + 1e-6)
            at_lb, at_ub = at_lb | past_lb, at_ub | past_ub
