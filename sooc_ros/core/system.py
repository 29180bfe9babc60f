"""The stochastic system dx = f(x, u, t) dt + G(x, u, t) dW (eq. 1)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Sequence

import casadi as ca
import numpy as np

from .errors import InvalidProblem
from .params import as_parameters, call_with_params, layout, split

Expr = ca.SX
DriftFn = Callable[[Expr, Expr, Expr], object]
GaussianMomentsFn = Callable[[Expr, Expr, Expr, Expr], tuple]


def _column(value, rows: int, cols: int, what: str) -> ca.SX:
    expr = ca.SX(value) if not isinstance(value, ca.SX) else value
    if expr.shape == (cols, rows) and cols == 1:
        expr = expr.T
    if expr.shape != (rows, cols):
        raise InvalidProblem(f"{what} must have shape ({rows}, {cols}), got {expr.shape}")
    return expr


@dataclass
class StochasticSystem:
    """An Ito SDE with n states, m controls and a k-dimensional Wiener process.

    drift(x, u, t) -> f, shape (n,); dispersion(x, u, t) -> G, shape (n, k). Both are called
    once with CasADi SX symbols. ``gaussian_moments(m, P, u, t) -> (b, A, HH)`` optionally gives the
    Gaussian expectations of eq. 11-12 in closed form: b = E[f] (n,), A = E[df/dx] (n, n),
    HH = E[G G^T] (n, n), all under N(m, P); it is needed by the ``gaussian`` propagation.

    ``drift_jacobian(x, u, t) -> df/dx``, shape (n, n), optionally gives the drift's Jacobian in
    a form cheaper than differentiating ``drift`` (a robot's -M^-1 dID/dx at the forward dynamics'
    acceleration instead of AD through a symbolic solve): the moment propagation, the composed
    kernels and the feedback law use it, and every derivative of it they take. It must equal
    ca.jacobian of the drift (tests check a model's against that and an independent oracle).

    ``parameters`` declares run-time numbers of the system (name -> default), typically noise
    magnitudes: drift, dispersion and gaussian_moments that ask for it (a last argument ``p``, see
    core.params) get a dict of them, and the planner's compiled code takes them as inputs, so a new
    value needs no compile. ``f`` and ``G`` are evaluated at the defaults; ``f_p`` and ``G_p`` take
    the parameter vector (``parameter_layout`` order) as a fourth input.
    """

    n: int
    m: int
    k: int
    drift: DriftFn
    dispersion: DriftFn
    gaussian_moments: Optional[GaussianMomentsFn] = None
    drift_jacobian: Optional[DriftFn] = None
    state_names: Sequence[str] = ()
    control_names: Sequence[str] = ()
    name: str = "system"
    parameters: Mapping[str, object] = field(default_factory=dict)
    f: ca.Function = field(init=False, repr=False)
    G: ca.Function = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for attr in ("n", "m", "k"):
            v = getattr(self, attr)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InvalidProblem(f"StochasticSystem.{attr} must be an integer >= 1, got {v!r}")
        self.parameters = as_parameters(self.parameters, f"system {self.name!r} parameter")
        self.parameter_layout = layout(self.parameters)
        npar = sum(s for _, s in self.parameter_layout.values())
        x = ca.SX.sym("x", self.n)
        u = ca.SX.sym("u", self.m)
        t = ca.SX.sym("t")
        ps = ca.SX.sym("p", npar)
        pd = split(ps, self.parameter_layout)
        f = _column(call_with_params(self.drift, (x, u, t), pd), self.n, 1, "drift(x, u, t)")
        G = _column(call_with_params(self.dispersion, (x, u, t), pd), self.n, self.k,
                    "dispersion(x, u, t)")
        self.f_p = ca.Function("f_p", [x, u, t, ps], [f], ["x", "u", "t", "p"], ["f"])
        self.G_p = ca.Function("G_p", [x, u, t, ps], [G], ["x", "u", "t", "p"], ["G"])
        p0 = ca.DM(self.default_parameter_vector().tolist())
        self.f = ca.Function("f", [x, u, t], [self.f_p(x, u, t, p0)], ["x", "u", "t"], ["f"])
        self.G = ca.Function("G", [x, u, t], [self.G_p(x, u, t, p0)], ["x", "u", "t"], ["G"])
        self._x, self._u, self._t, self._p = x, u, t, ps
        self._fx, self._Gx = f, G
        self._Ax = (_column(call_with_params(self.drift_jacobian, (x, u, t), pd), self.n, self.n,
                            "drift_jacobian(x, u, t)") if self.drift_jacobian is not None else None)
        if not self.state_names:
            self.state_names = tuple(f"x{i}" for i in range(self.n))
        if not self.control_names:
            self.control_names = tuple(f"u{i}" for i in range(self.m))
        if len(self.state_names) != self.n or len(self.control_names) != self.m:
            raise InvalidProblem("state_names / control_names lengths must equal n / m")

    def default_parameter_vector(self) -> np.ndarray:
        vals = [self.parameters[k] for k in self.parameter_layout]
        return np.concatenate(vals) if vals else np.zeros(0)

    def gaussian_moments_p(self, m, P, u, t, p: Mapping):
        """gaussian_moments(m, P, u, t[, p]) with the system's parameter dict p."""
        return call_with_params(self.gaussian_moments, (m, P, u, t), p)

    def _dfdx(self) -> ca.SX:
        """df/dx in the system's own symbols: drift_jacobian's where given, else AD's."""
        return self._Ax if self._Ax is not None else ca.jacobian(self._fx, self._x)

    # Symbolic pieces used by moment propagation; evaluated at (x, u, t, p) symbols of the caller.
    def jacobian_x(self) -> ca.Function:
        """df/dx as a Function of (x, u, t, p), shape (n, n): drift_jacobian's where given."""
        return ca.Function("dfdx", [self._x, self._u, self._t, self._p], [self._dfdx()])

    def hessians_x(self) -> list[ca.Function]:
        """[d^2 f_i / dx^2 for each i], each a Function of (x, u, t, p), shape (n, n)."""
        out = []
        for i in range(self.n):
            H = (ca.jacobian(self._Ax[i, :], self._x) if self._Ax is not None
                 else ca.hessian(self._fx[i], self._x)[0])
            out.append(ca.Function(f"d2f{i}dx2", [self._x, self._u, self._t, self._p], [H]))
        return out

    def is_affine_in_x(self) -> bool:
        """True when f is affine in x and G does not depend on x (the linear SDE of eq. 4)."""
        return not ca.depends_on(self._dfdx(), self._x) and not ca.depends_on(self._Gx, self._x)
