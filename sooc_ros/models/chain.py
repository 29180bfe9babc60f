"""A chain of k masses for any state dimension: n = 2k states, 2k muscles, 2k noise inputs.

Mass i (1..k) sits between mass i-1 (the wall for i = 1) and mass i+1, joined by springs with a
mild cubic term and pulled by an antagonist muscle pair (flexor f_i, extensor e_i in [0, 1]) whose
co-contraction stiffens it toward its rest position and whose noise is signal-dependent:

    M x_i'' = F (f_i - e_i) - K (f_i + e_i) x_i - b x_i' + s(x_{i-1} - x_i) - s(x_i - x_{i+1})
              + noise,   s(d) = k_s d + k_c d^3,   noise = c F (f_i dW_f,i - e_i dW_e,i)

(x_0 = 0, no spring to the right of mass k). The task moves the last mass to ``target`` at rest
in T seconds, at least effort plus q_var times its final position variance. The state is
(x_1..x_k, v_1..v_k); n_z = n + n(n+1)/2 mean and covariance states, so k sets the size of every
kernel and of the Riccati recursion (k = 7 is a 7-DOF arm's n = 14).
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .base import Model
from .fields import from_mapping
from .urdf import Robot
from ..core import Problem, StochasticSystem, TerminalConstraint

MASS, F_MAX, K_MUSCLE, DAMPING, K_SPRING, K_CUBIC = 1.0, 20.0, 10.0, 2.0, 20.0, 50.0  # kg, N, N/m, N s/m, N/m, N/m^3
MAX_MASSES = 12


@dataclass
class ChainTask:
    k: int = 3              # masses (structure: n = 2k)
    T: float = 0.6          # s
    N: int = 60
    target: float = 0.1     # m, the last mass's final mean position (at rest)
    q_var: float = 1e4      # weight of its final position variance
    c: float = 0.05         # noise std per unit activation
    P0: float = 0.0         # initial variance of each position, m^2

    @classmethod
    def from_dict(cls, d: dict) -> "ChainTask":
        task = from_mapping(cls, d, "chain task")
        if not 1 <= task.k <= MAX_MASSES:
            raise ValueError(f"chain task.k must be in [1, {MAX_MASSES}], got {task.k}")
        for name in ("T", "q_var", "c", "P0"):
            v = getattr(task, name)
            if not (np.isfinite(v) and v >= 0) or (name == "T" and v <= 0):
                raise ValueError(f"chain task.{name} must be finite and {'> 0' if name == 'T' else '>= 0'}, got {v}")
        return task


def system(k: int, c: float = 0.05) -> StochasticSystem:
    k = int(k)
    if not 1 <= k <= MAX_MASSES:
        raise ValueError(f"chain k must be in [1, {MAX_MASSES}], got {k}")

    def spring(d):
        return K_SPRING * d + K_CUBIC * d ** 3

    def drift(x, u, t):
        pos, vel = x[:k], x[k:]
        acc = []
        for i in range(k):
            f, e = u[2 * i], u[2 * i + 1]
            left = pos[i - 1] if i else 0
            force = F_MAX * (f - e) - K_MUSCLE * (f + e) * pos[i] - DAMPING * vel[i] + spring(left - pos[i])
            if i + 1 < k:
                force = force - spring(pos[i] - pos[i + 1])
            acc.append(force / MASS)
        return ca.vertcat(vel, *acc)

    def dispersion(x, u, t, p):
        G = ca.SX.zeros(2 * k, 2 * k)
        for i in range(k):
            G[k + i, 2 * i] = p["c"] * F_MAX / MASS * u[2 * i]
            G[k + i, 2 * i + 1] = -p["c"] * F_MAX / MASS * u[2 * i + 1]
        return G

    names = tuple(f"x{i + 1}" for i in range(k)) + tuple(f"v{i + 1}" for i in range(k))
    controls = tuple(f"{side}{i + 1}" for i in range(k) for side in ("flexor", "extensor"))
    return StochasticSystem(n=2 * k, m=2 * k, k=2 * k, drift=drift, dispersion=dispersion,
                            name=f"chain{k}", state_names=names, control_names=controls,
                            parameters={"c": float(c)})


def problem(task: ChainTask, propagation: str = "taylor1") -> Problem:
    k = int(task.k)
    return Problem(system(k, task.c), T=task.T, N=task.N, m0=np.zeros(2 * k),
                   P0=np.diag([task.P0] * k + [0.0] * k),
                   running_cost={"effort": lambda m, P, u, t: ca.sumsqr(u)},
                   terminal_cost={"variance": lambda m, P, p: p["q_var"] * P[k - 1, k - 1]},
                   terminal_constraints=[TerminalConstraint(
                       lambda m, P, p: ca.vertcat(m[k - 1] - p["target"], m[2 * k - 1]), [0, 0], [0, 0],
                       "target")],
                   u_min=0.0, u_max=1.0, propagation=propagation,
                   parameters={"target": float(task.target), "q_var": float(task.q_var)})


def _report(task: ChainTask, plan, _context) -> dict:
    k = int(task.k)
    return {"final_position_std_pred_m": float(np.sqrt(max(plan.cov[-1][k - 1, k - 1], 0.0))),
            "cocontraction": float(np.mean(np.minimum(plan.u[:, 0::2], plan.u[:, 1::2])))}


SPACING = 0.1  # m between the masses' rest positions in the drawing


def urdf(task: ChainTask) -> str:
    """The k masses as boxes on prismatic joints along x from the wall (joint x_i: mass i's
    displacement from its rest position, SPACING * i from the wall)."""
    k = int(task.k)
    r = Robot(f"chain{k}")
    r.link("wall", ("box", 0.01, 0.1, 0.1), origin=(-0.005, 0.0, 0.0), colour="joint")
    for i in range(1, k + 1):
        r.joint(f"x{i}", "prismatic", "wall", f"mass{i}", xyz=(SPACING * i, 0.0, 0.0), axis=(1.0, 0.0, 0.0),
                limits=(-SPACING / 2, SPACING / 2, F_MAX, 0.0))
        r.link(f"mass{i}", ("box", 0.04, 0.04, 0.04), colour="mass", mass=MASS,
               izz=MASS * 2 * 0.04 ** 2 / 12)  # a 4 cm cube's
    return r.text()


MODEL = Model(name="chain", task=ChainTask,
              problems=lambda task, propagation, _: {"reach": problem(task, propagation or "taylor1")},
              report=_report, task_file="chain.yaml", urdf=lambda task, _: urdf(task),
              description="a chain of k masses with muscle pairs (n = 2k states)")
