"""The drunken spider of Section 3.1 (eq. 18-19).

dx = phi(x, y) u dt, dy = v dt + g dw, with the landscape phi = c for x <= 0 and
phi(y) = exp(-y^2 / (2 s^2)) / (s sqrt(2 pi)) for x > 0 (a narrow bridge of width s).
Each target is solved on its side of the plane with the Gaussian expectations in closed form:
under y ~ N(m_y, P_yy), E[phi(y)] = N(m_y; 0, s^2 + P_yy) and E[phi'(y)] = -m_y/(s^2+P_yy) E[phi].

Deviation from the paper as printed: eq. 18 reads phi = s / sqrt(2 pi) exp(-y^2 / (2 s^2)); we use
1 / (s sqrt(2 pi)), the only reading consistent with its Fig. 1B (a bridge whose speed factor
peaks at 40 for s = 0.01, above the c = 4 of the left half-plane).

Where the method misses: on the midline E[phi'] = 0, so the statistical linearisation predicts no
spread of x from the spread of y, while the true SDE spreads x strongly on the narrow bridge (at
g = 1, right target: predicted final std of x 0.032, Monte Carlo about 0.5). The Monte Carlo of
`sooc reproduce fig1` simulates the whole landscape (phi switching at x = 0), as the paper's
figure does; each plan's prediction uses its own side's expectations.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import Model
from .fields import from_mapping
from ..core import Problem, StochasticSystem

TARGETS = {"right": (1.0, 0.0), "left": (-2.0, 0.0)}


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


def system(task: SpiderTask, side: str) -> StochasticSystem:
    """The SDE with the full landscape; gaussian_moments of the given side ('right' or 'left')."""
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
        if side == "left":
            Ephi, Edphi = p["c"], 0.0
        else:
            var = p["s"] ** 2 + P[1, 1]
            Ephi = ca.exp(-m[1] ** 2 / (2 * var)) / ca.sqrt(2 * np.pi * var)
            Edphi = -m[1] / var * Ephi
        b = ca.vertcat(Ephi * u[0], u[1])
        A = ca.vertcat(ca.horzcat(0, Edphi * u[0]), ca.horzcat(0, 0))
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
