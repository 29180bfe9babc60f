"""The stochastic system dx = f(x, u, t) dt + G(x, u, t) dW (eq. 1)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Optional, Sequence

import casadi as ca

Expr = ca.SX
DriftFn = Callable[[Expr, Expr, Expr], object]
GaussianMomentsFn = Callable[[Expr, Expr, Expr, Expr], tuple]


def _column(value, rows: int, cols: int, what: str) -> ca.SX:
    expr = ca.SX(value) if not isinstance(value, ca.SX) else value
    if expr.shape == (cols, rows) and cols == 1:
        expr = expr.T
    if expr.shape != (rows, cols):
        raise ValueError(f"{what} must have shape ({rows}, {cols}), got {expr.shape}")
    return expr


@dataclass
class StochasticSystem:
    """An Ito SDE with n states, m controls and a k-dimensional Wiener process.

    drift(x, u, t) -> f, shape (n,); dispersion(x, u, t) -> G, shape (n, k). Both are called
    once with CasADi SX symbols. ``gaussian_moments(m, P, u, t) -> (b, A, HH)`` optionally gives the
    Gaussian expectations of eq. 11-12 in closed form: b = E[f] (n,), A = E[df/dx] (n, n),
    HH = E[G G^T] (n, n), all under N(m, P); it is needed by the ``gaussian`` propagation.
    """

    n: int
    m: int
    k: int
    drift: DriftFn
    dispersion: DriftFn
    gaussian_moments: Optional[GaussianMomentsFn] = None
    state_names: Sequence[str] = ()
    control_names: Sequence[str] = ()
    name: str = "system"
    f: ca.Function = field(init=False, repr=False)
    G: ca.Function = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for attr in ("n", "m", "k"):
            v = getattr(self, attr)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"StochasticSystem.{attr} must be an integer >= 1, got {v!r}")
        x = ca.SX.sym("x", self.n)
        u = ca.SX.sym("u", self.m)
        t = ca.SX.sym("t")
        f = _column(self.drift(x, u, t), self.n, 1, "drift(x, u, t)")
        G = _column(self.dispersion(x, u, t), self.n, self.k, "dispersion(x, u, t)")
        self.f = ca.Function("f", [x, u, t], [f], ["x", "u", "t"], ["f"])
        self.G = ca.Function("G", [x, u, t], [G], ["x", "u", "t"], ["G"])
        self._x, self._u, self._t, self._fx, self._Gx = x, u, t, f, G
        if not self.state_names:
            self.state_names = tuple(f"x{i}" for i in range(self.n))
        if not self.control_names:
            self.control_names = tuple(f"u{i}" for i in range(self.m))
        if len(self.state_names) != self.n or len(self.control_names) != self.m:
            raise ValueError("state_names / control_names lengths must equal n / m")

    # Symbolic pieces used by moment propagation; evaluated at (x, u, t) symbols of the caller.
    def jacobian_x(self) -> ca.Function:
        """df/dx as a Function of (x, u, t), shape (n, n)."""
        J = ca.jacobian(self._fx, self._x)
        return ca.Function("dfdx", [self._x, self._u, self._t], [J])

    def hessians_x(self) -> list[ca.Function]:
        """[d^2 f_i / dx^2 for each i], each a Function of (x, u, t), shape (n, n)."""
        out = []
        for i in range(self.n):
            H, _ = ca.hessian(self._fx[i], self._x)
            out.append(ca.Function(f"d2f{i}dx2", [self._x, self._u, self._t], [H]))
        return out

    def is_affine_in_x(self) -> bool:
        """True when f is affine in x and G does not depend on x (the linear SDE of eq. 4)."""
        J = ca.jacobian(self._fx, self._x)
        return not ca.depends_on(J, self._x) and not ca.depends_on(self._Gx, self._x)
