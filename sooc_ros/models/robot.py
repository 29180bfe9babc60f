"""Any rigid-body robot from its URDF (model ``urdf``): joint torques with additive or
signal-dependent torque noise, the end effector to a target at rest.

The task names the URDF (a file, or a robot of the ``example-robot-data`` package such as
``panda`` or ``ur5``), the joints to actuate (default: every movable joint) and the end-effector
frame (default: the last link of the chain). Joints not actuated are fixed at zero (the reduced
URDF, also what ``sooc urdf`` prints). The dynamics are adam's (``adam-robotics``: CasADi CRBA
and RNEA from the URDF, fixed base, gravity -9.80665 m/s^2 along the root's z):

    q'' = M(q)^-1 (tau - h(q, q')),   dq'' = M(q)^-1 diag(sigma) dW           (additive)
                                      dq'' = M(q)^-1 diag(sigma |tau|) dW      (noise: signal)

with M(q) the URDF's mass matrix plus ``armature`` on its diagonal: each joint's reflected rotor
inertia, kg m^2 (URDFs give none; a motor's rotor inertia times its gear ratio squared).

State (q, q'), controls the joint torques tau (N m) within +-tau_max (default the URDF's effort
limits), or with ``actuation: antagonistic`` a variable-stiffness pair per joint (the paper's
co-contraction on a robot): activations u+, u- in [0, 1], torque tau_max (u+ - u-) minus the
stiffness k0 + k_activation (u+ + u-) times q - q_rest, noise per activation when
signal-dependent. Cost: r * |tau|^2 integrated, plus q_var * tr(J P_qq J^T) at T (J the end effector's
position Jacobian: its predicted positional variance, m^2). The end effector's mean reaches
``target`` (m, in the root frame) at rest, in the coordinates its joints move (a planar arm's
constant z is not a constraint); with ``joint_limits`` the mean joint positions stay within the
URDF's limits, else the report's ``joint_limit_margin`` (rad or m, negative: outside) says how
near the plan comes to them.
"""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import casadi as ca
import numpy as np

from .base import Model
from .fields import from_mapping
from ..core import COVARIANCE_STEPS, Problem, StochasticSystem, TerminalConstraint
from ..core.quiet import silenced

__all__ = ["RobotTask", "RobotDynamics", "find_urdf", "reduced_urdf", "MODEL"]

GRAVITY = 9.80665  # m/s^2, along -z of the root frame
MOVABLE = ("revolute", "continuous", "prismatic")
NOISE = ("additive", "signal")
ACTUATION = ("torque", "antagonistic")
# example-robot-data robots by a short name (else <name>_description/urdf/<name>.urdf is tried)
KNOWN = {"panda": "panda_description/urdf/panda.urdf", "ur5": "ur_description/urdf/ur5_robot.urdf",
         "ur3": "ur_description/urdf/ur3_robot.urdf", "ur10": "ur_description/urdf/ur10_robot.urdf",
         "z1": "z1_description/urdf/z1.urdf", "so100": "so_arm_description/urdf/so100.urdf"}


@dataclass
class RobotTask:
    urdf: str = "panda"      # a URDF file (beside the task file, or a path) or an example-robot-data robot
    joints: str = ""         # the actuated joints, comma-separated ("" every movable joint)
    end_effector: str = ""   # its frame (a link; "" the last link of the actuated chain)
    q0: tuple = ()           # initial joint positions, rad or m (() zeros)
    target: tuple = ()       # the end effector's final mean position, m, root frame (3 numbers)
    T: float = 0.8           # s
    N: int = 60
    r: float = 1.0           # effort weight, (N m)^-2 s^-1
    q_var: float = 1e3       # weight of the end effector's final positional variance, m^-2
    sigma: float = 0.005     # torque noise std, N m / sqrt(s) (noise: signal: per N m of torque)
    noise: str = "additive"  # additive | signal
    tau_max: float = 0.0     # torque bound, N m (0: each joint's URDF effort limit)
    # torque: the controls are the joint torques; antagonistic: a variable-stiffness pair per joint,
    # activations u+ and u- in [0, 1], torque tau_max (u+ - u-) - (k0 + k_activation (u+ + u-)) (q - q_rest)
    actuation: str = "torque"
    k0: float = 0.0          # N m/rad, the pair's stiffness at rest (antagonistic)
    k_activation: float = 20.0  # N m/rad per unit of summed activation (antagonistic)
    q_rest: tuple = ()       # rad, the pair's rest posture (() q0)
    P0: float = 0.0          # initial variance of each joint position, rad^2
    # reflected rotor inertia added to M(q)'s diagonal, kg m^2 (or kg for a prismatic joint): one
    # number for every joint or one per joint; () none, as the URDF has it
    armature: tuple = ()
    # keep the mean joint positions within the URDF's limits at every node after the start (bounds
    # on the mean states, which the Riccati IPM keeps); the report says how near the plan comes
    joint_limits: bool = False
    # how each interval integrates the covariance (core.integrate): congruent keeps it positive
    # semidefinite for any step (a robot's fast joints made RK4's indefinite, the variance cost
    # unbounded below); rk4: RK4 on the Lyapunov equation
    covariance_step: str = "congruent"

    @classmethod
    def from_dict(cls, d: dict) -> "RobotTask":
        d = dict(d)
        if isinstance(d.get("joints"), (list, tuple)):
            if not all(isinstance(j, str) and j and "," not in j for j in d["joints"]):
                raise ValueError(f"urdf task.joints must be joint names, got {d['joints']!r}")
            d["joints"] = ",".join(d["joints"])
        for name in ("urdf", "joints", "end_effector", "noise", "covariance_step"):
            if name in d and not isinstance(d[name], str):
                raise ValueError(f"urdf task.{name} must be a string, got {d[name]!r}")
        task = from_mapping(cls, d, "urdf task")
        if task.noise not in NOISE:
            raise ValueError(f"urdf task.noise must be one of {NOISE}, got {task.noise!r}")
        if task.actuation not in ACTUATION:
            raise ValueError(f"urdf task.actuation must be one of {ACTUATION}, got {task.actuation!r}")
        if task.covariance_step not in COVARIANCE_STEPS:
            raise ValueError(f"urdf task.covariance_step must be one of {COVARIANCE_STEPS}, got "
                             f"{task.covariance_step!r}")
        for name in ("T", "r", "q_var", "sigma", "tau_max", "P0", "k0", "k_activation"):
            v = getattr(task, name)
            if not (np.isfinite(v) and v >= 0) or (name == "T" and v <= 0):
                raise ValueError(f"urdf task.{name} must be finite and {'> 0' if name == 'T' else '>= 0'}, got {v}")
        if task.N < 1:
            raise ValueError(f"urdf task.N must be >= 1, got {task.N}")
        if not all(np.isfinite(a) and a >= 0 for a in task.armature):
            raise ValueError(f"urdf task.armature must be finite and >= 0 (kg m^2), got {list(task.armature)}")
        if task.target and len(task.target) != 3:
            raise ValueError(f"urdf task.target must be 3 numbers (x, y, z in m), got {len(task.target)}")
        return task


def find_urdf(name: str, folder: Optional[Path] = None) -> Path:
    """The URDF file a task names: a file (beside the task file, or as given), else a robot of the
    example-robot-data package (ValueError naming what was looked for)."""
    p = Path(name)
    for cand in ([folder / p] if folder is not None else []) + [p]:
        if cand.is_file():
            return cand
    try:
        from importlib.metadata import PackageNotFoundError, distribution

        root = Path(distribution("example-robot-data").locate_file(
            "cmeel.prefix/share/example-robot-data/robots"))
    except PackageNotFoundError:
        root = None
    if root is not None and root.is_dir() and "/" not in name and name:
        for rel in (KNOWN.get(name), f"{name}_description/urdf/{name}.urdf",
                    f"{name}_description/robots/{name}.urdf"):
            if rel and (root / rel).is_file():
                return root / rel
        found = sorted(root.glob(f"*/*/{name}.urdf"))  # a URDF of the package by its file name
        if len(found) == 1:
            return found[0]
        if found:
            raise ValueError(f"urdf task.urdf: {name!r} names {len(found)} example-robot-data URDFs "
                             f"({', '.join(str(f.relative_to(root)) for f in found)}): give its path")
    known = (f"{sorted(KNOWN)} or a URDF file name of the package (e.g. xarm7, kinova)" if root is not None
             else "(example-robot-data is not installed)")
    raise ValueError(f"urdf task.urdf: {name!r} is neither a file nor an example-robot-data robot {known}")


def reduced_urdf(text: str, joints: list) -> str:
    """The URDF with every movable joint not in ``joints`` made fixed (at zero; its mimic, axis,
    limit and dynamics removed), so a parser sees exactly the actuated joints."""
    root = ET.fromstring(text)
    for j in root.findall("joint"):
        if j.get("type") in MOVABLE + ("floating", "planar") and j.get("name") not in joints:
            j.set("type", "fixed")
            for c in list(j):
                if c.tag in ("mimic", "axis", "limit", "dynamics", "safety_controller", "calibration"):
                    j.remove(c)
    return ET.tostring(root, encoding="unicode")


def inverse_dynamics(rbd, q, dq, ddq, g) -> ca.SX:
    """tau = M(q) ddq + h(q, dq) by the recursive Newton-Euler algorithm on adam's kinematic tree
    (adam's own ``rnea`` has no joint accelerations): the fixed base at rest, gravity as adam's
    (a base acceleration of -g), spatial vectors in adam's order (linear, angular)."""
    math = rbd.math
    q, dq, ddq = rbd._convert_to_arraylike(q, dq, ddq)
    zero = math.zeros_like(q[..., 0])
    a0 = -math.asarray(ca.DM(np.asarray(g, float)))
    v, a, f, X = {}, {}, {}, {}
    root = rbd._root_index
    for idx in rbd._node_indices:
        if idx == root:
            X[idx] = rbd._root_spatial_transform
            v[idx] = math.zeros_like(a0)
            a[idx] = math.mxv(X[idx], a0)
            continue
        j = rbd._joint_indices_per_node[idx]
        parent = rbd._parent_indices[idx]
        X[idx] = rbd._joints_per_node[idx].spatial_transform(q=q[..., j] if j is not None else zero)
        phi = rbd._motion_subspaces[idx]
        phi_qd = math.vxs(phi, dq[..., j] if j is not None else zero)
        v[idx] = math.mxv(X[idx], v[parent]) + phi_qd
        a[idx] = (math.mxv(X[idx], a[parent]) + math.vxs(phi, ddq[..., j] if j is not None else zero)
                  + math.mxv(math.spatial_skew(v[idx]), phi_qd))
        inertia = rbd._spatial_inertias[idx]
        f[idx] = math.mxv(inertia, a[idx]) + math.mxv(math.spatial_skew_star(v[idx]), math.mxv(inertia, v[idx]))
    tau = [None] * rbd.NDoF
    for idx in rbd._rev_node_indices:
        if idx == root:
            continue
        j = rbd._joint_indices_per_node[idx]
        if j is not None:
            tau[j] = math.mxv(math.swapaxes(rbd._motion_subspaces[idx], -2, -1), f[idx])
        parent = rbd._parent_indices[idx]
        if parent != root:
            f[parent] = f[parent] + math.mxv(math.swapaxes(X[idx], -2, -1), f[idx])
    return ca.vertcat(*[t.array for t in tau])


class RobotDynamics:
    """A URDF's actuated joints, limits, end effector and adam's CasADi dynamics of them."""

    def __init__(self, path: Path, joints: str = "", end_effector: str = "") -> None:
        try:
            text = Path(path).read_text()
            root = ET.fromstring(text)
        except (OSError, ET.ParseError, UnicodeDecodeError) as exc:
            raise ValueError(f"urdf task.urdf: {path} is not a readable URDF ({exc})") from None
        movable = [j for j in root.findall("joint") if j.get("type") in MOVABLE]
        names = [j.get("name") for j in movable]
        want = [s.strip() for s in joints.split(",") if s.strip()] if joints else names
        unknown = [j for j in want if j not in names]
        if unknown or not want or len(set(want)) != len(want):
            raise ValueError(f"urdf task.joints must be distinct movable joints of {Path(path).name} "
                             f"{names}, got {want}")
        by_name = {j.get("name"): j for j in movable}
        self.path, self.joints, self.nq = Path(path), list(want), len(want)
        self.name = root.get("name") or Path(path).stem
        self.text = reduced_urdf(text, self.joints)
        lo, hi, effort = [], [], []
        for j in self.joints:
            lim = by_name[j].find("limit")
            cont = by_name[j].get("type") == "continuous" or lim is None
            lo.append(-np.inf if cont else float(lim.get("lower", "-inf")))
            hi.append(np.inf if cont else float(lim.get("upper", "inf")))
            effort.append(float(lim.get("effort", "inf")) if lim is not None else np.inf)
        self.lower, self.upper, self.effort = np.array(lo), np.array(hi), np.array(effort)
        last = by_name[self.joints[-1]].find("child").get("link")
        self.end_effector = end_effector or last
        links = {lk.get("name") for lk in root.findall("link")}
        if self.end_effector not in links:
            raise ValueError(f"urdf task.end_effector must be a link of {Path(path).name}, got {self.end_effector!r}")
        try:
            import adam.casadi as adam_casadi
        except ImportError as exc:
            raise ValueError(f"the urdf model needs adam-robotics with CasADi ({exc}): "
                             "pip install \"sooc_ros[robots]\" (or \"adam-robotics[casadi]\")") from None

        gravity = np.array([0.0, 0.0, -GRAVITY, 0.0, 0.0, 0.0])
        with silenced(2):  # urdf_parser_py prints each attribute it does not know (the Panda's friction)
            self.kd = adam_casadi.KinDynComputations(self.text, self.joints, None, gravity)
        q, dq = ca.SX.sym("q", self.nq), ca.SX.sym("dq", self.nq)
        H, v0 = ca.SX.eye(4), ca.SX.zeros(6)
        self.M = ca.Function("M", [q], [self.kd.mass_matrix(H, q)[6:, 6:]], {"cse": True})
        self.h = ca.Function("h", [q, dq], [self.kd.bias_force(H, q, v0, dq)[6:]], {"cse": True})
        # the forward dynamics' Jacobian: q'' solves ID(q, q', q'') = tau, so dq''/d(q, q') =
        # M^-1 (dtau/d(q, q') - dID/d(q, q')) at that q'' (a few times ID's cost, where AD through
        # the solve of M(q) q'' = tau - h differentiates the factorisation of M once per direction)
        ddq = ca.SX.sym("ddq", self.nq)
        rnea = inverse_dynamics(self.kd.rbdalgos, q, dq, ddq, gravity)
        self.ID = ca.Function("ID", [q, dq, ddq], [rnea], {"cse": True})
        # its Jacobian in reverse mode: one sweep per joint (fewer operations than 2 nq forward)
        back = self.ID.reverse(self.nq)
        dqdd = back(q, dq, ddq, rnea, ca.SX.eye(self.nq))
        self.dID = ca.Function("dID", [q, dq, ddq], [ca.vertcat(dqdd[0], dqdd[1]).T], {"cse": True})
        fk = self.kd.forward_kinematics(self.end_effector, H, q)[:3, 3]
        self.fk = ca.Function("fk", [q], [fk], {"cse": True})
        # the end effector's coordinates the joints move (a planar arm's z is constant): only these
        # are constrained to the target, a constant row would make the constraints rank-deficient
        self.moving = [i for i in range(3) if ca.depends_on(fk[i], q)]
        self.fixed_at = {i: float(ca.evalf(ca.substitute(fk[i], q, ca.DM.zeros(self.nq))))
                         for i in range(3) if i not in self.moving}
        self.J = ca.Function("J", [q], [ca.jacobian(fk, q)], {"cse": True})
        self.reach = self._reach(root, by_name)

    def _reach(self, root, by_name: dict) -> Optional[tuple]:
        """(centre, radius, first joint): every end-effector position the joints can reach lies
        within radius of centre, the origin of the first actuated joint on the chain to the end
        effector (nothing before it moves): the sum of the distances between the actuated joints'
        origins along the chain and on to the end effector, which a revolute joint does not
        change, plus each prismatic joint's largest travel. None where it has no bound (an
        unlimited prismatic joint) or no actuated joint moves the end effector."""
        parent_joint = {j.find("child").get("link"): j for j in root.findall("joint")
                        if j.find("child") is not None and j.find("parent") is not None}
        chain, link = [], self.end_effector
        while link in parent_joint and len(chain) <= len(parent_joint):
            j = parent_joint[link]
            chain.append(j.get("name"))
            link = j.find("parent").get("link")
        actuated = [name for name in reversed(chain) if name in self.joints]
        if not actuated:
            return None
        H, q0 = ca.DM.eye(4), ca.DM.zeros(self.nq)

        def origin(link_name: str) -> np.ndarray:
            return np.array(ca.evalf(self.kd.forward_kinematics(link_name, H, q0)[:3, 3])).ravel()

        points = [origin(by_name[j].find("child").get("link")) for j in actuated] + [origin(self.end_effector)]
        radius = float(sum(np.linalg.norm(b - a) for a, b in zip(points, points[1:])))
        for j in actuated:
            if by_name[j].get("type") == "prismatic":
                i = self.joints.index(j)
                radius += max(abs(self.lower[i]), abs(self.upper[i]))
        return (points[0], radius, actuated[0]) if np.isfinite(radius) else None

    def hand(self, Q) -> np.ndarray:
        """End-effector positions (..., 3) of joint positions (..., nq)."""
        Q = np.asarray(Q, float)
        flat = Q.reshape(-1, self.nq)
        out = np.array(self.fk.map(flat.shape[0])(flat.T)).T if flat.size else np.zeros((0, 3))
        return out.reshape(Q.shape[:-1] + (3,))

    def target_error(self, target, field: str = "target") -> Optional[str]:
        """None if target is 3 finite numbers whose coordinates the joints cannot move are the end
        effector's own, else the reason naming field."""
        v = np.asarray(target, float).reshape(-1)
        if v.shape != (3,) or not np.all(np.isfinite(v)):
            return f"{field} must be 3 finite numbers (x, y, z in m), got {v.size}"
        for i, c in self.fixed_at.items():
            if abs(v[i] - c) > 1e-9:
                return (f"{field}[{i}] must be {c:.9g}: the joints {self.joints} do not move the end "
                        f"effector along {'xyz'[i]}, got {v[i]:.9g}")
        if self.reach is not None:
            centre, radius, first = self.reach
            d = float(np.linalg.norm(v - centre))
            if d > radius * (1 + 1e-9):
                return (f"{field} must be within the arm's reach: ({', '.join(f'{c:.4g}' for c in v)}) m is "
                        f"{d:.4g} m from {first}, and no posture puts {self.end_effector} more than "
                        f"{radius:.4g} m from it")
        return None

    def joint_vector(self, value, field: str, default) -> np.ndarray:
        """value (joint positions, one per actuated joint) or default when value is empty."""
        if not value:
            return np.asarray(default, float)
        q = np.asarray(value, float)
        if q.shape != (self.nq,):
            raise ValueError(f"{field} must have {self.nq} entries (joints {self.joints}), got {q.size}")
        return q

    def hand_covariance(self, q, Pqq) -> np.ndarray:
        J = np.array(self.J(np.asarray(q, float)))
        return J @ np.asarray(Pqq, float) @ J.T

    def armature(self, value: tuple) -> np.ndarray:
        """Each joint's armature (kg m^2) from RobotTask.armature: () none, one number for every
        joint, or one per joint."""
        a = np.asarray(value, float).reshape(-1)
        if a.size in (0, 1):
            return np.full(self.nq, float(a[0]) if a.size else 0.0)
        if a.size != self.nq:
            raise ValueError(f"urdf task.armature must be one number or {self.nq} (joints {self.joints}), "
                             f"got {a.size}")
        return a

    def torque_bound(self, tau_max: float) -> np.ndarray:
        b = np.full(self.nq, float(tau_max)) if tau_max > 0 else self.effort
        if not np.all(np.isfinite(b)) or np.any(b <= 0):
            raise ValueError("urdf task.tau_max must be > 0 where the URDF gives no effort limit "
                             f"(joints {[j for j, e in zip(self.joints, b) if not np.isfinite(e) or e <= 0]})")
        return b


def system(dyn: RobotDynamics, task: RobotTask) -> StochasticSystem:
    """Torque actuation: controls tau, noise M^-1 sigma (additive) or M^-1 sigma |tau| (signal).
    Antagonistic: controls (u+, u-) of each joint in turn, tau as RobotTask says; noise M^-1 sigma
    (additive, per joint) or M^-1 sigma tau_max (u+ dW+ - u- dW-) (signal, per activation)."""
    nq = dyn.nq
    pair = task.actuation == "antagonistic"
    tau_max = ca.DM(dyn.torque_bound(task.tau_max)) if pair else None
    q_rest = ca.DM(dyn.joint_vector(task.q_rest, "urdf task.q_rest", _q0(dyn, task))) if pair else None

    def stiffness(u, p):  # the pair's, per joint
        return p["k0"] + p["k_activation"] * (u[0::2] + u[1::2])

    def torque(x, u, p):
        if not pair:
            return u
        return tau_max * (u[0::2] - u[1::2]) - stiffness(u, p) * (x[:nq] - q_rest)

    def inertia(q, p):  # M(q) with the armature on its diagonal
        return dyn.M(q) + ca.diag(p["armature"])

    def forward(x, u, p):  # (M(q), q'')
        q, dq = x[:nq], x[nq:]
        M = inertia(q, p)
        return M, ca.solve(M, torque(x, u, p) - dyn.h(q, dq))

    def drift(x, u, t, p):
        return ca.vertcat(x[nq:], forward(x, u, p)[1])

    def drift_jacobian(x, u, t, p):
        M, ddq = forward(x, u, p)
        rhs = -dyn.dID(x[:nq], x[nq:], ddq)
        if pair:  # the springs' torque -stiffness (q - q_rest)
            rhs[:, :nq] -= ca.diag(stiffness(u, p))
        return ca.vertcat(ca.horzcat(ca.SX.zeros(nq, nq), ca.SX.eye(nq)), ca.solve(M, rhs))

    def dispersion(x, u, t, p):
        if task.noise == "additive":
            B = p["sigma"] * ca.SX.eye(nq)
        elif not pair:
            B = p["sigma"] * ca.diag(ca.fabs(u))
        else:  # one channel per activation, its torque's sign
            B = ca.SX.zeros(nq, 2 * nq)
            for j in range(nq):
                B[j, 2 * j] = p["sigma"] * tau_max[j] * u[2 * j]
                B[j, 2 * j + 1] = -p["sigma"] * tau_max[j] * u[2 * j + 1]
        return ca.vertcat(ca.SX.zeros(nq, B.shape[1]), ca.solve(inertia(x[:nq], p), B))

    names = tuple(dyn.joints) + tuple(f"{j}_velocity" for j in dyn.joints)
    controls = (tuple(f"{j}_{side}" for j in dyn.joints for side in ("plus", "minus")) if pair
                else tuple(f"{j}_torque" for j in dyn.joints))
    params = {"sigma": float(task.sigma), "armature": dyn.armature(task.armature)}
    if pair:
        params.update(k0=float(task.k0), k_activation=float(task.k_activation))
    return StochasticSystem(n=2 * nq, m=len(controls), k=2 * nq if pair and task.noise == "signal" else nq,
                            drift=drift, dispersion=dispersion, drift_jacobian=drift_jacobian,
                            name=f"urdf_{dyn.name}_{nq}{'_pair' if pair else ''}", state_names=names,
                            control_names=controls, parameters=params)


def _q0(dyn: RobotDynamics, task: RobotTask) -> np.ndarray:
    return dyn.joint_vector(task.q0, "urdf task.q0", np.zeros(dyn.nq))


def problem(dyn: RobotDynamics, task: RobotTask, propagation: str = "taylor1") -> Problem:
    nq = dyn.nq
    if not task.target:
        raise ValueError("urdf task.target must be given: the end effector's final position (x, y, z in m)")
    why = dyn.target_error(task.target, "urdf task.target")
    if why:
        raise ValueError(why)
    rows = dyn.moving
    J = dyn.J
    pair = task.actuation == "antagonistic"
    bound = dyn.torque_bound(task.tau_max)
    # effort: the torques squared, or each activation's torque (tau_max u) squared
    weight = ca.DM(np.repeat(bound, 2) ** 2) if pair else ca.DM.ones(nq)
    # the initial guess holds the start posture: the torques that balance gravity there (the
    # uncontrolled arm falls, and a fall is a poor first iterate), within the bounds
    hold = None if pair else np.clip(np.array(dyn.h(_q0(dyn, task), np.zeros(nq))).ravel(), -bound, bound)
    # joint limits: bounds on the mean joint positions at every node after the start
    limits = task.joint_limits and bool(np.any(np.isfinite(dyn.lower) | np.isfinite(dyn.upper)))
    free = np.full(nq, np.inf)
    return Problem(system(dyn, task), T=task.T, N=task.N,
                   m0=np.concatenate([_q0(dyn, task), np.zeros(nq)]),
                   P0=np.diag([task.P0] * nq + [0.0] * nq),
                   running_cost={"effort": lambda m, P, u, t, p: p["r"] * ca.dot(weight, u ** 2)},
                   terminal_cost={"variance": lambda m, P, p: p["q_var"] * ca.trace(
                       J(m[:nq]) @ P[:nq, :nq] @ J(m[:nq]).T)},
                   terminal_constraints=[TerminalConstraint(
                       lambda m, P, p: ca.vertcat((dyn.fk(m[:nq]) - p["target"])[rows], m[nq:]),
                       [0.0] * (len(rows) + nq), [0.0] * (len(rows) + nq), "target")],
                   mean_lb=np.concatenate([dyn.lower, -free]) if limits else None,
                   mean_ub=np.concatenate([dyn.upper, free]) if limits else None, u_min=0.0 if pair else -bound, u_max=1.0 if pair else bound,
                   propagation=propagation, covariance_step=task.covariance_step, u_guess=hold,
                   parameters={"target": np.asarray(task.target, float), "q_var": float(task.q_var),
                               "r": float(task.r)})


def _load(config: dict, folder, task: RobotTask) -> RobotDynamics:
    return RobotDynamics(find_urdf(task.urdf, Path(folder) if folder else None), task.joints, task.end_effector)


def _check(task: RobotTask, dyn: RobotDynamics, field: str, value) -> None:
    why = dyn.target_error(value) if field == "target" else None
    if why:
        raise ValueError(why)
    if field == "m0":
        q = np.asarray(value, float)[:dyn.nq]
        out = np.flatnonzero((q < dyn.lower - 1e-9) | (q > dyn.upper + 1e-9))
        if out.size:
            i = int(out[0])
            raise ValueError(f"initial_state.position: {dyn.joints[i]} = {q[i]:.4g} outside its URDF "
                             f"limits [{dyn.lower[i]:.4g}, {dyn.upper[i]:.4g}]")


def _report(task: RobotTask, plan, dyn: RobotDynamics) -> dict:
    nq = dyn.nq
    mT, PT = plan.mean[-1], plan.cov[-1]
    C = dyn.hand_covariance(mT[:nq], PT[:nq, :nq])
    return {"hand_mean_pred_m": dyn.hand(mT[:nq]).tolist(),
            "hand_std_pred_m": np.sqrt(np.clip(np.diag(C), 0, None)).tolist(),
            "min_cov_eigenvalue": float(np.linalg.eigvalsh(0.5 * (PT + PT.T)).min()),
            "joint_limit_margin": float(np.min(np.concatenate([
                plan.mean[:, :nq] - dyn.lower, dyn.upper - plan.mean[:, :nq]], axis=1))),
            **(_pair_report(task, plan.u) if task.actuation == "antagonistic" else {})}


def _pair_report(task: RobotTask, u: np.ndarray) -> dict:
    """Co-contraction (the mean of min(u+, u-) over the movement and the joints) and each joint's
    stiffness k0 + k_activation (u+ + u-) over the last interval, N m/rad."""
    up, um = u[:, 0::2], u[:, 1::2]
    return {"cocontraction": float(np.mean(np.minimum(up, um))),
            "joint_stiffness_final": (task.k0 + task.k_activation * (up[-1] + um[-1])).tolist()}


MODEL = Model(name="urdf", task=RobotTask,
              problems=lambda task, propagation, dyn: {"reach": problem(dyn, task, propagation or "taylor1")},
              load=_load, report=_report, check=_check,
              positions=lambda n: range(n // 2), velocities=lambda n: range(n // 2, n),
              task_file="panda.yaml",
              endpoint=lambda task, dyn, X: dyn.hand(np.asarray(X)[..., :dyn.nq]),
              endpoint_covariance=lambda task, dyn, m, P: dyn.hand_covariance(m[:dyn.nq], P[:dyn.nq, :dyn.nq]),
              endpoint_unit="m", urdf=lambda task, dyn: dyn.text,
              description="any rigid-body robot from its URDF: joint torques with torque noise, "
                          "the end effector to a target at rest")
