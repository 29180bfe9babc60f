"""Open-loop stiffness control of Section 3.2: dx = u x dt + g dW (eq. 23).

Cost (24) E[int (u x)^2 + q x^2 dt + q_f x_T^2] has the LQG gain of eq. (22) as optimum;
cost (27) E[int u^2 + q x^2 dt + q_f x_T^2] gives an optimum that depends on the noise g.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .fields import from_mapping
from ..core import Problem, StochasticSystem

COSTS = ("cost24", "cost27")


def system(g: float) -> StochasticSystem:
    if not (np.isfinite(g) and g >= 0):
        raise ValueError(f"g must be finite and >= 0, got {g}")
    return StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u * x,
                            dispersion=lambda x, u, t: ca.DM([[g]]), state_names=("x",),
                            control_names=("u",), name="stiffness1d")


def lqg_gain(t, q: float, q_f: float, T: float) -> np.ndarray:
    """k(t) solving k' = q - k^2, k(T) = -q_f (eq. 22), closed form for 0 <= q_f < sqrt(q)."""
    sq = np.sqrt(q)
    if not (0 <= q_f < sq):
        raise ValueError(f"closed form needs 0 <= q_f < sqrt(q), got q_f={q_f}, sqrt(q)={sq}")
    return -sq * np.tanh(sq * (T - np.asarray(t, float)) + np.arctanh(q_f / sq))


@dataclass
class StiffnessTask:
    cost: str = "cost24"
    q: float = 4.0
    q_f: float = 1.0
    g: float = 0.5
    T: float = 2.0
    N: int = 200
    m0: float = 1.0
    P0: float = 0.1

    @classmethod
    def from_dict(cls, d: dict) -> "StiffnessTask":
        return from_mapping(cls, d, "stiffness1d task")


def problem(task: StiffnessTask, propagation: str = "taylor1") -> Problem:
    """Cost (24) (eq. 26 on the moments) or cost (27) on the moments of eq. 25."""
    if task.cost not in COSTS:
        raise ValueError(f"cost must be one of {COSTS}, got {task.cost!r}")
    q, qf = float(task.q), float(task.q_f)
    if task.cost == "cost24":
        running = lambda m, P, u, t: (m[0] ** 2 + P[0, 0]) * (u[0] ** 2 + q)  # eq. 26
    else:
        running = lambda m, P, u, t: u[0] ** 2 + q * (m[0] ** 2 + P[0, 0])
    return Problem(system(task.g), T=task.T, N=task.N, m0=[task.m0], P0=[[task.P0]],
                   running_cost=running, terminal_cost=lambda m, P: qf * (m[0] ** 2 + P[0, 0]),
                   propagation=propagation,
                   # a stabilising guess: from u = 0 Ipopt's first steps reach gains where RK4 on
                   # dP/dt = 2uP + g^2 is unstable (|2 u h| > 2.78) and it never recovers
                   u_guess=-1.0)
