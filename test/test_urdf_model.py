"""The urdf model (issue 38): any robot from its URDF. Its dynamics against Pinocchio (an
independent implementation of the same URDF), its plan against Monte Carlo on the noisy plant,
the Riccati interior-point method against Ipopt on rigid-body dynamics, and bad task input."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sooc_ros.models.base import get_model
from sooc_ros.models.robot import RobotDynamics, RobotTask, find_urdf, system
from sooc_ros.models.tasks import load_task

pin = pytest.importorskip("pinocchio")

PANDA_JOINTS = ",".join(f"panda_joint{i}" for i in range(1, 8))
ROBOTS = [("planar2", "", "hand"), ("panda", PANDA_JOINTS, "panda_hand_tcp"), ("ur5", "", "tool0")]
# robots the model was not written against, by their URDF file's name: the Kinova arm's joints
# are continuous (Pinocchio's configuration is cos, sin per joint), the xArm's revolute
UNSEEN = [("kinova", "", "j2s6s200_end_effector"), ("xarm7", "", "link_eef")]


def _config(name: str) -> Path:
    from sooc_ros.models.files import config_dir

    return config_dir() / name


def _pinocchio(dyn: RobotDynamics):
    model = pin.buildModelFromXML(dyn.text)  # the reduced URDF: the same joints as the model's
    model.gravity.linear = np.array([0.0, 0.0, -9.80665])
    names = [model.names[i] for i in range(1, model.njoints)]
    assert names == dyn.joints, names
    return model, model.createData()


def _pin_q(model, q):
    """Pinocchio's configuration of joint angles q: (cos, sin) for a continuous joint."""
    out = []
    for joint, angle in zip(model.joints[1:], q):
        out += [np.cos(angle), np.sin(angle)] if joint.nq == 2 else [angle]
    return np.array(out)


@pytest.mark.parametrize("robot,joints,ee", ROBOTS + UNSEEN)
def test_dynamics_equal_pinocchios_at_random_states(robot, joints, ee):
    """M(q), the bias forces h(q, q'), the drift's forward dynamics, the end effector's position
    and its Jacobian equal Pinocchio's (CRBA, nonLinearEffects, ABA, frame placement and
    Jacobian) to 1e-9 at 20 random states; the dispersion is M^-1 sigma (additive) or
    M^-1 sigma diag(|tau|) (signal-dependent). The inverse dynamics equal Pinocchio's RNEA, and the
    drift's closed-form Jacobian (what the kernels differentiate) Pinocchio's analytical ABA
    derivatives, with the antagonistic pair's springs too."""
    dyn = RobotDynamics(find_urdf(str(_config("planar2.urdf")) if robot == "planar2" else robot), joints, ee)
    model, data = _pinocchio(dyn)
    sys_ = system(dyn, RobotTask(urdf=robot, sigma=0.3))
    signal = system(dyn, RobotTask(urdf=robot, sigma=0.3, noise="signal"))
    n = dyn.nq
    pair_task = RobotTask(urdf=robot, actuation="antagonistic", tau_max=4.0, k0=2.0, k_activation=7.0,
                          q_rest=list(np.linspace(-0.5, 0.5, n)))
    pair = system(dyn, pair_task)
    frame = model.getFrameId(ee)
    rng = np.random.default_rng(7)
    armature = rng.uniform(0.01, 0.1, n)  # reflected rotor inertias, kg m^2: Pinocchio's model.armature
    geared = system(dyn, RobotTask(urdf=robot, sigma=0.3, armature=tuple(armature)))
    model_a, data_a = _pinocchio(dyn)
    model_a.armature = armature
    lo = np.where(np.isfinite(dyn.lower), dyn.lower, -np.pi)
    hi = np.where(np.isfinite(dyn.upper), dyn.upper, np.pi)
    for _ in range(20):
        qa, v, tau = rng.uniform(lo, hi), rng.uniform(-2, 2, n), rng.uniform(-5, 5, n)
        q = _pin_q(model, qa)  # Pinocchio's; the model's states are the angles qa
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        np.testing.assert_allclose(np.array(dyn.M(qa)), M, atol=1e-9)
        np.testing.assert_allclose(np.array(dyn.h(qa, v)).ravel(), pin.nonLinearEffects(model, data, q, v), atol=1e-9)
        f = np.array(sys_.f(np.r_[qa, v], tau, 0.0)).ravel()
        np.testing.assert_allclose(f[:n], v, atol=0)
        np.testing.assert_allclose(f[n:], pin.aba(model, data, q, v, tau), atol=1e-9)
        a = rng.uniform(-3, 3, n)
        np.testing.assert_allclose(np.array(dyn.ID(qa, v, a)).ravel(), pin.rnea(model, data, q, v, a), atol=1e-9)
        pin.computeABADerivatives(model, data, q, v, tau)
        A = np.array(sys_.jacobian_x()(np.r_[qa, v], tau, 0.0, sys_.default_parameter_vector()))
        np.testing.assert_allclose(A[:n], np.hstack([np.zeros((n, n)), np.eye(n)]), atol=0)
        np.testing.assert_allclose(A[n:, :n], data.ddq_dq, atol=1e-8)
        np.testing.assert_allclose(A[n:, n:], data.ddq_dv, atol=1e-8)
        # antagonistic: tau = tau_max (u+ - u-) - (k0 + k_act (u+ + u-)) (q - q_rest)
        up, um = rng.uniform(0, 1, n), rng.uniform(0, 1, n)
        u2 = np.ravel(np.column_stack([up, um]))
        tm = pair_task.tau_max * np.ones(n)
        stiff = pair_task.k0 + pair_task.k_activation * (up + um)
        tq = tm * (up - um) - stiff * (qa - np.asarray(pair_task.q_rest, float))
        pin.computeABADerivatives(model, data, q, v, tq)
        Ap = np.array(pair.jacobian_x()(np.r_[qa, v], u2, 0.0, pair.default_parameter_vector()))
        np.testing.assert_allclose(Ap[n:, :n], data.ddq_dq - data.Minv @ np.diag(stiff), atol=1e-8)
        np.testing.assert_allclose(Ap[n:, n:], data.ddq_dv, atol=1e-8)
        # armature: M(q) + diag(armature) in the drift, its Jacobian and the dispersion
        fa = np.array(geared.f(np.r_[qa, v], tau, 0.0)).ravel()
        np.testing.assert_allclose(fa[n:], pin.aba(model_a, data_a, q, v, tau), atol=1e-9)
        pin.computeABADerivatives(model_a, data_a, q, v, tau)
        Aa = np.array(geared.jacobian_x()(np.r_[qa, v], tau, 0.0, geared.default_parameter_vector()))
        np.testing.assert_allclose(Aa[n:, :n], data_a.ddq_dq, atol=1e-8)
        np.testing.assert_allclose(Aa[n:, n:], data_a.ddq_dv, atol=1e-8)
        Ga = np.array(geared.G(np.r_[qa, v], tau, 0.0))
        np.testing.assert_allclose(Ga[n:], 0.3 * np.linalg.inv(M + np.diag(armature)), atol=1e-9)
        G = np.array(sys_.G(np.r_[qa, v], tau, 0.0))
        np.testing.assert_allclose(G[n:], 0.3 * np.linalg.inv(M), atol=1e-9)
        np.testing.assert_allclose(G[:n], 0.0, atol=0)
        Gs = np.array(signal.G(np.r_[qa, v], tau, 0.0))  # noise: signal, std sigma |tau|
        np.testing.assert_allclose(Gs[n:], 0.3 * np.linalg.inv(M) @ np.diag(np.abs(tau)), atol=1e-9)
        pin.forwardKinematics(model, data, q)
        pin.updateFramePlacements(model, data)
        np.testing.assert_allclose(dyn.hand(qa), data.oMf[frame].translation, atol=1e-9)
        Jp = pin.computeFrameJacobian(model, data, q, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3]
        np.testing.assert_allclose(np.array(dyn.J(qa)), Jp, atol=1e-9)


@pytest.mark.parametrize("robot,joints,ee", ROBOTS + UNSEEN)
def test_the_reach_bound_holds_at_pinocchios_placements(robot, joints, ee):
    """Targets beyond the reach are refused before any solve (an unreachable target otherwise
    costs a solve that cannot succeed): the bound must hold at every posture (Pinocchio's frame
    placements at 3,000 random postures, measured from Pinocchio's placement of the first
    joint), and for the planar arm it is its stretched length (attained at elbow 0)."""
    dyn = RobotDynamics(find_urdf(str(_config("planar2.urdf")) if robot == "planar2" else robot), joints, ee)
    model, data = _pinocchio(dyn)
    centre, radius, first = dyn.reach
    assert first == dyn.joints[0]
    frame = model.getFrameId(ee)
    rng = np.random.default_rng(3)
    lo = np.where(np.isfinite(dyn.lower), dyn.lower, -np.pi)
    hi = np.where(np.isfinite(dyn.upper), dyn.upper, np.pi)
    far = 0.0
    for q in rng.uniform(lo, hi, (3000, dyn.nq)):
        pin.forwardKinematics(model, data, _pin_q(model, q))
        pin.updateFramePlacements(model, data)
        np.testing.assert_allclose(data.oMi[1].translation, centre, atol=1e-12)
        far = max(far, float(np.linalg.norm(data.oMf[frame].translation - centre)))
    assert far <= radius * (1 + 1e-12)
    if robot == "planar2":
        pin.forwardKinematics(model, data, np.array([0.4, 0.0]))
        pin.updateFramePlacements(model, data)
        assert abs(np.linalg.norm(data.oMf[frame].translation - centre) - radius) < 1e-12
        assert dyn.target_error(centre + [radius * 0.999, 0, 0]) is None
        assert "reach" in dyn.target_error(centre + [radius * 1.001, 0, 0])


def test_unactuated_joints_are_fixed_as_pinocchios_reduced_model():
    """The Panda with its fingers not actuated: the model's reduced URDF has the dynamics of
    Pinocchio's buildReducedModel of the full URDF at zero finger positions."""
    dyn = RobotDynamics(find_urdf("panda"), PANDA_JOINTS, "panda_hand_tcp")
    full = pin.buildModelFromUrdf(str(find_urdf("panda")))
    full.gravity.linear = np.array([0.0, 0.0, -9.80665])
    lock = [full.getJointId(n) for n in ("panda_finger_joint1", "panda_finger_joint2")]
    red = pin.buildReducedModel(full, lock, pin.neutral(full))
    data = red.createData()
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, v, tau = rng.uniform(-1, 1, 7), rng.uniform(-1, 1, 7), rng.uniform(-3, 3, 7)
        f = np.array(system(dyn, RobotTask()).f(np.r_[q, v], tau, 0.0)).ravel()
        np.testing.assert_allclose(f[7:], pin.aba(red, data, q, v, tau), atol=1e-9)


def _plan_cli(task: Path, *extra):
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "plan", str(task), "--json", *extra],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    return json.loads(r.stdout)["reach"]


def test_planar_arm_plan_holds_against_monte_carlo():
    """`sooc plan planar2.yaml --samples 4000`: the Riccati IPM's plan (no Ipopt fallback) and the
    hand's predicted std within 3 standard errors of Monte Carlo on the noisy plant (the std's
    standard error sigma / sqrt(2 (S - 1)) per coordinate); the mean within 5 standard errors plus
    0.5 mm (first-order propagation neglects the curvature's mean shift, and Monte Carlo's
    Euler-Maruyama step its own bias: issue 41)."""
    out = _plan_cli(_config("planar2.yaml"), "--samples", "4000", "--seed", "3", "--no-grid-error")
    assert out["success"] and out["method"] == "riccati_ipm", (out["method"], out["status"])
    S = 4000
    pred, mc = np.array(out["hand_std_pred_m"][:2]), np.array(out["endpoint_std_mc_m"][:2])
    se = mc / np.sqrt(2 * (S - 1))
    assert np.all(np.abs(pred - mc) <= 3 * se), (pred, mc, se)
    mean_err = np.abs(np.array(out["endpoint_mean_m"][:2]) - np.array(out["hand_mean_pred_m"][:2]))
    assert np.all(mean_err <= 5 * mc / np.sqrt(S) + 5e-4), mean_err
    assert out["min_cov_eigenvalue"] >= 0 and out["joint_limit_margin"] > 0
    # a horizontal arm without springs: deviations grow with the Coriolis terms, far from tenfold
    assert 0 <= out["open_loop_growth"] < np.log(10)


def test_riccati_ipm_converges_on_the_planar_arm_to_ipopts_optimum():
    """Rigid-body dynamics (dense M(q), solve): the Riccati IPM converges by itself, to Ipopt's
    cost (1e-7 relative) and controls (1e-4 N m) in Ipopt's iteration count (+1); a re-plan 1
    degree away converges by Newton."""
    from sooc_ros.core import Solver

    spec = load_task(_config("planar2.yaml"), {"N": 30})
    ours = Solver(spec.problem, **spec.solver, codegen=True)
    assert [m.name for m in ours.methods][:2] == ["newton", "riccati_ipm"]
    plan = ours.solve()
    ref = Solver(spec.problem, **spec.solver, codegen=True, methods=["ipopt"]).solve()
    assert plan.meta["method"] == "riccati_ipm" and plan.success, plan.status
    assert abs(plan.cost - ref.cost) <= 1e-7 * abs(ref.cost)
    np.testing.assert_allclose(plan.u, ref.u, atol=1e-4)
    # Ipopt's iteration count: its second-order corrections matter here (without them 25 against 14)
    assert plan.iterations <= ref.iterations + 1, (plan.iterations, ref.iterations)
    m0 = spec.problem.m0.copy()
    m0[0] += np.pi / 180
    re = ours.solve(m0=m0, warm_start=plan)
    assert re.success and re.meta["method"] == "newton", (re.meta.get("method"), re.status)


@pytest.mark.parametrize("fields,words", [
    ({"urdf": "no_such_robot"}, "neither a file nor an example-robot-data robot"),
    ({"urdf": "anymal"}, "'anymal' names 2 example-robot-data URDFs (anymal_b_simple_description/robots/anymal.urdf"),
    ({"joints": ["shoulder", "wrist"]}, "must be distinct movable joints of planar2.urdf"),
    ({"end_effector": "nowhere"}, "end_effector must be a link"),
    ({"q0": [0.1]}, "q0 must have 2 entries"),
    ({"target": [0.1, 0.4, 0.2]}, "target[2] must be 0: the joints ['shoulder', 'elbow'] do not move"),
    ({"target": [0.1, 0.4]}, "target must be 3 numbers"),
    ({"target": [0.9, 0.0, 0.0]}, "must be within the arm's reach: (0.9, 0, 0) m is 0.9 m from shoulder"),
    ({"noise": "pink"}, "noise must be one of"),
    ({"sigma": -1.0}, "sigma must be finite and >= 0"),
    ({"armature": [0.01, -0.02]}, "armature must be finite and >= 0 (kg m^2), got [0.01, -0.02]"),
    ({"armature": [0.01, 0.02, 0.03]}, "armature must be one number or 2 (joints ['shoulder', 'elbow']), got 3"),
])
def test_bad_robot_tasks_are_refused_naming_the_field(tmp_path, fields, words):
    import yaml

    cfg = yaml.safe_load(_config("planar2.yaml").read_text())
    cfg["task"].update(fields)
    cfg["task"]["urdf"] = fields.get("urdf", str(_config("planar2.urdf")))
    f = tmp_path / "t.yaml"
    f.write_text(yaml.safe_dump(cfg))
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "plan", str(f)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert len(r.stderr.strip().splitlines()) == 1 and words in r.stderr, r.stderr


def test_the_robots_urdf_hook_is_its_reduced_urdf():
    """`describe` (sooc urdf): the reduced URDF, its movable joints the JointState positions."""
    from sooc_ros.models.description import describe
    from sooc_ros.models.urdf import movable_joints

    text = describe(get_model("urdf"), str(_config("planar2.yaml")))
    assert movable_joints(text) == ["shoulder", "elbow"]
    spec = load_task(_config("planar2.yaml"))
    from sooc_ros.models.io import StateIO

    io = StateIO.of(spec.model_def, spec.problem.system)
    assert io.position_names == ("shoulder", "elbow") and io.velocities == (2, 3)
    assert spec.problem.system.control_names == ("shoulder_torque", "elbow_torque")
    # the panda's fingers are fixed joints in its description
    panda = describe(get_model("urdf"), str(_config("panda.yaml")))
    assert movable_joints(panda) == PANDA_JOINTS.split(",")


def test_cubature_moments_are_the_exact_moments_of_a_linear_sde():
    """core.validity on a double integrator with constant noise (eq. 5 is exact): the cubature
    rule's means and covariances equal the plan's along the whole plan (the means to RK4's
    error; the covariances to 1e-3 relative: the diffusion's splitting is second order in the
    step, the plan's RK4 of eq. 5 fourth order)."""
    from sooc_ros.core import Problem, Solver, StochasticSystem
    from sooc_ros.core.validity import cubature_moments

    s = StochasticSystem(n=2, m=1, k=1, drift=lambda x, u, t: ca_vertcat(x[1], u[0] - 0.5 * x[1]),
                         dispersion=lambda x, u, t: ca_vertcat(0.0, 0.3))
    pb = Problem(s, T=1.0, N=20, m0=[0.0, 0.0], P0=[[0.01, 0.002], [0.002, 0.02]],
                 running_cost=lambda m, P, u, t: u[0] ** 2, terminal_mean=[1.0, 0.0], propagation="linear")
    plan = Solver(pb).solve()
    means, covs = cubature_moments(s, plan)
    np.testing.assert_allclose(means, plan.mean, atol=1e-7)
    np.testing.assert_allclose(covs, plan.cov, rtol=1e-3, atol=1e-9)


def test_the_open_loop_growth_is_the_transition_matrixs_spectral_radius():
    """core.validity.open_loop_growth on linear SDEs, where it is exact: an inverted pendulum
    (x'' = w^2 x + u) grows by w T e-folds over T, a damped oscillator (x'' = -k x - c x' + u)
    decays by c T / 2; only the first is beyond GROWTH_WARN."""
    from sooc_ros.core import Problem, Solver, StochasticSystem
    from sooc_ros.core.validity import GROWTH_WARN, open_loop_growth

    for drift, growth in ((lambda x, u, t: ca_vertcat(x[1], 49.0 * x[0] + u[0]), 7.0),
                          (lambda x, u, t: ca_vertcat(x[1], -4.0 * x[0] - 0.6 * x[1] + u[0]), -0.3)):
        s = StochasticSystem(n=2, m=1, k=1, drift=drift, dispersion=lambda x, u, t: ca_vertcat(0.0, 0.01))
        pb = Problem(s, T=1.0, N=20, m0=[0.0, 0.0], P0=np.eye(2) * 1e-6,
                     running_cost=lambda m, P, u, t: u[0] ** 2, terminal_mean=[0.1, 0.0], propagation="linear")
        assert open_loop_growth(s, Solver(pb).solve()) == pytest.approx(growth, rel=1e-9, abs=1e-9)
    assert 7.0 > GROWTH_WARN > 0


def ca_vertcat(*args):
    import casadi as ca

    return ca.vertcat(*args)


def test_a_plan_beyond_its_linearisation_is_warned_of(tmp_path):
    """The planar arm at sigma = 0.05 N m/sqrt(s): Monte Carlo's hand std is about twice the
    first-order prediction (the issue's 2-4x); `sooc plan` says so on stderr (the cubature rule's
    covariance is far from the plan's), and says nothing at the task's own noise."""
    import yaml

    cfg = yaml.safe_load(_config("planar2.yaml").read_text())
    cfg["task"].update(sigma=0.05, urdf=str(_config("planar2.urdf")))
    f = tmp_path / "noisy.yaml"
    f.write_text(yaml.safe_dump(cfg))
    for task, warned in ((f, True), (_config("planar2.yaml"), False)):
        r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "plan", str(task), "--json", "--no-grid-error"],
                           capture_output=True, text=True, timeout=600)
        assert r.returncode == 0, r.stderr[-2000:]
        out = json.loads(r.stdout)["reach"]
        assert ("first-order prediction may not hold" in r.stderr) == warned, (task, r.stderr)
        assert (out["propagation_mismatch"] > 0.2) == warned and bool(out["propagation_warning"]) == warned


def test_riccati_ipm_solves_rank_deficient_terminal_constraints():
    """The planar arm's target constrained twice over (its final velocities fixed by a second,
    identical constraint: a Jacobian without full row rank, as a robot's end-effector constraint
    at a singular posture): the terminal constraints' Schur complement is singular at every
    delta_w, so without Ipopt's delta_c the IPM gave up (and Ipopt, to which it fell back, runs
    off to an unbounded cost here); with it the IPM converges to the optimum of the problem
    constrained once, which has the same feasible set (Ipopt's cost 1e-7 relative, controls
    1e-4 N m)."""
    import dataclasses

    from sooc_ros.core import Solver, TerminalConstraint

    spec = load_task(_config("planar2.yaml"), {"N": 30})
    pb = spec.problem
    twice = TerminalConstraint(lambda m, P: m[2:], [0.0, 0.0], [0.0, 0.0], "velocities_again")
    pb2 = dataclasses.replace(pb, terminal_constraints=list(pb.terminal_constraints) + [twice])
    ours = Solver(pb2, **spec.solver, codegen=True, methods=["riccati_ipm"])
    plan = ours.solve()
    ref = Solver(pb, **spec.solver, codegen=True, methods=["ipopt"]).solve()
    assert plan.meta["method"] == "riccati_ipm" and plan.success, plan.status
    assert ref.success and abs(plan.cost - ref.cost) <= 1e-7 * abs(ref.cost), (plan.cost, ref.cost)
    np.testing.assert_allclose(plan.u, ref.u, atol=1e-4)
    assert plan.meta["ipm"]["regularisations"] >= 1


def test_the_robot_plans_and_simulates_through_both_nodes():
    """planner_node and plant_simulator_node with `model:=urdf task_file:=planar2.yaml`: the
    JointState names are the URDF's joints, the plan equals the ROS-free one, and the simulator's
    end-point spread of its trials matches the plan's prediction within 4 standard errors plus the
    first-order propagation's few per cent (3 % here: see the cubature check above)."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from test_model_nodes import Rig, _values

    from sooc_ros.core import Solver

    r = Rig("urdf", 1000, 1e-3, task_file="planar2.yaml")
    try:
        spec = load_task(_config("planar2.yaml"))
        m0 = spec.problem.m0
        r.request(11, ["elbow", "shoulder"], [m0[1], m0[0]], [0.0, 0.0])  # any order
        st = r.status(11)
        assert st.level == DiagnosticStatus.OK, st.message
        vals = _values(st)
        direct = Solver(spec.problem, **spec.solver).solve()
        np.testing.assert_allclose(vals["cost"], direct.cost, rtol=1e-6)
        mean = r.msgs("predicted_mean")[-1]
        assert list(mean.joint_names) == ["shoulder", "elbow"] and len(mean.points[0].velocities) == 2
        assert list(r.msgs("muscle_commands")[-1].joint_names) == ["shoulder_torque", "elbow_torque"]
        sm = r.summary(11)
        assert sm.level == DiagnosticStatus.OK, sm.message
        sv = _values(sm)
        mc, pred = np.array(sv["endpoint_std_mc_m"][:2]), np.array(sv["endpoint_std_pred_m"][:2])
        se = pred / np.sqrt(2 * (1000 - 1))
        assert np.all(np.abs(mc - pred) < 4 * se + 0.03 * pred), (mc, pred)
    finally:
        r.close()


def test_an_antagonistic_pair_per_joint_co_contracts_when_variance_costs():
    """actuation: antagonistic (a variable-stiffness pair per joint): the drift is Pinocchio's
    forward dynamics of the pair's torque tau_max (u+ - u-) - (k0 + k (u+ + u-)) (q - q_rest); and
    the paper's result on a robot: with the end point's variance costed (q_var 1e4) the plan
    co-contracts more and its predicted hand spread is smaller than without (q_var 0)."""
    from sooc_ros.core import Solver

    fields = {"actuation": "antagonistic", "noise": "additive", "sigma": 0.01, "k_activation": 20.0,
              "k0": 1.0, "q_rest": [0.5, 1.0]}
    spec = load_task(_config("planar2.yaml"), fields)
    dyn, s = spec.context, spec.problem.system
    model, data = _pinocchio(dyn)
    rng = np.random.default_rng(5)
    for _ in range(5):
        q, v, u = rng.uniform(0.1, 2.0, 2), rng.uniform(-1, 1, 2), rng.uniform(0, 1, 4)
        tau = 5.0 * (u[0::2] - u[1::2]) - (1.0 + 20.0 * (u[0::2] + u[1::2])) * (q - [0.5, 1.0])
        f = np.array(s.f(np.r_[q, v], u, 0.0)).ravel()
        np.testing.assert_allclose(f[2:], pin.aba(model, data, q, v, tau), atol=1e-9)
    out = {}
    for qv in (0.0, 1e4):
        sp = load_task(_config("planar2.yaml"), {**fields, "q_var": qv})
        plan = Solver(sp.problem, **sp.solver, codegen=True).solve()
        assert plan.success, (qv, plan.status)
        out[qv] = sp.report(plan)
    assert out[1e4]["cocontraction"] > 3 * out[0.0]["cocontraction"], out
    assert np.all(np.array(out[1e4]["hand_std_pred_m"][:2]) < np.array(out[0.0]["hand_std_pred_m"][:2])), out


def test_the_robot_replans_and_sweeps(tmp_path):
    """`sooc replan --task planar2.yaml` (re-planning from measured states, ROS-free) and `sooc
    sweep` over q_var take the robot as any model: every re-plan is made (Newton or the IPM, no
    failure), and each sweep point is planned with its predicted and Monte Carlo end-point std."""
    import csv

    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "replan", "--task", str(_config("planar2.yaml")),
                        "--trials", "2", "--out", str(tmp_path / "replan")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    rep = json.loads((tmp_path / "replan" / "report.json").read_text())
    stats = rep["runs"][0]["replan"]
    assert rep["model"] == "urdf" and stats["replans"] > 0 and stats["failures"] == 0, stats
    sweep = tmp_path / "sweep.yaml"
    sweep.write_text(f"task: {_config('planar2.yaml')}\ngrid:\n  q_var: [0.0, 1.0e+3]\nmontecarlo: {{samples: 50, seed: 0}}\n")
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "sweep", str(sweep), "--out", str(tmp_path / "sw"),
                        "--quiet", "--no-figures"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    with (tmp_path / "sw" / "results.csv").open(newline="") as fh:
        rows = sorted(csv.DictReader(fh), key=lambda x: int(x["point"]))  # (workers finish in any order)
    assert [float(x["q_var"]) for x in rows] == [0.0, 1e3] and all(x["success"] == "True" for x in rows)
    assert float(rows[1]["endpoint_std_pred_x_m"]) < float(rows[0]["endpoint_std_pred_x_m"])
    assert all(float(x["endpoint_std_mc_x_m"]) > 0 for x in rows)


TIGHT_ELBOW = (0.7, 1.3)  # rad: the planar arm's plan without limits sweeps it from 0.51 to 1.46


def _tight_elbow_task(tmp_path) -> Path:
    """The planar arm's task file with `joint_limits: true` and its URDF's elbow limited to
    TIGHT_ELBOW."""
    import yaml

    urdf = _config("planar2.urdf").read_text()
    assert urdf.count('<limit lower="0.05" upper="3.0"') == 1  # the elbow's
    lo, hi = TIGHT_ELBOW
    (tmp_path / "tight.urdf").write_text(urdf.replace('<limit lower="0.05" upper="3.0"',
                                                      f'<limit lower="{lo}" upper="{hi}"'))
    cfg = yaml.safe_load(_config("planar2.yaml").read_text())
    cfg["task"].update(urdf="tight.urdf", joint_limits=True)
    f = tmp_path / "limited.yaml"
    f.write_text(yaml.safe_dump(cfg))
    return f


def test_joint_limits_are_kept_by_the_fast_method_through_sooc_plan(tmp_path):
    """`sooc plan` with `joint_limits: true` on the planar arm whose URDF limits the elbow to
    [0.7, 1.3] rad (its plan without limits sweeps it from 0.51 to 1.46 rad): the Riccati IPM,
    not Ipopt, makes the plan, the elbow reaches both limits and never leaves them
    (joint_limit_margin 0 within the IPM's tolerance), and the plan costs more than the free one."""
    f = _tight_elbow_task(tmp_path)
    free = _plan_cli(_config("planar2.yaml"), "--no-grid-error")
    out = _plan_cli(f, "--no-grid-error")
    assert out["success"] and out["method"] == "riccati_ipm", (out["method"], out["status"])
    assert -1e-9 <= out["joint_limit_margin"] < 1e-6
    assert free["joint_limit_margin"] > 0.04 and out["cost"] > free["cost"]


def test_replanning_keeps_the_joint_limits(tmp_path):
    """Shrinking-horizon re-plans (sooc_ros.replanning, what `sooc replan` and the planner's
    trial re-plans run) of the planar arm with the elbow limited to [0.7, 1.3] rad, from states
    off the plan (seeded): every re-plan converges without Ipopt and its mean keeps the elbow
    within the limits (to the IPM's tolerance), reaching them (the limits are active); from the
    plan's own state where it first holds the elbow on a limit, the plan it warm-starts from
    holds it there later on, so Newton gives way at once, saying so."""
    from sooc_ros.replanning import ShrinkingHorizon

    spec = load_task(_tight_elbow_task(tmp_path))
    ctrl = ShrinkingHorizon.of_spec(spec)
    plan = ctrl.plan(spec.problem.m0)
    elbow = 1  # the mean's second entry: the elbow's angle
    lo, hi = TIGHT_ELBOW

    def margin(p):  # the elbow's least distance to its limits over m(t_1) .. m(t_N)
        q = p.mean[1:, elbow]
        return min(q.min() - lo, hi - q.max())

    assert plan.success and plan.meta["method"] == "riccati_ipm" and -1e-9 <= margin(plan) < 1e-6
    rng = np.random.default_rng(7)
    margins = []
    for k in (6, 18, 30, 42):
        x = plan.mean[k] + np.concatenate([rng.normal(0, 0.01, 2), rng.normal(0, 0.05, 2)])
        x[elbow] = np.clip(x[elbow], lo + 1e-3, hi - 1e-3)
        re = ctrl.replan(x, plan, k)
        assert re.success and re.meta["method"] != "ipopt", (k, re.status, re.meta.get("method"))
        assert margin(re) >= -1e-9, (k, margin(re))
        margins.append(margin(re))
    assert min(margins) < 1e-6, margins  # some re-plans hold the elbow on a limit
    held = np.flatnonzero(np.minimum(plan.mean[:, elbow] - lo, hi - plan.mean[:, elbow]) < 1e-6)
    k = int(held[0])
    assert held[-1] > k + 1  # the plan holds a limit again after k
    re = ctrl.replan(plan.mean[k], plan, k)
    assert re.success and re.meta["method"] not in ("newton", "ipopt") and margin(re) >= -1e-9
    assert any(r.startswith("newton:") and "elbow on its bound" in r for r in re.meta["gave_up"]), re.meta


def test_the_planning_service_keeps_the_joint_limits(tmp_path):
    """The planner's service (sooc_ros.planning, what both nodes and the action serve) on the
    planar arm with the elbow limited to [0.7, 1.3] rad: a plan and then a warm-started one from
    a start 1 degree away both come from the Riccati methods, keep the elbow within the limits
    (to the IPM's tolerance) and hold it on one, and the report's joint_limit_margin says so."""
    from sooc_ros.planning import PlannerConfig, PlanningService, PlanRequest

    svc = PlanningService(PlannerConfig(model="urdf", task_file=str(_tight_elbow_task(tmp_path))))
    q0 = np.asarray(svc.spec.problem.m0[list(svc.io.positions)], float)
    lo, hi = TIGHT_ELBOW
    for dq in (0.0, np.deg2rad(1.0)):
        req = PlanRequest(names=svc.io.position_names, position=(q0 + dq).tolist(), velocity=[],
                          covariance=None, target=None)
        out = svc.plan(req)
        assert out.level == "OK" and out.plan is not None, out.message
        assert out.plan.meta["method"] != "ipopt", (dq, out.plan.meta)
        q = out.plan.mean[1:, 1]  # the elbow
        assert q.min() >= lo - 1e-9 and q.max() <= hi + 1e-9, (dq, q.min(), q.max())
        assert -1e-9 <= out.values["joint_limit_margin"] < 1e-6, out.values["joint_limit_margin"]
