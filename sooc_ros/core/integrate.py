"""The interval integrators of the moment ODE, u held, on SX or MX alike: classical RK4, and RK4
with a covariance step that keeps it positive semidefinite."""
from __future__ import annotations

from typing import Callable

__all__ = ["rk4", "rk4_congruent", "rk4_midpoint", "COVARIANCE_STEPS"]

# how an interval integrates the covariance: RK4 on the Lyapunov equation, the congruent step of
# rk4_congruent (positive semidefinite by construction), or rk4_midpoint's (also PSD, with the
# covariance's Jacobian and diffusion evaluated once per step instead of four times)
COVARIANCE_STEPS = ("rk4", "congruent", "midpoint")


def rk4(ode: Callable, y, t, h, substeps: int, nz: int):
    """y after ``substeps`` RK4 steps of total length h from time t. ode(z, t) -> dy/dt, where
    z = y[:nz] is the state and the entries after it are quadratures (running-cost integrals)
    that the state's derivative does not depend on."""
    hh = h / substeps
    for i in range(substeps):
        tt = t + i * hh
        zz = y[:nz]
        k1 = ode(zz, tt)
        k2 = ode(zz + hh / 2 * k1[:nz], tt + hh / 2)
        k3 = ode(zz + hh / 2 * k2[:nz], tt + hh / 2)
        k4 = ode(zz + hh * k3[:nz], tt + hh)
        y = y + hh / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return y


def rk4_congruent(terms: Callable, quad: Callable | None, m, P, t, h, substeps: int):
    """(m, P, running-cost integrals) after ``substeps`` steps of total length h from time t, the
    covariance positive semidefinite by construction: each step is P+ = Phi P Phi' + Q with Phi
    the RK4 transition of dPhi/dt = A(t) Phi (exactly the derivative of the RK4 mean step for a
    first-order propagation) and Q Simpson's rule for the noise integral int Phi(h, s) HH(s)
    Phi(h, s)' ds, whose weights are positive (Phi(h, h/2) by Heun's rule). The mean and the
    quadratures are RK4's; A, HH are evaluated at RK4's stage values of (m, P) (P's stage values
    as RK4 of the Lyapunov equation: they matter only where A, HH or a running cost depend on P).
    terms(m, P, t) -> (b, A, HH) (dm/dt, the covariance's Jacobian, the diffusion); quad(m, P,
    t) -> the running-cost integrands (a column) or None. Works on SX and MX alike. Errors: the
    mean and the quadratures O(h^4); the covariance O(h^3) where A varies (exact to O(h^4) for
    Phi, the Simpson-Heun noise integral to O(h^3))."""
    import casadi as ca

    hh = h / substeps
    n = m.shape[0]
    eye = ca.DM.eye(n)
    q = None

    def lyap(A, PP, HH):
        AP = ca.mtimes(A, PP)
        return AP + AP.T + HH

    for i in range(substeps):
        tt = t + i * hh
        b1, A1, Q1 = terms(m, P, tt)
        m2, P2 = m + hh / 2 * b1, P + hh / 2 * lyap(A1, P, Q1)
        b2, A2, Q2 = terms(m2, P2, tt + hh / 2)
        m3, P3 = m + hh / 2 * b2, P + hh / 2 * lyap(A2, P2, Q2)
        b3, A3, Q3 = terms(m3, P3, tt + hh / 2)
        m4, P4 = m + hh * b3, P + hh * lyap(A3, P3, Q3)
        b4, A4, Q4 = terms(m4, P4, tt + hh)
        K2 = ca.mtimes(A2, eye + hh / 2 * A1)
        K3 = ca.mtimes(A3, eye + hh / 2 * K2)
        K4 = ca.mtimes(A4, eye + hh * K3)
        Phi = eye + hh / 6 * (A1 + 2 * K2 + 2 * K3 + K4)
        Am, Qm = (A2 + A3) / 2, (Q2 + Q3) / 2
        Half = eye + hh / 4 * (Am + A4) + hh ** 2 / 8 * ca.mtimes(A4, Am)  # Phi(h, h/2)
        noise = hh / 6 * (ca.mtimes([Phi, Q1, Phi.T]) + 4 * ca.mtimes([Half, Qm, Half.T]) + Q4)
        if quad is not None:
            qi = hh / 6 * (quad(m, P, tt) + 2 * quad(m2, P2, tt + hh / 2) + 2 * quad(m3, P3, tt + hh / 2)
                           + quad(m4, P4, tt + hh))
            q = qi if q is None else q + qi
        m = m + hh / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        P = ca.mtimes([Phi, P, Phi.T]) + noise
    return m, P, q


def _expm_taylor(X, eye):
    """exp(X) to fourth order (X = h A, small), by Horner's rule."""
    import casadi as ca

    return eye + ca.mtimes(X, eye + ca.mtimes(X, eye + ca.mtimes(X, eye + X / 4) / 3) / 2)


def rk4_midpoint(terms: Callable, quad: Callable | None, m, P, t, h, substeps: int,
                 drift: Callable | None = None):
    """As rk4_congruent, with the covariance's Jacobian A and diffusion HH evaluated once per
    step, at RK4's second stage (the midpoint m + h/2 b, P + h/2 dP): P+ = Phi P Phi' + Q with
    Phi = exp(h A) and Q = h Phi(h, h/2) HH Phi(h, h/2)' (the midpoint rule for the noise
    integral; exp to fourth order), positive semidefinite by construction. The mean and the
    quadratures are RK4's. Errors: mean and quadratures O(h^4); the covariance O(h^3), as
    rk4_congruent's where A varies. The derivatives of one interval (the NLP's stage Jacobian
    and Hessian) then differentiate A and HH at one point instead of four: the dynamics' third
    derivatives, most of a rigid-body robot's stage Hessian, once per step. drift(m, P, t) -> b:
    the mean's derivative alone, for the stages that need nothing else (default: terms' first
    output; an MX call of a function with all three outputs would differentiate all three)."""
    import casadi as ca

    hh = h / substeps
    n = m.shape[0]
    eye = ca.DM.eye(n)
    q = None
    drift = drift or (lambda mm, PP, tt: terms(mm, PP, tt)[0])
    for i in range(substeps):
        tt = t + i * hh
        b1 = drift(m, P, tt)
        _, A1, Q1 = terms(m, P, tt)  # for P2 only (unused, and not evaluated, where A ignores P)
        AP = ca.mtimes(A1, P)
        m2, P2 = m + hh / 2 * b1, P + hh / 2 * (AP + AP.T + Q1)
        b2, A2, Q2 = terms(m2, P2, tt + hh / 2)
        b3 = drift(m + hh / 2 * b2, P2, tt + hh / 2)  # the mean's stages: the state's
        b4 = drift(m + hh * b3, P2, tt + hh)          # own drift (P2: where b depends on P)
        Phi = _expm_taylor(hh * A2, eye)
        Half = _expm_taylor(hh / 2 * A2, eye)
        if quad is not None:
            m3, m4 = m + hh / 2 * b2, m + hh * b3
            qi = hh / 6 * (quad(m, P, tt) + 2 * quad(m2, P2, tt + hh / 2) + 2 * quad(m3, P2, tt + hh / 2)
                           + quad(m4, P2, tt + hh))
            q = qi if q is None else q + qi
        m = m + hh / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
        P = ca.mtimes([Phi, P, Phi.T]) + hh * ca.mtimes([Half, Q2, Half.T])
    return m, P, q
