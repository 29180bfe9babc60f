"""Where a plan's moment propagation holds: the plan's open-loop controls propagated again by a
cubature (sigma-point) rule, independent of the linearisation the plan was made with.

At each interval the 2n points m +- sqrt(n) L e_j (L L' = P) are integrated through the drift
with RK4, their mean and covariance plus the diffusion (the points' mean of G G', half before and
half after the drift: a Strang splitting, second order in the step) are the next moments (the
cubature Kalman filter's prediction; exact for linear drifts, third-degree accurate otherwise,
positive semidefinite by construction). Where the drift curves
over the spread of the state, the plan's first-order covariance and this one part; the plan's
report gives their distance and warns beyond :data:`MISMATCH_WARN`.
"""
from __future__ import annotations

import numpy as np

from .plan import Plan
from .system import StochasticSystem

__all__ = ["cubature_moments", "open_loop_growth", "MISMATCH_WARN", "GROWTH_WARN"]

# relative distance of the plan's end-point covariance from the cubature rule's beyond which a
# plan's report warns that its first-order prediction may not hold
MISMATCH_WARN = 0.2
# open-loop growth (e-folds of a deviation over the plan) beyond which a plan's report warns that
# the plant is unstable in open loop along it: e^4.6, a hundredfold growth over the movement
GROWTH_WARN = 4.6


def open_loop_growth(system: StochasticSystem, plan: Plan, pvec=None) -> float:
    """How many e-folds a deviation from the plan's mean grows by under its open-loop controls:
    ln of the spectral radius of the transition matrix Phi(T, 0) = prod_k exp(h A_k), A_k the
    drift's Jacobian at node k (invariant to the states' units; exact for a linear drift). Where
    it is large the covariance grows by about e^(2 growth) and an open-loop plan cannot hold its
    spread (an inverted pendulum without stiffness). A failed plan's last iterate is what is
    measured there; NaN where the drift's Jacobian is not finite."""
    p = system.default_parameter_vector() if pvec is None else np.asarray(pvec, float)
    A = system.jacobian_x()
    t, u, m = np.asarray(plan.t, float), np.asarray(plan.u, float), np.asarray(plan.mean, float)
    Phi = np.eye(system.n)
    for k in range(u.shape[0]):
        Ak = np.array(A(m[k], u[k], t[k], p), dtype=float)
        if not np.all(np.isfinite(Ak)):
            return float("nan")
        Phi = _expm((t[k + 1] - t[k]) * Ak) @ Phi
        scale = np.abs(Phi).max()
        if not np.isfinite(scale) or scale == 0:
            return float("nan")
    return float(np.log(max(np.abs(np.linalg.eigvals(Phi)).max(), 1e-300)))


def _expm(X: np.ndarray) -> np.ndarray:
    """exp(X) by scaling and squaring: the Taylor series to order 18 of X / 2^s, ||X / 2^s|| <= 1/2."""
    norm = float(np.abs(X).sum(axis=0).max())
    s = max(0, int(np.ceil(np.log2(norm / 0.5)))) if norm > 0.5 else 0
    Y = X / 2.0 ** s
    E, term = np.eye(X.shape[0]), np.eye(X.shape[0])
    for j in range(1, 19):
        term = term @ Y / j
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def _factor(P: np.ndarray) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (P + P.T))
    return V * np.sqrt(np.clip(w, 0.0, None))


def cubature_moments(system: StochasticSystem, plan: Plan, pvec=None, substeps: int = 4):
    """(means (N+1, n), covariances (N+1, n, n)) of the plan's controls from its initial mean and
    covariance by the cubature rule (module docstring); pvec: the system's parameter vector
    (default its defaults)."""
    n = system.n
    p = system.default_parameter_vector() if pvec is None else np.asarray(pvec, float)
    npts = 2 * n
    F, G = system.f_p.map(npts), system.G_p.map(npts)
    t, u = np.asarray(plan.t, float), np.asarray(plan.u, float)
    m, P = np.asarray(plan.mean[0], float), np.asarray(plan.cov[0], float)
    means, covs = [m], [P]

    def drift(X, uk, tk):
        return np.array(F(X, uk, tk, p))

    def diffusion(X, uk, tk):
        Gs = np.array(G(X, uk, tk, p)).reshape(n, npts, -1, order="F")  # n x pts x k
        return np.einsum("ipk,jpk->ij", Gs, Gs) / npts

    for k in range(u.shape[0]):
        h = (t[k + 1] - t[k]) / substeps
        for s in range(substeps):
            tk = t[k] + s * h
            L = _factor(P) * np.sqrt(n)
            X = np.concatenate([m[:, None] + L, m[:, None] - L], axis=1)
            # Strang splitting: half the step's diffusion, the drift, the other half
            L = _factor(P + h / 2 * diffusion(X, u[k], tk)) * np.sqrt(n)
            X = np.concatenate([m[:, None] + L, m[:, None] - L], axis=1)
            k1 = drift(X, u[k], tk)
            k2 = drift(X + h / 2 * k1, u[k], tk + h / 2)
            k3 = drift(X + h / 2 * k2, u[k], tk + h / 2)
            k4 = drift(X + h * k3, u[k], tk + h)
            X = X + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            m = X.mean(axis=1)
            D = X - m[:, None]
            P = D @ D.T / npts + h / 2 * diffusion(X, u[k], tk + h)
        means.append(m)
        covs.append(P)
    return np.array(means), np.array(covs)
