"""Open-loop stiffness control of Section 3.2: dx = u x dt + g dW (eq. 23).

Cost (24) E[int (u x)^2 + q x^2 dt + q_f x_T^2] has the LQG gain of eq. (22) as optimum;
cost (27) E[int u^2 + q x^2 dt + q_f x_T^2] gives an optimum that depends on the noise g.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import Model
from .fields import from_mapping
from ..core import Problem, StochasticSystem

COSTS = ("cost24", "cost27")


def system(g: float) -> StochasticSystem:
    if not (np.isfinite(g) and g >= 0):
        raise ValueError(f"g must be finite and >= 0, got {g}")
    # the noise magnitude g is a run-time parameter of the system
    return StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u * x,
                            dispersion=lambda x, u, t, p: p["g"], state_names=("x",),
                            control_names=("u",), name="stiffness1d", parameters={"g": float(g)})


def lqg_gain(t, q: float, q_f: float, T: float) -> np.ndarray:
    """k(t) solving k' = q - k^2, k(T) = -q_f (eq. 22), in closed form (q > 0, q_f >= 0).

    q_f < sqrt(q): -sqrt(q) tanh(sqrt(q)(T - t) + atanh(q_f/sqrt(q))) (the paper's case);
    q_f = sqrt(q): -sqrt(q); q_f > sqrt(q): -sqrt(q) coth(sqrt(q)(T - t) + acoth(q_f/sqrt(q))).
    """
    if not (q > 0 and q_f >= 0):
        raise ValueError(f"lqg_gain needs q > 0 and q_f >= 0, got q={q}, q_f={q_f}")
    sq = np.sqrt(q)
    s = sq * (T - np.asarray(t, float))
    r = q_f / sq
    if np.isclose(r, 1.0):
        return np.full_like(s, -sq)
    if r < 1:
        return -sq * np.tanh(s + np.arctanh(r))
    return -sq / np.tanh(s + np.arctanh(1.0 / r))


def closed_loop_variance(t, k, g: float, P0: float = 0.0) -> np.ndarray:
    """P(t) of dx = k(t) x dt + g dW (LQG closed loop) by RK4 on P' = 2kP + g^2; k on the grid t."""
    t, k = np.asarray(t, float), np.asarray(k, float)
    P = np.empty_like(t)
    P[0] = P0
    for i in range(len(t) - 1):
        h, ka, kb = t[i + 1] - t[i], k[i], k[i + 1]
        km = 0.5 * (ka + kb)
        f = lambda p, kk: 2 * kk * p + g ** 2  # noqa: E731
        k1 = f(P[i], ka)
        k2 = f(P[i] + h / 2 * k1, km)
        k3 = f(P[i] + h / 2 * k2, km)
        k4 = f(P[i] + h * k3, kb)
        P[i + 1] = P[i] + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return P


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
    # the weights q and q_f are parameters: a built solver takes new values without a compile
    if task.cost == "cost24":
        running = lambda m, P, u, t, p: (m[0] ** 2 + P[0, 0]) * (u[0] ** 2 + p["q"])  # eq. 26
    else:
        running = lambda m, P, u, t, p: u[0] ** 2 + p["q"] * (m[0] ** 2 + P[0, 0])
    return Problem(system(task.g), T=task.T, N=task.N, m0=[task.m0], P0=[[task.P0]],
                   running_cost=running,
                   terminal_cost=lambda m, P, p: p["q_f"] * (m[0] ** 2 + P[0, 0]),
                   propagation=propagation,
                   parameters={"q": float(task.q), "q_f": float(task.q_f)},
                   # a stabilising guess: from u = 0 Ipopt's first steps reach gains where RK4 on
                   # dP/dt = 2uP + g^2 is unstable (|2 u h| > 2.78) and it never recovers
                   u_guess=-1.0)


MODEL = Model(name="stiffness1d", task=StiffnessTask,
              problems=lambda task, propagation, _: {task.cost: problem(task, propagation or "taylor1")},
              positions=(0,), task_file="stiffness1d.yaml", description="open-loop stiffness control (Section 3.2)")
