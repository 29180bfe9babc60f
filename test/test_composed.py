"""Composed stage kernels (issue 38 item 2): the step's exact derivatives as an MX graph of the
model's small functions. Checked against the expanded SX derivatives (CasADi's AD on another
graph), central finite differences of the step, and the plans both give."""
from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest

from sooc_ros.core import InvalidProblem, PathConstraint, Solver
from sooc_ros.core.composed import composable
from sooc_ros.core.kernels import build_kernels, derivative_choice
from sooc_ros.models.files import config_dir
from sooc_ros.models.tasks import load_task

pytest.importorskip("adam")


def _dense(x) -> np.ndarray:
    return np.array(ca.densify(ca.DM(x)))


def _point(K, pb, seed: int):
    rng = np.random.default_rng(seed)
    n = pb.system.n
    z = np.concatenate([pb.m0 + 0.2 * rng.normal(size=n), 1e-3 * rng.normal(size=K.nz - n)])
    pv = np.concatenate([np.atleast_1d(v) for v in pb.all_parameters.values()])
    return [z, rng.normal(size=K.m), 0.05, pb.T / pb.N, pv], rng


def _same_kernels(ref, other, args, rng) -> None:
    """other's step, its Jacobian and its Lagrangian's Hessian (random multipliers) equal ref's at
    args to 1e-10 relative."""
    lam, mu = rng.normal(size=ref.nz), rng.normal(size=ref.nh)
    for name, extra in (("stage", []), ("stage_jac", []), ("stage_hess", [lam, mu, 0.7])):
        e, c = ref[name](*args, *extra), other[name](*args, *extra)
        e, c = (e, c) if isinstance(e, (list, tuple)) else ([e], [c])
        for a, b in zip(e, c):
            a, b = _dense(a), _dense(b)
            np.testing.assert_allclose(b, a, rtol=0, atol=1e-10 * max(1.0, np.abs(a).max(initial=0.0)), err_msg=name)


@pytest.mark.parametrize("fields,substeps", [({}, 1), ({"noise": "signal"}, 2),
                                             ({"covariance_step": "rk4"}, 1), ({"covariance_step": "midpoint"}, 1)])
def test_composed_kernels_equal_the_expanded_ones_and_finite_differences(fields, substeps):
    """On the planar arm (dense M(q), torque noise through M^-1; with path constraints on the
    joint angles and their speeds and signal-dependent noise, two RK4 substeps; with the
    congruent covariance step, the urdf model's default, with the midpoint one and with RK4's), at
    5 random points: the composed step, its Jacobian and its Lagrangian's Hessian equal the
    expanded kernels' to 1e-10 relative, and the Jacobian equals central differences of the step
    to 1e-6."""
    spec = load_task(config_dir() / "planar2.yaml", {"N": 20, **fields})
    pb = spec.problem
    if substeps == 2:  # a path constraint curved in the state (the kernels' Jh and the Hessian's mu)
        pb = dataclasses.replace(pb, path_constraints=[PathConstraint(
            lambda m, u, t: ca.vertcat(m[0] * m[1], ca.sin(m[1]) + m[3] ** 2), [-9.0, -9.0], [9.0, 9.0], "curved")])
    E = build_kernels(pb, substeps, derivatives="expanded")
    C = build_kernels(pb, substeps, derivatives="composed")
    assert (E.derivatives, C.derivatives) == ("expanded", "composed")
    for seed in range(5):
        args, rng = _point(E, pb, seed)
        _same_kernels(E, C, args, rng)
        J = _dense(C["stage_jac"](*args)[0])
        zu, eps = np.concatenate([args[0], args[1]]), 1e-6
        for j in range(zu.size):
            d = np.zeros(zu.size)
            d[j] = eps
            hi = _dense(C["stage"](zu[:E.nz] + d[:E.nz], zu[E.nz:] + d[E.nz:], *args[2:])[0])
            lo = _dense(C["stage"](zu[:E.nz] - d[:E.nz], zu[E.nz:] - d[E.nz:], *args[2:])[0])
            np.testing.assert_allclose(J[:, j], ((hi - lo) / (2 * eps)).ravel(), atol=1e-6)
    assert pb.covariance_step == fields.get("covariance_step", "congruent")
    if substeps == 2:
        assert C.nh == 2  # the path constraints are in the composed Hessian


def test_composed_kernels_plan_what_the_expanded_ones_plan():
    """The Riccati IPM on the planar arm: the same iterations and the same optimum (1e-9) with
    either kind of kernel, compiled."""
    spec = load_task(config_dir() / "planar2.yaml", {"N": 30})
    pb = spec.problem
    plans = [Solver(pb, kernels=build_kernels(pb, codegen=True, derivatives=d), **spec.solver).solve()
             for d in ("expanded", "composed")]
    assert all(p.success for p in plans)
    assert plans[0].meta["method"] == plans[1].meta["method"] == "riccati_ipm"
    assert plans[0].iterations == plans[1].iterations
    assert abs(plans[0].cost - plans[1].cost) <= 1e-9 * abs(plans[0].cost)
    np.testing.assert_allclose(plans[1].u, plans[0].u, atol=1e-7)


def test_which_derivatives_serve_which_problem():
    """auto keeps the small models expanded (the chain and the paper's arm keep their kernels);
    composed is refused, saying why, where its structure does not hold (a Gaussian propagation,
    a running cost curved in P); an unknown choice is refused naming the choices."""
    for name in ("planar2.yaml", "arm_reaching.yaml", "chain.yaml"):
        assert derivative_choice(load_task(config_dir() / name).problem) == "expanded"
    spider = load_task(config_dir() / "spider.yaml").problem
    with pytest.raises(InvalidProblem, match="propagation 'gaussian'"):
        derivative_choice(spider, "composed")
    pb = load_task(config_dir() / "planar2.yaml").problem
    assert composable(pb) is None
    pb.running_cost = {**pb.cost_terms("running"), "p2": lambda m, P, u, t: ca.sumsqr(P)}
    assert "curved in the covariance" in composable(pb)
    with pytest.raises(InvalidProblem, match="derivatives must be one of"):
        derivative_choice(pb, "fast")


def test_a_long_generated_function_is_spilled_into_pieces_that_compute_the_same(tmp_path, monkeypatch):
    """core.codegen.spill_large_functions: a straight-line function above the threshold becomes
    pieces over one array of its values; compiled, it returns CasADi's own evaluation bit for bit,
    and a function under the threshold is left as generated."""
    import subprocess

    from sooc_ros.core import codegen

    x = ca.SX.sym("x", 5)
    e = x
    for _ in range(30):
        e = ca.sin(1.1 * e + ca.cos(e[::-1]))
    f = ca.Function("spilled", [x], [ca.jacobian(e, x)], {"cse": True})
    plain = codegen._generate(str(tmp_path), "plain", [f]).read_text()
    assert "_piece" not in plain
    monkeypatch.setattr(codegen, "SPILL_MIN_STATEMENTS", 100)
    monkeypatch.setattr(codegen, "SPILL_PIECE", 300)
    src = codegen._generate(str(tmp_path), "spilled", [f])
    text = src.read_text()
    assert text.count("_piece") >= 2 * (f.n_instructions() // 300), "not cut into pieces"
    lib = tmp_path / "spilled.so"
    subprocess.run([codegen.compiler(), "-O1", "-fPIC", "-shared", str(src), "-o", str(lib), "-lm"], check=True)
    g = ca.external("spilled", str(lib))
    for seed in range(3):
        v = np.random.default_rng(seed).normal(size=5)
        np.testing.assert_array_equal(_dense(g(v)), _dense(f(v)))


@pytest.mark.parametrize("step", ["congruent", "midpoint"])
def test_a_six_joint_robot_gets_composed_kernels_that_match_finite_differences(step):
    """The UR5 (example-robot-data, 12 states; its task file's midpoint covariance step and the
    model's default congruent one): auto composes its derivatives; uncompiled, at one point, the
    Jacobian's columns equal central differences of the step (1e-6) and the Hessian's mean and
    control columns central differences of the Lagrangian's gradient (1e-5)."""
    pb = load_task(config_dir() / "ur5.yaml", {"N": 20, "covariance_step": step}).problem
    assert derivative_choice(pb) == "composed"
    K = build_kernels(pb, derivatives="composed")
    args, rng = _point(K, pb, 3)
    lam, sig = rng.normal(size=K.nz), 0.7
    nz, n = K.nz, pb.system.n
    zu = np.concatenate([args[0], args[1]])
    J = _dense(K["stage_jac"](*args)[0])
    Hu = _dense(K["stage_hess"](*args, lam, np.zeros(0), sig))
    H = Hu + np.triu(Hu, 1).T

    def step(v):
        return _dense(K["stage"](v[:nz], v[nz:], *args[2:])[0]).ravel()

    def grad(v):  # d/d(z, u) of sigma l - lam' z_next, from the (exact) Jacobian and running cost
        Jv = _dense(K["stage_jac"](v[:nz], v[nz:], *args[2:])[0])
        g = _dense(K["stage_grad"](v[:nz], v[nz:], *args[2:])).ravel()
        return sig * g - Jv.T @ lam

    for j in list(range(0, n, 3)) + [n + 5, nz + 2]:  # mean, covariance and control columns
        d = np.zeros(zu.size)
        d[j] = 1e-6
        np.testing.assert_allclose(J[:, j], (step(zu + d) - step(zu - d)) / 2e-6, atol=1e-6, rtol=1e-6)
        if j < n or j >= nz:
            np.testing.assert_allclose(H[:, j], (grad(zu + d) - grad(zu - d)) / 2e-6, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("derivatives", ["expanded", "composed"])
def test_the_closed_form_drift_jacobian_gives_the_kernels_of_ad_through_the_drift(derivatives):
    """The urdf model hands the kernels df/dx = M^-1 (dtau/dx - dID/dx) (StochasticSystem's
    drift_jacobian) instead of CasADi's AD through the solve of M q'' = tau - h: on the planar arm
    with the antagonistic pair (springs in q), the step, its Jacobian and its Lagrangian's Hessian
    equal those of the same system without the hook to 1e-10 relative at 3 random points; a
    drift_jacobian of the wrong shape is refused, naming it."""
    import dataclasses

    from sooc_ros.core import StochasticSystem

    pb = load_task(config_dir() / "planar2.yaml", {"N": 10, "actuation": "antagonistic", "k0": 1.5}).problem
    assert pb.system.drift_jacobian is not None
    plain = dataclasses.replace(pb, system=dataclasses.replace(pb.system, drift_jacobian=None))
    H = build_kernels(pb, derivatives=derivatives)
    A = build_kernels(plain, derivatives=derivatives)
    for seed in range(3):
        args, rng = _point(H, pb, seed)
        args[1] = rng.uniform(0, 1, H.m)
        _same_kernels(A, H, args, rng)
    with pytest.raises(InvalidProblem, match=r"drift_jacobian\(x, u, t\) must have shape \(2, 2\)"):
        StochasticSystem(n=2, m=1, k=1, drift=lambda x, u, t: ca.vertcat(x[1], u), dispersion=lambda x, u, t: ca.vertcat(0, 1),
                         drift_jacobian=lambda x, u, t: ca.SX.zeros(2, 1))
