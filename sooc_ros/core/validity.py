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

__all__ = ["cubature_moments", "MISMATCH_WARN"]

# relative distance of the plan's end-point covariance from the cubature rule's beyond which a
# plan's report warns that its first-order prediction may not hold
MISMATCH_WARN = 0.2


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
