"""The drunken spider of Section 3.1 (eq. 18-19).

dx = phi(x, y) u dt, dy = v dt + g dw, with the landscape phi = c for x <= 0 and
phi(y) = exp(-y^2 / (2 s^2)) / (s sqrt(2 pi)) for x > 0 (a narrow bridge of width s).

Both targets' plans use the Gaussian expectations of eq. (11) over the whole landscape, in
closed form (:func:`expectations`): for (x, y) ~ N(m, P),

    E[phi] = c Phi(-m_x / sqrt(P_xx)) + N(m_y; 0, v) Phi((m_x - P_xy m_y / v) / sqrt(P_xx - P_xy^2 / v)),

v = s^2 + P_yy (the bridge term is the density of y + e, e ~ N(0, s^2), at 0, times P(x > 0)
given y + e = 0), and E[d phi / d(x, y)] = d E[phi] / d(m_x, m_y) (Bonnet's theorem for a
Gaussian), the step at x = 0 included. The Monte Carlo simulates the same landscape.

Deviation from the paper as printed: eq. 18 reads phi = s / sqrt(2 pi) exp(-y^2 / (2 s^2)); we use
1 / (s sqrt(2 pi)), the only reading consistent with its Fig. 1B (a bridge whose speed factor
peaks at 40 for s = 0.01, above the c = 4 of the left half-plane).

Where one Gaussian cannot follow the spider (docs/reproducing.md has the numbers): half the
trials start at x > 0, and one that starts off the bridge's midline sits where phi ~ 0 and hardly
moves, so the left target's x(T) has a second mode near 0; on the bridge each trial moves at the
phi of its own y, so the right target's x(T) spreads far more than the linearisation predicts.
`sooc reproduce fig1` shows the histograms, its summary the bimodality coefficients.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import Model
from .fields import from_mapping
from ..core import Problem, StochasticSystem

TARGETS = {"right": (1.0, 0.0), "left": (-2.0, 0.0)}
# the smallest x variance the expectations take (an iterate's covariance need not be positive):
# a std of 1e-4, far below the initial 0.03, so no plan it accepts feels it
VAR_FLOOR = 1e-8


@dataclass
class SpiderTask:
    c: float = 4.0
    sigma: float = 0.01
    g: float = 0.0
    T: float = 1.0
    N: int = 50
    P0: tuple = (1e-3, 1e-3)

    @classmethod
    def from_dict(cls, d: dict) -> "SpiderTask":
        return from_mapping(cls, d, "spider task")


def bridge(y, s: float):
    return ca.exp(-y ** 2 / (2 * s ** 2)) / (s * np.sqrt(2 * np.pi))


def _Phi(z):
    return 0.5 * (1 + ca.erf(z / np.sqrt(2)))


def _pdf(z):
    return ca.exp(-z ** 2 / 2) / np.sqrt(2 * np.pi)


def expectations(m, P, c, s):
    """(E[phi], E[d phi / dx], E[d phi / dy]) for (x, y) ~ N(m, P) over the whole landscape
    (see the module docstring), CasADi expressions of m (2,), P (2, 2), c and s."""
    mx, my, Pxx, Pxy, Pyy = m[0], m[1], P[0, 0], P[0, 1], P[1, 1]
    sx = ca.sqrt(ca.fmax(Pxx, VAR_FLOOR))
    v = s ** 2 + Pyy
    G = ca.exp(-my ** 2 / (2 * v)) / ca.sqrt(2 * np.pi * v)  # N(m_y; 0, v)
    r = ca.sqrt(ca.fmax(Pxx - Pxy ** 2 / v, VAR_FLOOR))  # > 0 for any P >= 0 (s > 0)
    z = (mx - Pxy * my / v) / r
    Ephi = c * _Phi(-mx / sx) + G * _Phi(z)
    dx = -c * _pdf(mx / sx) / sx + G * _pdf(z) / r
    dy = -my / v * G * _Phi(z) - G * _pdf(z) * Pxy / (v * r)
    return Ephi, dx, dy


def system(task: SpiderTask, side: str) -> StochasticSystem:
    """The SDE with the full landscape and its Gaussian moments over it (side, 'right' or
    'left', names the system after the target it is planned for)."""
    if side not in TARGETS:
        raise ValueError(f"side must be one of {tuple(TARGETS)}, got {side!r}")
    c, s, g = float(task.c), float(task.sigma), float(task.g)
    if not (s > 0 and np.isfinite(g) and g >= 0):
        raise ValueError(f"spider needs sigma > 0 and g >= 0, got sigma={s}, g={g}")

    # c, the bridge width s and the noise g are run-time parameters of the system
    def drift(x, u, t, p):
        phi = ca.if_else(x[0] <= 0, p["c"], bridge(x[1], p["s"]))
        return ca.vertcat(phi * u[0], u[1])

    def gaussian_moments(m, P, u, t, p):
        Ephi, dx, dy = expectations(m, P, p["c"], p["s"])
        b = ca.vertcat(Ephi * u[0], u[1])
        A = ca.vertcat(ca.horzcat(dx * u[0], dy * u[0]), ca.horzcat(0, 0))
        HH = ca.diag(ca.vertcat(0, p["g"] ** 2))
        return b, A, HH

    return StochasticSystem(n=2, m=2, k=1, drift=drift,
                            dispersion=lambda x, u, t, p: ca.vertcat(0, p["g"]),
                            gaussian_moments=gaussian_moments, state_names=("x", "y"),
                            control_names=("u", "v"), name=f"spider_{side}",
                            parameters={"c": c, "s": s, "g": g})


def problem(task: SpiderTask, side: str, propagation: str = "gaussian") -> Problem:
    """Reach the side's target mean in time T with minimal int u^2 + v^2 (eq. 19)."""
    return Problem(system(task, side), T=task.T, N=task.N, m0=[0.0, 0.0],
                   P0=np.diag(np.asarray(task.P0, float)),
                   running_cost={"energy": lambda m, P, u, t: ca.sumsqr(u)},
                   terminal_mean=np.asarray(TARGETS[side]), propagation=propagation)


MODEL = Model(name="spider", task=SpiderTask,
              problems=lambda task, propagation, _: {side: problem(task, side, propagation or "gaussian")
                                                     for side in TARGETS},
              default_propagation="gaussian", positions=(0, 1),
              task_file="spider.yaml", description="drunken spider, two targets: the cheaper is chosen (Section 3.1)")
