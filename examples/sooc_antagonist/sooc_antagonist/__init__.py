"""One joint driven by an antagonist muscle pair (flexor u_f, extensor u_e in [0, 1]) with
signal-dependent motor noise: each muscle's torque noise has a std proportional to its activation.

    I q'' = r F (u_f - u_e) - (k0 + k (u_f + u_e)) q - (b0 + b (u_f + u_e)) q' + noise,
    noise = c r F (u_f dW_f - u_e dW_e)

Co-contraction (u_f + u_e) stiffens the joint against the noise, but raises the noise too.
"""
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from sooc_ros.core import Problem, StochasticSystem, TerminalConstraint
from sooc_ros.models.base import Model

I, R, F, K0, K, B0, B = 0.05, 0.02, 100.0, 0.5, 20.0, 0.05, 1.0  # kg m^2, m, N, N m/rad, N m s/rad


@dataclass
class Task:
    T: float = 0.5          # s
    N: int = 100
    q0: float = 0.0         # rad, at rest
    target: float = 0.5     # rad, reached at rest
    q_var: float = 1e3      # weight of the final angle variance
    c: float = 0.05         # noise std per unit activation
    P0: float = 0.0


def system(c: float) -> StochasticSystem:
    def drift(x, u, t):
        q, dq, s = x[0], x[1], u[0] + u[1]
        return ca.vertcat(dq, (R * F * (u[0] - u[1]) - (K0 + K * s) * q - (B0 + B * s) * dq) / I)

    def dispersion(x, u, t, p):  # signal-dependent: std proportional to each activation
        return ca.vertcat(ca.horzcat(0, 0), p["c"] * R * F / I * ca.horzcat(u[0], -u[1]))

    return StochasticSystem(n=2, m=2, k=2, drift=drift, dispersion=dispersion, name="antagonist",
                            state_names=("q", "q_dot"), control_names=("flexor", "extensor"),
                            parameters={"c": c})


def problems(task: Task, propagation, context) -> dict:
    pb = Problem(system(task.c), T=task.T, N=task.N, m0=[task.q0, 0.0], P0=task.P0 * np.eye(2),
                 running_cost={"effort": lambda m, P, u, t: ca.sumsqr(u)},
                 terminal_cost={"variance": lambda m, P, p: p["q_var"] * P[0, 0]},
                 terminal_constraints=[TerminalConstraint(
                     lambda m, P, p: ca.vertcat(m[0] - p["target"], m[1]), [0, 0], [0, 0], "target")],
                 u_min=0.0, u_max=1.0, propagation=propagation or "linear",
                 parameters={"target": task.target, "q_var": task.q_var})
    return {"reach": pb}


def urdf(task, _) -> str:
    """The joint as a robot (sooc urdf --model antagonist): a 0.3 m segment turning about z."""
    from sooc_ros.models.urdf import Robot

    r = Robot("antagonist")
    r.link("base", ("sphere", 0.03), colour="joint")
    r.joint("q", "revolute", "base", "segment", limits=(-np.pi, np.pi, 0.0, 0.0))
    r.link("segment", ("cylinder", 0.02, 0.3), origin=(0.15, 0.0, 0.0), rpy=(0.0, np.pi / 2, 0.0))
    return r.text()


MODEL = Model(name="antagonist", task=Task, problems=problems, default_propagation="linear",
              positions=(0,), velocities=(1,),
              report=lambda task, plan, _: {"final_angle_std_pred_rad": float(np.sqrt(plan.cov[-1][0, 0])),
                                            "cocontraction": float(np.mean(np.minimum(plan.u[:, 0], plan.u[:, 1])))},
              description="one joint, antagonist muscle pair, signal-dependent noise", urdf=urdf,
              task_file=str(Path(__file__).with_name("antagonist.yaml")))  # what the nodes read
