"""The SOOC problem stated on the mean and covariance (eq. 2-3 with Remark 1)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Optional, Sequence, Union

import casadi as ca
import numpy as np

from .errors import InvalidProblem
from . import validation as V
from .integrate import COVARIANCE_STEPS
from .moments import PROPAGATIONS
from .params import as_parameters, call_with_params, takes_params  # noqa: F401 (re-exported)
from .system import StochasticSystem

RunningCost = Callable[..., object]  # (m, P, u, t[, p]) -> scalar
TerminalCost = Callable[..., object]  # (m, P[, p]) -> scalar


def expected_quadratic(Q, m, P, c=None):
    """E[x^T Q x + c^T x] under N(m, P) = m^T Q m + tr(Q P) + c^T m (eq. 3)."""
    Q = ca.DM(Q) if isinstance(Q, (np.ndarray, list)) else Q
    out = ca.mtimes([m.T, Q, m]) + ca.trace(ca.mtimes(Q, P))
    if c is not None:
        out = out + ca.dot(ca.DM(c), m)
    return out


@dataclass
class TerminalConstraint:
    """lb <= g(m(T), P(T)[, p]) <= ub, g a vector."""

    fn: Callable[..., object]
    lb: Sequence[float]
    ub: Sequence[float]
    name: str = "terminal"


@dataclass
class PathConstraint:
    """lb <= h(m(t_k), u_k, t_k[, p]) <= ub at every grid node k = 0..N-1 (u held on the interval)."""

    fn: Callable[..., object]
    lb: Sequence[float]
    ub: Sequence[float]
    name: str = "path"


@dataclass
class Problem:
    """Horizon T (s) split into N intervals, initial state N(m0, P0), costs and constraints.

    Costs may be one callable or a dict {term name: callable}; ``Plan.cost_terms`` reports each.
    ``terminal_mean`` fixes entries of m(T) (NaN = free). ``mean_lb`` / ``mean_ub`` bound the
    mean state at every node after the first, m(t_k) for k = 1..N (+-inf: a free entry; m(t_0) is
    m0): bounds on the NLP's variables, which the Riccati IPM keeps by its barrier as it keeps
    the control bounds (joint limits, for instance). ``terminal_cov_trace`` is a list of
    (W, c) meaning tr(W P(T)) <= c; ``terminal_cov_bounds`` a list of (i, j, lb, ub) on P(T)[i, j].
    ``parameters`` declares named values (name -> default array) that callables receive as a dict
    ``p`` of symbols in their last argument (when they ask for it, see core.params); a built solver
    re-solves for new values without a rebuild. The system's own parameters (``system.parameters``)
    are run-time values too and reach the callables in the same dict. ``covariance_step``: how an
    interval integrates P (core.integrate): ``rk4`` (RK4 on the Lyapunov equation, which can turn
    P indefinite where h times the dynamics' Jacobian is large, and a variance cost unbounded
    below), or ``congruent`` (P+ = Phi P Phi' + Q: positive semidefinite by construction).
    """

    system: StochasticSystem
    T: float
    N: int
    m0: Sequence[float]
    P0: Sequence[Sequence[float]]
    running_cost: Union[RunningCost, Mapping[str, RunningCost], None] = None
    terminal_cost: Union[TerminalCost, Mapping[str, TerminalCost], None] = None
    propagation: str = "taylor1"
    covariance_step: str = "rk4"  # core.integrate.COVARIANCE_STEPS: rk4, or congruent (PSD)
    u_min: Union[float, Sequence[float], None] = None
    u_max: Union[float, Sequence[float], None] = None
    u_guess: Union[float, Sequence[float], np.ndarray, None] = None
    terminal_mean: Optional[Sequence[float]] = None
    terminal_mean_lb: Optional[Sequence[float]] = None
    terminal_mean_ub: Optional[Sequence[float]] = None
    mean_lb: Optional[Sequence[float]] = None
    mean_ub: Optional[Sequence[float]] = None
    terminal_constraints: list = field(default_factory=list)
    terminal_cov_trace: list = field(default_factory=list)
    terminal_cov_bounds: list = field(default_factory=list)
    path_constraints: list = field(default_factory=list)
    parameters: Mapping[str, object] = field(default_factory=dict)

    def __post_init__(self) -> None:
        s = self.system
        if not isinstance(s, StochasticSystem):
            raise InvalidProblem("system must be a StochasticSystem")
        self.T = V.positive(self.T, "T")
        self.N = V.positive_int(self.N, "N")
        self.m0 = V.as_vector(self.m0, s.n, "m0")
        self.P0 = V.as_covariance(self.P0, s.n, "P0")
        if self.propagation not in PROPAGATIONS:
            raise InvalidProblem(f"propagation must be one of {PROPAGATIONS}, got {self.propagation!r}")
        if self.covariance_step not in COVARIANCE_STEPS:
            raise InvalidProblem(f"covariance_step must be one of {COVARIANCE_STEPS}, got "
                                 f"{self.covariance_step!r}")
        self.u_min = V.as_bounds(self.u_min, s.m, "u_min", -np.inf)
        self.u_max = V.as_bounds(self.u_max, s.m, "u_max", np.inf)
        bad = np.flatnonzero(self.u_min > self.u_max)
        if bad.size:
            i = int(bad[0])
            raise InvalidProblem(f"u_min[{i}] = {self.u_min[i]} exceeds u_max[{i}] = {self.u_max[i]}")
        if self.u_guess is not None:
            g = np.asarray(self.u_guess, float)
            if g.ndim <= 1:
                g = np.broadcast_to(V.as_bounds(g, s.m, "u_guess", 0.0), (self.N, s.m))
            if g.shape != (self.N, s.m) or not np.all(np.isfinite(g)):
                raise InvalidProblem(f"u_guess must be finite with shape ({s.m},) or ({self.N}, {s.m})")
            self.u_guess = np.array(g)
        for name in ("terminal_mean", "terminal_mean_lb", "terminal_mean_ub"):
            v = getattr(self, name)
            if v is not None:
                arr = np.asarray(v, float).reshape(-1)
                if arr.shape != (s.n,):
                    raise InvalidProblem(f"{name} must have shape ({s.n},), got {arr.shape}")
                if name != "terminal_mean" and np.any(np.isnan(arr)):
                    raise InvalidProblem(f"{name} contains NaN (use +-inf for a free entry)")
                setattr(self, name, arr)
        for name in ("mean_lb", "mean_ub"):
            v = getattr(self, name)
            if v is not None:
                setattr(self, name, V.as_bounds(v, s.n, name, -np.inf if name == "mean_lb" else np.inf))
        if self.mean_lb is not None and self.mean_ub is not None:
            bad = np.flatnonzero(self.mean_lb > self.mean_ub)
            if bad.size:
                i = int(bad[0])
                raise InvalidProblem(f"mean_lb[{i}] = {self.mean_lb[i]} exceeds mean_ub[{i}] = {self.mean_ub[i]}")
        for W, c in self.terminal_cov_trace:
            if np.asarray(W).shape != (s.n, s.n):
                raise InvalidProblem(f"terminal_cov_trace W must have shape ({s.n}, {s.n})")
            if not np.isfinite(float(c)):
                raise InvalidProblem("terminal_cov_trace bound c must be finite")
        for entry in self.terminal_cov_bounds:
            i, j = int(entry[0]), int(entry[1])
            if not (0 <= i < s.n and 0 <= j < s.n):
                raise InvalidProblem(f"terminal_cov_bounds index ({i}, {j}) outside a {s.n}x{s.n} covariance")
        self.parameters = as_parameters(self.parameters, "parameter")
        clash = sorted(set(self.parameters) & set(s.parameters))
        if clash:
            raise InvalidProblem(f"parameter {clash[0]!r} is declared by the problem and by the system "
                             f"{s.name!r}; rename one")

    @property
    def all_parameters(self) -> dict:
        """The problem's parameters followed by the system's (e.g. noise magnitudes), with defaults."""
        return {**self.parameters, **self.system.parameters}

    @property
    def dt(self) -> float:
        return self.T / self.N

    @property
    def t(self) -> np.ndarray:
        """Time grid t_0..t_N (s), shape (N+1,)."""
        return np.linspace(0.0, self.T, self.N + 1)

    def cost_terms(self, kind: str) -> dict:
        c = self.running_cost if kind == "running" else self.terminal_cost
        if c is None:
            return {}
        if callable(c):
            return {kind: c}
        return dict(c)


PENALTY = "terminal_penalty"  # the run-time parameter (and cost term) soften_terminal adds


def soften_terminal(problem: Problem, weight: float) -> Problem:
    """The problem with its terminal equality constraints turned into a quadratic penalty.

    Every equality on m(T) or P(T) becomes part of one terminal cost term, ``terminal_penalty``.
    That covers ``terminal_mean`` and each TerminalConstraint whose lb equals its ub, finite, in
    every entry. The term is weight times the sum of squared residuals, in the constraints' own
    units. Inequalities stay hard; so does a constraint that mixes equality and inequality
    entries.

    The softened problem is feasible wherever the control bounds and the remaining inequalities
    are. A shrinking horizon's last re-plans use it: a state that cannot reach the target in the
    intervals left then gets the plan nearest it, instead of an infeasible NLP. ``weight`` is a
    run-time parameter of the same name (a built solver takes a new value without a rebuild).
    """
    import dataclasses

    weight = float(weight)
    if not (np.isfinite(weight) and weight > 0):
        raise InvalidProblem(f"terminal penalty weight must be finite and > 0, got {weight}")
    if PENALTY in problem.all_parameters:
        raise InvalidProblem(f"parameter {PENALTY!r} is already declared; the problem is softened once")
    soft, hard = [], []
    for c in problem.terminal_constraints:
        lb, ub = np.atleast_1d(np.asarray(c.lb, float)), np.atleast_1d(np.asarray(c.ub, float))
        (soft if lb.shape == ub.shape and np.all(lb == ub) and np.all(np.isfinite(lb)) else hard).append((c, lb))
    tm = problem.terminal_mean
    fixed = [] if tm is None else [i for i in range(problem.system.n) if not np.isnan(tm[i])]
    if not soft and not fixed:
        return problem

    def penalty(m, P, p):
        r = [m[i] - float(tm[i]) for i in fixed]
        r += [ca.vec(call_with_params(c.fn, (m, P), p)) - ca.DM(lb.reshape(-1, 1)) for c, lb in soft]
        return p[PENALTY] * ca.sumsqr(ca.vertcat(*r))

    terms = {**problem.cost_terms("terminal"), PENALTY: penalty}
    return dataclasses.replace(problem, terminal_cost=terms, terminal_mean=None,
                               terminal_constraints=[c for c, _ in hard],
                               parameters={**problem.parameters, PENALTY: weight})
