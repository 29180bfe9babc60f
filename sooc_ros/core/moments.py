"""Mean and covariance propagation: the right-hand side of the deterministic (m, P) system.

The augmented state is z = (m, vech(P)), n + n(n+1)/2 entries.
"""
from __future__ import annotations

import casadi as ca

from .errors import InvalidProblem
from .covariance import n_vech, unvech, vech
from .system import StochasticSystem

PROPAGATIONS = ("linear", "taylor1", "taylor2", "gaussian")


def moment_terms(system: StochasticSystem, propagation: str = "taylor1") -> ca.Function:
    """Function (m, P, u, t, p) -> (b, A, HH) of the chosen propagation: dm/dt = b and dP/dt =
    A P + P A' + HH, p the system's parameter vector (``system.parameter_layout``; empty for a
    system without parameters).

    - ``linear``: eq. 5, exact for linear SDEs (refuses systems that are not);
    - ``taylor1``: eq. 17;
    - ``taylor2``: eq. 49, mean corrected by 1/2 d2f/dx2 . P;
    - ``gaussian``: eq. 11 with the model's closed-form expectations (b~, A~, H~H~^T).
    """
    if propagation not in PROPAGATIONS:
        raise InvalidProblem(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}")
    n = system.n
    m = ca.SX.sym("m", n)
    P = ca.SX.sym("P", n, n)
    u = ca.SX.sym("u", system.m)
    t = ca.SX.sym("t")
    ps = ca.SX.sym("p", int(system.default_parameter_vector().size))
    if propagation == "gaussian":
        if system.gaussian_moments is None:
            raise InvalidProblem(
                f"propagation 'gaussian' needs the system '{system.name}' to supply gaussian_moments")
        from .params import split

        b, A, HH = system.gaussian_moments_p(m, P, u, t, split(ps, system.parameter_layout))
        b = ca.reshape(ca.SX(b) if not isinstance(b, ca.SX) else b, n, 1)
        A = ca.SX(A) if not isinstance(A, ca.SX) else A
        HH = ca.SX(HH) if not isinstance(HH, ca.SX) else HH
        if A.shape != (n, n) or HH.shape != (n, n):
            raise InvalidProblem(f"gaussian_moments must return b ({n},), A ({n},{n}), HH ({n},{n})")
    else:
        if propagation == "linear" and not system.is_affine_in_x():
            raise InvalidProblem(
                "propagation 'linear' needs f affine in x and G independent of x "
                f"(system '{system.name}' is not); use 'taylor1' or 'taylor2'")
        b = system.f_p(m, u, t, ps)
        A = system.jacobian_x()(m, u, t, ps)
        G = system.G_p(m, u, t, ps)
        HH = G @ G.T
        if propagation == "taylor2":  # eq. 48: b~ = f + 1/2 d2f/dx2 . P
            corr = ca.vertcat(*[ca.trace(H(m, u, t, ps) @ P) for H in system.hessians_x()])
            b = b + 0.5 * corr
    return ca.Function("moment_terms", [m, P, u, t, ps], [b, A, HH], ["m", "P", "u", "t", "p"],
                       ["b", "A", "HH"])


def moment_rhs(system: StochasticSystem, propagation: str = "taylor1") -> ca.Function:
    """Function (z, u, t, p) -> dz/dt, z = (m, vech(P)), of :func:`moment_terms`' propagation."""
    terms = moment_terms(system, propagation)
    n = system.n
    z = ca.SX.sym("z", n + n_vech(n))
    u = ca.SX.sym("u", system.m)
    t = ca.SX.sym("t")
    ps = ca.SX.sym("p", terms.size1_in(4))
    P = unvech(z[n:], n)
    b, A, HH = terms(z[:n], P, u, t, ps)
    dP = A @ P + P @ A.T + HH  # eq. 9 / 11 / 17
    return ca.Function("moment_rhs", [z, u, t, ps], [ca.vertcat(b, vech(dP))],
                       ["z", "u", "t", "p"], ["dz"])


def pack(m, P):
    """z = (m, vech(P))."""
    import numpy as np

    return np.concatenate([np.asarray(m, float).reshape(-1), vech(np.asarray(P, float))])


def unpack(z, n: int):
    """(m, P) from z; works on a single z (len nz) or a stack (..., nz)."""
    import numpy as np

    z = np.asarray(z, float)
    return z[..., :n], unvech(z[..., n:], n)
