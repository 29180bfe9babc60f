"""Two-link, six-muscle planar arm of Section 4 (Katayama & Kawato 1993), eq. 29-37.

State x = (q1, q2, q1_dot, q2_dot) (rad, rad/s), control u = six muscle activations. Every number
comes from config/arm6.yaml. The same CasADi expressions feed the optimiser and the simulator.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import casadi as ca
import numpy as np

from .base import Model
from .fields import from_mapping
from .files import load_yaml, resolve_config
from .urdf import Robot
from ..core import PathConstraint, Problem, StochasticSystem, TerminalConstraint
from ..core import validation as V
from ..scene import BatchScene, PlanScene, circle_points, ellipses_points
from ..settings import setting

JOINTS = ("shoulder", "elbow")
MUSCLES = ("shoulder_flexor", "shoulder_extensor", "elbow_flexor", "elbow_extensor",
           "biarticular_flexor", "biarticular_extensor")
ANTAGONIST_PAIRS = ((0, 1), (2, 3), (4, 5))
# acceleration: G = [0; diag(sigma)] (eq. 36); torque: [0; M(q)^-1 diag(sigma)]; activation
# (signal-dependent): each muscle's tension noise has std activation_sigma * u_i, so
# G = [0; -M(q)^-1 A diag(activation_sigma * u)] with one noise channel per muscle
NOISE_LEVELS = ("acceleration", "torque", "activation")


@dataclass
class Arm6Params:
    """Segment and muscle parameters (SI). A is the 2 x 6 moment-arm matrix."""

    I1: float
    I2: float
    M1: float
    M2: float
    L1: float
    L2: float
    Lg1: float
    Lg2: float
    A: np.ndarray
    r: np.ndarray
    lm_minus_l0: np.ndarray
    k0: float
    k: float
    b0: float
    b: float
    sigma: np.ndarray
    noise_level: str = "acceleration"
    activation_sigma: float = 0.0  # N/sqrt(Hz) of tension noise per unit activation (level activation)
    joint_names: tuple = JOINTS
    muscle_names: tuple = MUSCLES

    @classmethod
    def from_dict(cls, cfg: dict, sigma: Optional[Sequence[float]] = None,
                  noise_level: Optional[str] = None, activation_sigma: Optional[float] = None) -> "Arm6Params":
        try:
            seg, mus, noise = cfg["segments"], cfg["muscles"], cfg.get("noise", {})
            p = cls(
                **{k: float(seg[k]) for k in ("I1", "I2", "M1", "M2", "L1", "L2", "Lg1", "Lg2")},
                A=np.asarray(mus["moment_arms"], float), r=np.asarray(mus["r"], float),
                lm_minus_l0=np.asarray(mus["lm_minus_l0"], float),
                k0=float(mus["k0"]), k=float(mus["k"]), b0=float(mus["b0"]), b=float(mus["b"]),
                sigma=np.asarray(sigma if sigma is not None else noise.get("sigma", [0.5, 0.5]), float),
                noise_level=str(noise_level or noise.get("level", "acceleration")),
                activation_sigma=float(activation_sigma if activation_sigma is not None
                                       else noise.get("activation_sigma", 0.0)),
                joint_names=tuple(cfg.get("joints", JOINTS)),
                muscle_names=tuple(mus.get("names", MUSCLES)),
            )
        except KeyError as exc:
            raise ValueError(f"arm6 parameters: missing key {exc}") from None
        p.validate()
        return p

    def validate(self) -> None:
        if self.A.shape != (2, 6):
            raise ValueError(f"arm6 muscles.moment_arms must be 2x6, got {self.A.shape}")
        for name in ("r", "lm_minus_l0"):
            if getattr(self, name).shape != (6,):
                raise ValueError(f"arm6 muscles.{name} must have 6 entries")
        if self.sigma.shape != (2,) or np.any(self.sigma < 0) or not np.all(np.isfinite(self.sigma)):
            raise ValueError(f"arm6 noise sigma must be 2 finite values >= 0, got {self.sigma}")
        if self.noise_level not in NOISE_LEVELS:
            raise ValueError(f"arm6 noise level must be one of {NOISE_LEVELS}, got {self.noise_level!r}")
        if not (np.isfinite(self.activation_sigma) and self.activation_sigma >= 0):
            raise ValueError(f"arm6 noise activation_sigma must be finite and >= 0, got {self.activation_sigma}")
        for name in ("I1", "I2", "M2", "L1", "L2", "Lg2"):
            if not getattr(self, name) > 0:
                raise ValueError(f"arm6 segments.{name} must be > 0, got {getattr(self, name)}")
        if len(self.joint_names) != 2 or len(self.muscle_names) != 6:
            raise ValueError("arm6 needs 2 joint names and 6 muscle names")


class Arm6:
    """Dynamics, kinematics and impedance of the arm; all functions accept CasADi or numpy input."""

    def __init__(self, params: Arm6Params) -> None:
        self.p = params
        q, dq, u = ca.SX.sym("q", 2), ca.SX.sym("dq", 2), ca.SX.sym("u", 6)
        self._sym = (q, dq, u)
        T = self._tension(q, dq, u)
        tau = -ca.DM(self.p.A) @ T  # arm_model.md: tau = -A T
        self.tension = ca.Function("T", [q, dq, u], [T])
        qdd = ca.solve(self._inertia(q), tau - self._coriolis(q, dq) @ dq)  # eq. 29
        self.forward_dynamics = ca.Function("qdd", [q, dq, u], [qdd])
        self.torque = ca.Function("tau", [q, dq, u], [tau])
        hand = self._hand(q)
        J = ca.jacobian(hand, q)
        v = J @ dq
        a = ca.jacobian(v, q) @ dq + J @ qdd  # hand acceleration of the arm driven by u
        self.hand = ca.Function("hand", [q], [hand])
        self.jacobian = ca.Function("J", [q], [J])
        self.hand_velocity = ca.Function("hand_v", [q, dq], [v])
        self.hand_acceleration = ca.Function("hand_a", [q, dq, u], [a])
        Kq, Bq = -ca.jacobian(tau, q), -ca.jacobian(tau, dq)
        self.joint_stiffness = ca.Function("Kq", [q, dq, u], [Kq])
        self.joint_damping = ca.Function("Bq", [q, dq, u], [Bq])
        self.inertia = ca.Function("M", [q], [self._inertia(q)])
        Jinv = ca.inv(J)  # the hand stiffness's static part: R at zero velocity
        Kx = Jinv.T @ ca.substitute(Kq, dq, ca.DM.zeros(2)) @ Jinv
        # (R, B, hand stiffness) at one node; mapped over a plan's nodes by impedance_along
        self.impedance_fn = ca.Function("impedance", [q, dq, u], [Kq, Bq, Kx])
        self._impedance_maps: dict = {}  # nodes -> impedance_fn mapped over them

    # eq. 30
    def _inertia(self, q):
        p = self.p
        c2 = ca.cos(q[1])
        m11 = p.I1 + p.I2 + p.M2 * p.L1 ** 2 + 2 * p.M2 * p.L1 * p.Lg2 * c2
        m12 = p.I2 + p.M2 * p.L1 * p.Lg2 * c2
        return ca.vertcat(ca.horzcat(m11, m12), ca.horzcat(m12, p.I2))

    # eq. 31
    def _coriolis(self, q, dq):
        h = self.p.M2 * self.p.L1 * self.p.Lg2 * ca.sin(q[1])
        return ca.vertcat(ca.horzcat(-2 * h * dq[1], -h * dq[1]), ca.horzcat(h * dq[0], 0))

    # eq. 33 with l - l_r(u) = (l_m - l_0) - A^T q - r u and l_dot = -A^T q_dot (arm_model.md)
    def _tension(self, q, dq, u):
        p = self.p
        A = ca.DM(p.A)
        lr_minus_l = -ca.DM(p.lm_minus_l0) + A.T @ q + ca.DM(p.r) * u
        ldot = -A.T @ dq
        return (p.k0 + p.k * u) * lr_minus_l - (p.b0 + p.b * u) * ldot

    def _hand(self, q):
        p = self.p
        return ca.vertcat(p.L1 * ca.cos(q[0]) + p.L2 * ca.cos(q[0] + q[1]),
                          p.L1 * ca.sin(q[0]) + p.L2 * ca.sin(q[0] + q[1]))

    # ---------------------------------------------------------------- kinematics
    def inverse_kinematics(self, hand_xy: Sequence[float]) -> np.ndarray:
        """Joint angles (rad) of the elbow-flexed (q2 > 0) solution; ValueError if out of reach."""
        x, y = (float(v) for v in hand_xy)
        L1, L2 = self.p.L1, self.p.L2
        r = float(np.hypot(x, y))
        lo, hi = abs(L1 - L2), L1 + L2
        if not (lo < r < hi):
            raise ValueError(f"hand target ({x:.3f}, {y:.3f}) m is outside the arm's reach: "
                             f"distance {r:.3f} m not in ({lo:.3f}, {hi:.3f}) m")
        c2 = (r ** 2 - L1 ** 2 - L2 ** 2) / (2 * L1 * L2)
        q2 = float(np.arccos(np.clip(c2, -1.0, 1.0)))
        q1 = float(np.arctan2(y, x) - np.arctan2(L2 * np.sin(q2), L1 + L2 * np.cos(q2)))
        return np.array([q1, q2])

    def reach_limits(self) -> tuple[float, float]:
        return abs(self.p.L1 - self.p.L2), self.p.L1 + self.p.L2

    def hand_np(self, q: np.ndarray) -> np.ndarray:
        """Hand positions for joint angles (..., 2) -> (..., 2), vectorised numpy."""
        q = np.asarray(q, float)
        p = self.p
        return np.stack([p.L1 * np.cos(q[..., 0]) + p.L2 * np.cos(q[..., 0] + q[..., 1]),
                         p.L1 * np.sin(q[..., 0]) + p.L2 * np.sin(q[..., 0] + q[..., 1])], axis=-1)

    def jacobian_np(self, q: np.ndarray) -> np.ndarray:
        """The hand Jacobian d hand / d q for joint angles (..., 2) -> (..., 2, 2), vectorised numpy."""
        q = np.asarray(q, float)
        p = self.p
        s1, c1 = np.sin(q[..., 0]), np.cos(q[..., 0])
        s12, c12 = np.sin(q[..., 0] + q[..., 1]), np.cos(q[..., 0] + q[..., 1])
        return np.stack([np.stack([-p.L1 * s1 - p.L2 * s12, -p.L2 * s12], axis=-1),
                         np.stack([p.L1 * c1 + p.L2 * c12, p.L2 * c12], axis=-1)], axis=-2)

    def hand_velocity_np(self, x: np.ndarray) -> np.ndarray:
        """Hand velocity (..., 2) for states (..., 4)."""
        x = np.asarray(x, float)
        p = self.p
        q1, q12 = x[..., 0], x[..., 0] + x[..., 1]
        d1, d12 = x[..., 2], x[..., 2] + x[..., 3]
        return np.stack([-p.L1 * np.sin(q1) * d1 - p.L2 * np.sin(q12) * d12,
                         p.L1 * np.cos(q1) * d1 + p.L2 * np.cos(q12) * d12], axis=-1)

    def hand_covariance(self, q: np.ndarray, Pq: np.ndarray) -> np.ndarray:
        """First-order hand-position covariance J Pq J^T (2 x 2) at joint angles q."""
        J = np.asarray(self.jacobian(q))
        return J @ Pq @ J.T

    def impedance_along(self, mean: np.ndarray, U: np.ndarray) -> tuple:
        """(R, B, K), each (nodes, 2, 2), at the states mean (nodes, >= 4) under controls U
        (nodes, 6): one call of impedance_fn mapped over the nodes (no Python loop per node)."""
        n = mean.shape[0]
        f = self._impedance_maps.get(n)
        if f is None:
            f = self._impedance_maps[n] = self.impedance_fn.map(n)
        out = f(mean[:, :2].T, mean[:, 2:4].T, U.T)
        # each output is the nodes' 2 x 2 blocks side by side: [M_0 M_1 ...] (2, 2 n)
        return tuple(np.asarray(o).reshape(2, n, 2).transpose(1, 0, 2) for o in out)

    def hand_stiffness(self, q: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Hand stiffness K_x = J^-T K_q J^-1 (N/m), static (zero-velocity) part."""
        J = np.asarray(self.jacobian(q))
        Kq = np.asarray(self.joint_stiffness(q, np.zeros(2), u))
        Jinv = np.linalg.inv(J)
        return Jinv.T @ Kq @ Jinv

    def stiffness_ellipse(self, q: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(semi-axes (2,) in N/m, axis directions as columns (2, 2)) of the hand stiffness."""
        K = self.hand_stiffness(q, u)
        w, V = np.linalg.eigh(0.5 * (K + K.T))
        return w, V

    # ---------------------------------------------------------------- SDE (eq. 34-36)
    def system(self) -> StochasticSystem:
        p = self.p

        def drift(x, u, t):
            return ca.vertcat(x[2:4], self.forward_dynamics(x[:2], x[2:4], u))

        def dispersion(x, u, t, par):  # the noise magnitudes are a run-time parameter
            if p.noise_level == "activation":  # signal-dependent: one channel per muscle
                S = ca.solve(self._inertia(x[:2]), -ca.DM(p.A) @ ca.diag(par["activation_sigma"] * u))
                return ca.vertcat(ca.SX.zeros(2, 6), S)
            S = ca.diag(par["sigma"])
            if p.noise_level == "torque":
                S = ca.solve(self._inertia(x[:2]), S)
            return ca.vertcat(ca.SX.zeros(2, 2), S)

        names = tuple(p.joint_names) + tuple(f"{j}_velocity" for j in p.joint_names)
        return StochasticSystem(n=4, m=6, k=6 if p.noise_level == "activation" else 2, drift=drift,
                                dispersion=dispersion, state_names=names, control_names=tuple(p.muscle_names),
                                name="arm6", parameters={"sigma": np.asarray(p.sigma, float),
                                                         "activation_sigma": float(p.activation_sigma)})


@dataclass
class Impedance:
    """The impedance a plan creates at each node k = 0..N (u_k held; the last node uses u_{N-1}):
    joint stiffness R = -d tau/dq (N m/rad) and damping B = -d tau/dq_dot (N m s/rad) at the
    predicted mean, hand stiffness J^-T R J^-1 (N/m, no external load)."""

    joint_stiffness: np.ndarray  # (N+1, 2, 2)
    joint_damping: np.ndarray  # (N+1, 2, 2)
    hand_stiffness: np.ndarray  # (N+1, 2, 2)


def mean_hand_stiffness(imp: Impedance) -> list:
    """Time average of the hand stiffness's eigenvalues [min, max] (N/m)."""
    w = np.linalg.eigvalsh(0.5 * (imp.hand_stiffness + np.swapaxes(imp.hand_stiffness, 1, 2)))
    return w.mean(axis=0).tolist()


def impedance(arm: "Arm6", mean: np.ndarray, u: np.ndarray) -> Impedance:
    """The plan's impedance along its predicted mean (N+1, 4) under its controls u (N, 6)."""
    mean, u = np.asarray(mean, float), np.asarray(u, float)
    return Impedance(*arm.impedance_along(mean, np.vstack([u, u[-1:]])))


DEFINITIONS = {
    "cocontraction_index": "time average of sum over the three antagonist pairs of min(u_flexor, u_extensor)",
    "hit_rate": "fraction of end points (hand at T) within hit_radius_m of the target",
    "endpoint_std_pred_m": "sqrt(diag(J P_q(T) J^T)) of the plan (m)",
    "endpoint_std_mc_m": "per-axis sample std of the simulated end points (m)",
    "effort": "integral of u^T u dt",
    "hand_stiffness_mean_N_per_m": "time average of the eigenvalues (min, max) of the hand stiffness "
                                   "J^-T R J^-1 at the predicted mean, R = -dtau/dq (N/m)",
}


def endpoint_std_pred(arm: "Arm6", mean_T: np.ndarray, cov_T: np.ndarray) -> np.ndarray:
    """Predicted per-axis std (m) of the hand at T from the plan's final mean (n,) and covariance."""
    return np.sqrt(np.clip(np.diag(arm.hand_covariance(mean_T[:2], cov_T[:2, :2])), 0, None))


def endpoint_stats(arm: "Arm6", x_T: np.ndarray, target, radius: float) -> dict:
    """Statistics of simulated final states x_T (S, n) against the hand target (m)."""
    ends = arm.hand_np(np.asarray(x_T)[:, :2])
    target = np.asarray(target, float)
    return {
        "endpoint_mean_m": ends.mean(0).tolist(),
        "endpoint_std_mc_m": ends.std(0, ddof=1).tolist(),
        "endpoint_mean_error_m": float(np.linalg.norm(ends.mean(0) - target)),
        "hit_rate": float(np.mean(np.linalg.norm(ends - target, axis=1) <= radius)),
        "hit_radius_m": float(radius),
    }


def cocontraction_index(u: np.ndarray) -> float:
    """Time average of sum over the three antagonist pairs of min(u_flexor, u_extensor)."""
    u = np.asarray(u, float)
    return float(np.mean(sum(np.minimum(u[:, a], u[:, b]) for a, b in ANTAGONIST_PAIRS)))


def effort(u: np.ndarray, dt: float) -> float:
    """Integral of u^T u over the plan (piecewise constant u), in activation^2 s."""
    return float(np.sum(np.asarray(u) ** 2) * dt)


@dataclass
class ReachingTask:
    """The Fig. 3 task (SI units); see config/arm_reaching.yaml for the meaning of each field."""

    # the fields made with setting() are the planner node's task.* parameters (sooc_ros.settings)
    T: float = setting(0.6, "movement duration (s)", 0.05, 10.0)
    N: int = setting(60, "number of control intervals", 4, 400)
    start_hand: tuple = (0.0, 0.2)
    target_hand: tuple = setting((0.0, 0.4), "hand target (m) used until a target message arrives",
                                 -1.0, 1.0)
    P0: object = setting(0.0, "initial covariance used until initial_covariance arrives: one number "
                         "v (v times the identity) or the 4x4 matrix row-major", -10.0, 10.0,
                         to_param=lambda P: [float(x) for x in np.asarray(P, float).reshape(-1)],
                         from_param=lambda v: float(v[0]) if len(v) == 1 else tuple(map(float, v)))
    q_var: float = setting(1e4, "variance weight of eq. 37", 0.0, 1e8)
    q_var_diag: tuple = setting((1.0, 1.0, 1e-3, 1e-3), "weights of the final variances of (q1, q2, "
                                "q1_dot, q2_dot) in the variance cost, times q_var", 0.0, 1e6)
    alpha: float = setting(1.0, "hand-acceleration cost weight", 0.0, 1e6)
    sigma: Optional[tuple] = setting((0.5, 0.5), "noise magnitude per joint (rad/s^2/sqrt(Hz) at "
                                     "acceleration level)", 0.0, 100.0)
    noise_level: Optional[str] = setting("acceleration", "acceleration, torque or activation "
                                         "(signal-dependent: activation_sigma)", choices=NOISE_LEVELS)
    activation_sigma: float = setting(0.0, "noise_level activation: tension-noise std per unit activation "
                                      "of each muscle (N/sqrt(Hz))", 0.0, 1e4)
    u_min: float = setting(0.0, "lower activation bound", 0.0, 100.0)
    u_max: float = setting(1.0, "upper activation bound (inf = none)", 0.0, float("inf"))
    hold: float = setting(0.0, "post-movement hold (s), the last part of T: from T - hold on, the "
                          "hand's mean stays at the target at rest (an equality at every node) and "
                          "the variance cost is q_var times the time-average of tr(Qbar P) over the "
                          "hold instead of its value at T (Harris & Wolpert 1998); 0: no hold",
                          0.0, 10.0)
    hand_var_max: float = setting(0.0, "bound on the hand's final variance tr(J P_q J^T) at T "
                                  "(m^2; a terminal inequality, the variance as a constraint "
                                  "rather than a cost); 0: none", 0.0, 1.0)

    @classmethod
    def from_dict(cls, d: dict) -> "ReachingTask":
        return from_mapping(cls, d, "arm reaching task")


COV_LIMIT = 10.0  # |entry| of an initial covariance a request or task.P0 may have


def initial_covariance(P0, field: str = "task.P0") -> np.ndarray:
    """A task's P0 (one number: times the identity; 16 numbers: row-major) as a 4x4 covariance
    with entries <= COV_LIMIT in magnitude (else ValueError naming field)."""
    P = np.asarray(P0, float)
    P = P.reshape(-1)[0] * np.eye(4) if P.size == 1 else (P.reshape(4, 4) if P.size == 16 else P)
    P = V.as_covariance(P, 4, field)
    if np.max(np.abs(P)) > COV_LIMIT:
        raise ValueError(f"{field} entries must be <= {COV_LIMIT:g} in magnitude, got {np.max(np.abs(P)):.3g}")
    return P


def reaching_problem(arm: Arm6, task: ReachingTask, propagation: str = "taylor1",
                     start_state: Optional[np.ndarray] = None) -> Problem:
    """The SOOC problem of eq. 37: effort + alpha |hand acc|^2, tr(Qbar P(T)), fixed final mean.

    The hand target is the problem parameter ``target`` (2,), so a built solver re-plans for a new
    target without a rebuild; the start is m0 (joint state from IK of start_hand unless given).
    """
    if task.q_var < 0 or task.alpha < 0:
        raise ValueError(f"q_var and alpha must be >= 0, got {task.q_var}, {task.alpha}")
    system = arm.system()
    m0 = np.asarray(start_state, float) if start_state is not None else \
        np.concatenate([arm.inverse_kinematics(task.start_hand), [0.0, 0.0]])
    arm.inverse_kinematics(task.target_hand)  # reach check
    P0 = initial_covariance(task.P0)
    q_diag = np.asarray(task.q_var_diag, float)
    if q_diag.shape != (4,) or np.any(q_diag < 0):
        raise ValueError(f"q_var_diag must be 4 values >= 0, got {task.q_var_diag}")

    # weights and target are parameters: a built solver takes new values without a compile
    def acc2(m, P, u, t, p):
        a = arm.hand_acceleration(m[:2], m[2:4], u)
        return p["alpha"] * ca.sumsqr(a)

    def variance(m, P, p):  # tr(Qbar P), Qbar = q_var diag(q_var_diag)
        return p["q_var"] * ca.dot(p["q_var_diag"], ca.diag(P))

    running = {"effort": lambda m, P, u, t: ca.sumsqr(u), "smoothness": acc2}
    terminal = {"variance": variance}
    at_rest = lambda m, p: ca.vertcat(arm.hand(m[:2]) - p["target"], m[2:4])  # noqa: E731
    target = TerminalConstraint(fn=lambda m, P, p: at_rest(m, p), lb=np.zeros(4), ub=np.zeros(4), name="target")
    constraints, paths = [target], []
    hold, h = float(task.hold), task.T / task.N
    if not (np.isfinite(hold) and 0.0 <= hold <= task.T - 2 * h):
        raise ValueError(f"task.hold must be in [0, T - 2 T/N] = [0, {task.T - 2 * h:g}] s, got {task.hold}")
    if hold > 0:
        start = task.T - hold - h / 4  # nodes t_k >= T - hold (h/4: below the first, above the one before)

        def in_hold(t):
            return ca.if_else(t >= start, 1.0, 0.0)

        terminal = {}
        running["variance"] = lambda m, P, u, t, p: in_hold(t) * variance(m, P, p) / hold
        paths.append(PathConstraint(lambda m, u, t, p: in_hold(t) * at_rest(m, p), np.zeros(4), np.zeros(4),
                                    "hold"))
    bound = float(task.hand_var_max)
    if not (np.isfinite(bound) and bound >= 0):
        raise ValueError(f"task.hand_var_max must be finite and >= 0, got {task.hand_var_max}")
    if bound > 0:
        def hand_var(m, P):
            J = arm.jacobian(m[:2])
            return ca.trace(J @ P[:2, :2] @ J.T)
        constraints.append(TerminalConstraint(hand_var, [-np.inf], [bound], "hand_var_max"))
    return Problem(system, T=task.T, N=task.N, m0=m0, P0=P0, running_cost=running,
                   terminal_cost=terminal, propagation=propagation, u_min=task.u_min,
                   u_max=task.u_max, terminal_constraints=constraints, path_constraints=paths,
                   parameters={"target": np.asarray(task.target_hand, float),
                               "q_var": float(task.q_var), "q_var_diag": q_diag,
                               "alpha": float(task.alpha)})


def load_arm(model_parameters="arm6.yaml", relative_to=None, sigma=None, noise_level=None,
             activation_sigma=None) -> Arm6:
    """The arm of a model parameter file (a path, or a file in the package's config/), with the
    noise overridden where given."""
    cfg = load_yaml(resolve_config(model_parameters, relative_to))
    return Arm6(Arm6Params.from_dict(cfg, sigma=sigma, noise_level=noise_level, activation_sigma=activation_sigma))


def _load(config: dict, folder, task: ReachingTask) -> Arm6:
    return load_arm(config.get("model_parameters", "arm6.yaml"), folder, task.sigma, task.noise_level,
                    task.activation_sigma)


def _report(task: ReachingTask, plan, arm: Arm6) -> dict:
    target = plan.meta.get("target", task.target_hand)
    hand = arm.hand_np(plan.mean[-1, :2]).tolist()
    return {"endpoint_hand_m": hand, "endpoint_mean_m": hand, "target_m": [float(x) for x in target],
            "endpoint_std_pred_m": endpoint_std_pred(arm, plan.mean[-1], plan.cov[-1]).tolist(),
            "cocontraction_index": cocontraction_index(plan.u), **_hold_report(task, plan, arm)}


def _hold_report(task: ReachingTask, plan, arm: Arm6) -> dict:
    """With a hold: co-contraction during the movement and during the hold, and the hand's
    predicted std over the hold (the root mean square of each node's, per axis)."""
    if not task.hold > 0:
        return {}
    h = plan.t[1] - plan.t[0]
    k = int(np.argmax(plan.t >= plan.t[-1] - task.hold - h / 4))  # the hold's first node
    std = np.array([endpoint_std_pred(arm, plan.mean[i], plan.cov[i]) for i in range(k, plan.N + 1)])
    return {"cocontraction_index_movement": cocontraction_index(plan.u[:k]),
            "cocontraction_index_hold": cocontraction_index(plan.u[k:]),
            "hand_std_hold_rms_m": np.sqrt(np.mean(std ** 2, axis=0)).tolist()}


def _check(task: ReachingTask, arm: Arm6, field: str, value) -> None:
    """The arm's request checks: joint angles in [-2pi, 2pi] rad, velocities in [-50, 50] rad/s,
    covariance entries <= COV_LIMIT, a hand target inside the reach."""
    value = np.asarray(value, float)
    if field == "initial_state":
        if np.any(np.abs(value[:2]) > 2 * np.pi):
            raise ValueError(f"initial_state.position must lie in [-2pi, 2pi] rad, got {value[:2].tolist()}")
        if np.any(np.abs(value[2:]) > 50.0):
            raise ValueError(f"initial_state.velocity must lie in [-50, 50] rad/s, got {value[2:].tolist()}")
    elif field == "initial_covariance" or field.endswith("covariance"):
        if np.max(np.abs(value)) > COV_LIMIT:
            raise ValueError(f"{field} entries must be <= {COV_LIMIT:g} in magnitude, got "
                             f"{np.max(np.abs(value)):.3g}")
    elif field == "target":
        arm.inverse_kinematics(value)  # raises "outside the arm's reach"


def _controls_report(task: ReachingTask, arm: Arm6, mean: np.ndarray, u: np.ndarray) -> dict:
    return {"cocontraction_index": cocontraction_index(u),
            "hand_stiffness_mean_N_per_m": mean_hand_stiffness(impedance(arm, mean, u))}


def _outputs(task: ReachingTask, plan, arm: Arm6) -> dict:
    imp = impedance(arm, plan.mean, plan.u)
    return {"stiffness": imp.joint_stiffness, "hand_stiffness": imp.hand_stiffness}


# ---------------------------------------------------------------- drawings (scene.py's data)
def arm_points(arm: Arm6, q) -> np.ndarray:
    """(3, 2): shoulder, elbow, hand for joint angles q (rad)."""
    q = np.asarray(q, float)
    elbow = arm.p.L1 * np.array([np.cos(q[0]), np.sin(q[0])])
    return np.vstack([[0.0, 0.0], elbow, arm.hand_np(q[:2])])


def plan_scene(arm: Arm6, mean: np.ndarray, cov: Optional[np.ndarray], target=None,
               hit_radius: float = 0.01, ellipses: int = 6) -> PlanScene:
    """Hand path, 2-sigma hand ellipses, target circle, arm at start and end, in the shoulder
    frame (m): mean (K, 4), cov (K, 4, 4) or None, target (2,) m or None."""
    mean = np.asarray(mean, float)
    K = mean.shape[0]
    nodes = sorted(set(np.linspace(0, K - 1, max(2, ellipses)).round().astype(int).tolist()))
    ells = []
    if cov is not None:  # the hand covariances J P_q J^T at the drawn nodes, at once
        J = arm.jacobian_np(mean[nodes, :2])
        S = J @ np.asarray(cov, float)[nodes, :2, :2] @ np.swapaxes(J, -1, -2)
        centers = arm.hand_np(mean[nodes, :2])
        drawn = np.trace(S, axis1=1, axis2=2) > 1e-14  # a known position (P = 0 at the start) has none
        ells = list(ellipses_points(centers[drawn], S[drawn])) if drawn.any() else []
    return PlanScene(path=arm.hand_np(mean[:, :2]), ellipses=ells,
                     target=None if target is None else circle_points(target, hit_radius),
                     arm_start=arm_points(arm, mean[0, :2]), arm_end=arm_points(arm, mean[-1, :2]))


def batch_scene(arm: Arm6, paths: np.ndarray, max_paths: int = 20) -> BatchScene:
    """The hand's end points and first paths of joint-space trials paths (S, K, 4)."""
    paths = np.asarray(paths, float)
    return BatchScene(endpoints=arm.hand_np(paths[:, -1, :2]),
                      paths=[arm.hand_np(p[:, :2]) for p in paths[:max_paths]])


def urdf(arm: Arm6) -> str:
    """The arm in the shoulder frame (markers' frame): a revolute joint per joint name about z,
    the upper arm (L1) and forearm (L2) along x at zero angle, the hand a fixed frame at the
    forearm's end (the model's hand position). Kinematics only: no inertials (the paper's I1,
    I2 with M, Lg do not make a rigid body's inertia about its centre of mass: I1 < M1 Lg1^2)."""
    p = arm.p
    r = Robot("arm6")
    r.link("shoulder", ("sphere", 0.03), colour="joint")
    for name, parent, child, L, at in ((p.joint_names[0], "shoulder", "upper_arm", p.L1, 0.0),
                                       (p.joint_names[1], "upper_arm", "forearm", p.L2, p.L1)):
        r.joint(name, "revolute", parent, child, xyz=(at, 0.0, 0.0), limits=(-np.pi, np.pi, 0.0, 0.0))
        r.link(child, ("cylinder", 0.02, L), origin=(L / 2, 0.0, 0.0), rpy=(0.0, np.pi / 2, 0.0))
    r.joint("hand", "fixed", "forearm", "hand", xyz=(p.L2, 0.0, 0.0))
    r.link("hand", ("sphere", 0.025), colour="joint")
    return r.text()


MODEL = Model(name="arm6", task=ReachingTask,
              problems=lambda task, propagation, arm: {"reach": reaching_problem(arm, task, propagation or "taylor1")},
              load=_load, report=_report, positions=(0, 1), velocities=(2, 3),
              task_file="arm_reaching.yaml", file_keys=("model_parameters",),
              check=_check, outputs=_outputs, output_names=("stiffness", "hand_stiffness"),
              scene=lambda task, plan, arm, target: plan_scene(
                  arm, plan.mean, plan.cov, plan.meta.get("target", task.target_hand) if target is None else target),
              batch_scene=lambda task, paths, arm: batch_scene(arm, paths), frame="shoulder",
              endpoint=lambda task, arm, X: arm.hand_np(np.asarray(X)[..., :2]),
              endpoint_covariance=lambda task, arm, m, P: arm.hand_covariance(m[:2], P[:2, :2]),
              endpoint_unit="m", controls_report=_controls_report, definitions=DEFINITIONS,
              urdf=lambda task, arm: urdf(arm), description="two-link arm, six muscles (Section 3.3)")
