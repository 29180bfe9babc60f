"""The paper's three examples as models (Section 3, 4; arm_model.md)."""
import json
import subprocess

import numpy as np
from procutil import sooc_exe, share_dir
import pytest

from sooc_ros.core import Solver, monte_carlo, solve
from sooc_ros.models import arm6, spider, stiffness1d
from sooc_ros.models.tasks import load_arm, load_task

ARM = load_arm("arm6.yaml")
Q_EQ = np.deg2rad([45.0, 70.0])


@pytest.mark.parametrize("level", [0.0, 0.3, 1.0])
def test_arm_static_equilibrium_sign_check(level):
    qdd = np.asarray(ARM.forward_dynamics(Q_EQ, [0, 0], np.full(6, level))).ravel()
    assert np.all(np.abs(qdd) < 0.01), qdd


def test_arm_resting_tensions_pull():
    T = np.asarray(ARM.tension(Q_EQ, [0, 0], np.zeros(6))).ravel()
    np.testing.assert_allclose(-T[[0, 2, 4]], [48.1, 21.2, 63.4], atol=0.5)  # pulling: negative here
    np.testing.assert_allclose(T[[0, 2, 4]], T[[1, 3, 5]], rtol=2e-3)  # antagonists balance


def test_arm_kinematics_and_impedance():
    q = ARM.inverse_kinematics([0.05, 0.35])
    np.testing.assert_allclose(ARM.hand_np(q), [0.05, 0.35], atol=1e-12)
    assert q[1] > 0  # elbow flexed
    with pytest.raises(ValueError, match="outside the arm's reach"):
        ARM.inverse_kinematics([0.0, 0.7])
    u_lo, u_hi = np.full(6, 0.1), np.full(6, 0.9)
    Kq_lo = np.asarray(ARM.joint_stiffness(q, [0, 0], u_lo))
    Kq_hi = np.asarray(ARM.joint_stiffness(q, [0, 0], u_hi))
    # -dtau/dq = A diag(k0 + k u) A^T (independent derivation)
    A = ARM.p.A
    np.testing.assert_allclose(Kq_hi, A @ np.diag(ARM.p.k0 + ARM.p.k * u_hi) @ A.T, rtol=1e-10)
    assert np.all(np.linalg.eigvalsh(Kq_hi - Kq_lo) > 0)  # co-contraction stiffens
    Bq = np.asarray(ARM.joint_damping(q, [0, 0], u_hi))
    np.testing.assert_allclose(Bq, A @ np.diag(ARM.p.b0 + ARM.p.b * u_hi) @ A.T, rtol=1e-10)
    w_lo, _ = ARM.stiffness_ellipse(q, u_lo)
    w_hi, _ = ARM.stiffness_ellipse(q, u_hi)
    assert np.all(w_hi > w_lo) and np.all(w_lo > 0)


def test_arm_torque_level_noise_uses_inverse_inertia():
    params = arm6.Arm6Params.from_dict(
        __import__("yaml").safe_load(open(share_dir() / "config/arm6.yaml")),
        noise_level="torque")
    arm = arm6.Arm6(params)
    x = np.array([0.3, 1.2, 0.0, 0.0])
    G = np.asarray(arm.system().G(x, np.zeros(6), 0.0))
    Minv = np.linalg.inv(np.asarray(arm.inertia(x[:2])))
    np.testing.assert_allclose(G[2:], Minv @ np.diag(params.sigma), rtol=1e-12)
    np.testing.assert_allclose(G[:2], 0.0)


@pytest.fixture(scope="module")
def arm_plans():
    out = {}
    for qv in (0.0, 1e4):
        spec = load_task("arm_reaching.yaml", {"q_var": qv})
        out[qv] = (spec, Solver(spec.problem).solve())
    return out


@pytest.mark.parametrize("qv,cost", [(0.0, 2.3698), (1e4, 10.911)])
def test_arm_plans_match_cross_check_costs(arm_plans, qv, cost):
    _, plan = arm_plans[qv]
    assert plan.success
    assert plan.cost == pytest.approx(cost, rel=0.01)


def test_arm_variance_cost_cocontracts_and_shrinks_endpoint_std(arm_plans):
    (s0, p0), (s1, p1) = arm_plans[0.0], arm_plans[1e4]
    ci0, ci1 = arm6.cocontraction_index(p0.u), arm6.cocontraction_index(p1.u)
    assert ci1 > 0.3 and ci1 > 10 * ci0 + 0.1
    std = lambda s, p: np.sqrt(np.diag(s.context.hand_covariance(p.mean[-1, :2], p.cov[-1][:2, :2])))  # noqa: E731
    assert np.all(std(s1, p1) < 0.8 * std(s0, p0))


@pytest.mark.parametrize("qv", [0.0, 1e4])
def test_arm_monte_carlo_confirms_predicted_endpoint_std(arm_plans, qv):
    spec, plan = arm_plans[qv]
    mc = monte_carlo(spec.problem.system, plan, samples=600, dt=1e-3, seed=21)
    ends = spec.context.hand_np(mc.paths[:, -1, :2])
    pred = np.sqrt(np.diag(spec.context.hand_covariance(plan.mean[-1, :2], plan.cov[-1][:2, :2])))
    np.testing.assert_allclose(ends.std(0, ddof=1), pred, rtol=0.15)
    np.testing.assert_allclose(ends.mean(0), [0.0, 0.4], atol=0.004)


def test_stiffness_cost27_u_grows_with_noise_and_weight():
    def mean_abs_u(q, g2):
        task = stiffness1d.StiffnessTask(cost="cost27", q=q, q_f=q, g=np.sqrt(g2), T=20.0, N=200,
                                         m0=0.0, P0=0.0)
        p = solve(stiffness1d.problem(task))
        assert p.success
        return float(np.mean(np.abs(p.u)))

    by_g = [mean_abs_u(10.0, g2) for g2 in (0.1, 0.2, 0.3, 0.4)]
    by_q = [mean_abs_u(q, 0.2) for q in (10.0, 20.0, 40.0, 80.0)]
    assert all(b > a for a, b in zip(by_g, by_g[1:])), by_g
    assert all(b > a for a, b in zip(by_q, by_q[1:])), by_q


def test_lqg_gain_all_cases_solve_the_riccati_ode():
    t = np.linspace(0, 3, 3001)
    for q, qf in [(4.0, 1.0), (4.0, 2.0), (4.0, 6.0)]:
        k = stiffness1d.lqg_gain(t, q, qf, 3.0)
        assert k[-1] == pytest.approx(-qf)
        dk = np.gradient(k, t)
        np.testing.assert_allclose(dk[10:-10], q - k[10:-10] ** 2, atol=1e-3)


@pytest.mark.parametrize("g,chosen", [(0.0, "right"), (1.0, "left")])
def test_spider_chooses_target_by_noise(g, chosen):
    task = spider.SpiderTask(g=g)
    costs = {}
    for side in spider.TARGETS:
        p = solve(spider.problem(task, side))
        assert p.success
        np.testing.assert_allclose(p.mean[-1], spider.TARGETS[side], atol=1e-6)
        costs[side] = p.cost
    assert min(costs, key=costs.get) == chosen


@pytest.mark.parametrize("m,P", [((0.0, 0.0), ((1e-3, 0.0), (0.0, 1e-3))),
                                 ((0.05, 0.01), ((4e-3, 1e-3), (1e-3, 2e-3))),
                                 ((-0.02, -0.03), ((1e-2, -3e-3), (-3e-3, 5e-3)))])
def test_spider_expectations_over_both_sides_are_the_monte_carlo_and_bonnets_derivatives(m, P):
    """E[phi] over the whole landscape (the step at x = 0 and the bridge) against 400,000 samples of
    N(m, P) within 4 standard errors; E[d phi/dx], E[d phi/dy] against central differences of
    E[phi] in m (Bonnet's theorem), and E[d phi/dy] against the samples' y-derivative (x > 0)."""
    import casadi as ca

    ms, Ps = ca.SX.sym("m", 2), ca.SX.sym("P", 2, 2)
    f = ca.Function("f", [ms, Ps], list(spider.expectations(ms, Ps, 4.0, 0.01)))
    m, P = np.array(m), np.array(P)
    E, dx, dy = (float(v) for v in f(m, P))
    X = np.random.default_rng(1).multivariate_normal(m, P, 400_000)
    bridge = np.exp(-X[:, 1] ** 2 / (2 * 0.01 ** 2)) / (0.01 * np.sqrt(2 * np.pi))
    phi = np.where(X[:, 0] <= 0, 4.0, bridge)
    assert abs(E - phi.mean()) <= 4 * phi.std() / np.sqrt(phi.size)
    dphi_dy = np.where(X[:, 0] <= 0, 0.0, -X[:, 1] / 0.01 ** 2 * bridge)
    assert abs(dy - dphi_dy.mean()) <= 4 * dphi_dy.std() / np.sqrt(phi.size) + 1e-9
    h = 1e-6
    for d, e in ((dx, (h, 0.0)), (dy, (0.0, h))):
        fd = (float(f(m + e, P)[0]) - float(f(m - e, P)[0])) / (2 * h)
        assert d == pytest.approx(fd, rel=1e-6, abs=1e-6)


def test_spider_final_means_match_the_monte_carlo_where_one_gaussian_can():
    """With the expectations over both sides: y(T) (linear, Gaussian) within 3 standard errors for
    both targets; x(T) of the right target, over the bridge, within 3 standard errors at g = 0.5
    and 1; the left target's x(T) is bimodal (trials that start at x > 0 off the bridge's midline
    hardly move), which the bimodality coefficient says (> 5/9) and the mean cannot match."""
    from sooc_ros.analysis.reproduce import BIMODAL, _final_stats

    for g in (0.5, 1.0):
        task = spider.SpiderTask(g=g, N=100)
        for side in ("left", "right"):
            p = solve(spider.problem(task, side))
            mc = monte_carlo(spider.system(task, side), p, samples=2000, seed=0)
            r = _final_stats(g, side, p, mc, 2000)
            assert r["mean_error_in_se"][1] < 3 and r["unimodal"][1], r
            if side == "right":
                assert r["mean_error_in_se"][0] < 3, r
            else:
                assert r["bimodality_coefficient"][0] > BIMODAL and r["mean_error_in_se"][0] > 3, r


def test_arm_activation_noise_is_signal_dependent_and_the_monte_carlo_agrees():
    """noise_level activation: G = [0; -M(q)^-1 A diag(s u)] (six channels, none at u = 0), against
    the arm's own inertia and moment arms in numpy; a plan's predicted end-point std within 3
    standard errors of 1,000 Monte Carlo trials."""
    import casadi as ca

    from sooc_ros.models import endpoints as E

    spec = load_task("arm_reaching.yaml", {"N": 40, "noise_level": "activation", "activation_sigma": 2.4})
    system, arm = spec.problem.system, spec.context
    assert system.k == 6
    x, u = np.array([0.3, 1.9, 0.2, -0.1]), np.linspace(0.1, 0.6, 6)
    G = np.asarray(system.G(x, u, 0.0))
    M = np.asarray(ca.Function("M", [], [arm._inertia(ca.DM(x[:2]))])()["o0"])
    np.testing.assert_allclose(G[2:], -np.linalg.solve(M, arm.p.A @ np.diag(2.4 * u)), rtol=1e-12)
    assert np.all(G[:2] == 0) and np.all(np.asarray(system.G(x, np.zeros(6), 0.0)) == 0)
    plan = solve(spec.problem)
    assert plan.success
    mc = monte_carlo(system, plan, samples=1000, seed=2)
    pred = E.predicted_std(spec.model_def, spec.task, spec.context, plan.mean[-1], plan.cov[-1])
    ends = E.endpoints(spec.model_def, spec.task, spec.context, mc.paths[:, -1]).std(0, ddof=1)
    assert np.all(np.abs(ends - pred) <= 3 * ends / np.sqrt(2 * 999)), (pred, ends)


@pytest.fixture(scope="module")
def hold_plans():
    """The paper's reach with a 0.2 s hold (T = 0.8 s, N = 80), q_var = 1e4, under additive and
    signal-dependent noise (config/sweeps/hold.yaml's points)."""
    out = {}
    for noise in ("acceleration", "activation"):
        spec = load_task("arm_reaching.yaml", {"T": 0.8, "N": 80, "hold": 0.2, "noise_level": noise,
                                               "activation_sigma": 2.4})
        plan = solve(spec.problem)
        assert plan.success, plan.status
        out[noise] = (spec, plan)
    return out


def test_a_hold_keeps_the_hand_at_the_target_and_averages_the_variance_over_it(hold_plans):
    """task.hold: at every node of the last 0.2 s the hand's mean is at the target at rest, and
    the variance cost is q_var times the time-average of tr(Qbar P) over the hold (Simpson's rule
    on the plan's nodes, an independent quadrature of the plan's covariances, within 1 %)."""
    spec, plan = hold_plans["acceleration"]
    arm, task = spec.context, spec.task
    k = int(round((task.T - task.hold) / (task.T / task.N)))  # the hold's first node
    hand = np.array([arm.hand_np(q) for q in plan.mean[k:, :2]])
    np.testing.assert_allclose(hand, np.tile(task.target_hand, (plan.N + 1 - k, 1)), atol=1e-7)
    np.testing.assert_allclose(plan.mean[k:, 2:4], 0.0, atol=1e-7)
    assert np.linalg.norm(arm.hand_np(plan.mean[k - 5, :2]) - task.target_hand) > 1e-3  # still moving before
    w = task.q_var * np.asarray(task.q_var_diag)
    v = np.array([np.dot(w, np.diag(P)) for P in plan.cov[k:]])
    h = task.T / task.N
    simpson = h / 3 * (v[0] + v[-1] + 4 * v[1:-1:2].sum() + 2 * v[2:-1:2].sum())  # 20 intervals: even
    assert plan.cost_terms["variance"] == pytest.approx(simpson / task.hold, rel=1e-2)
    rep = spec.model_def.report(task, plan, spec.context)
    assert {"cocontraction_index_movement", "cocontraction_index_hold", "hand_std_hold_rms_m"} <= set(rep)
    with pytest.raises(ValueError, match="task.hold"):
        load_task("arm_reaching.yaml", {"hold": 0.6})


def test_co_contraction_over_a_hold_under_both_noise_models(hold_plans):
    """docs/sweeps.md: with the variance penalised over a post-movement hold, additive noise makes
    the optimum co-contract, most during the hold (index > 1 there, against 0.85 moving);
    signal-dependent noise keeps it below 0.1 in both phases. Both plans' end-point stds hold
    against 1,000 Monte Carlo trials (within 3 standard errors)."""
    from sooc_ros.models import endpoints as E

    rep = {k: s.model_def.report(s.task, p, s.context) for k, (s, p) in hold_plans.items()}
    add, sdn = rep["acceleration"], rep["activation"]
    assert add["cocontraction_index_hold"] > 1.0 and add["cocontraction_index_hold"] > add["cocontraction_index_movement"] > 0.5
    assert sdn["cocontraction_index_hold"] < 0.1 and sdn["cocontraction_index_movement"] < 0.1
    for spec, plan in hold_plans.values():
        mc = monte_carlo(spec.problem.system, plan, samples=1000, seed=5)
        pred = E.predicted_std(spec.model_def, spec.task, spec.context, plan.mean[-1], plan.cov[-1])
        ends = E.endpoints(spec.model_def, spec.task, spec.context, mc.paths[:, -1]).std(0, ddof=1)
        assert np.all(np.abs(ends - pred) <= 3 * ends / np.sqrt(2 * 999)), (pred, ends)


def test_a_bound_on_the_hand_variance_is_met_by_co_contraction_only_under_additive_noise():
    """task.hand_var_max, no variance cost (q_var 0): the plan's final hand variance tr(J P_q J^T)
    meets the bound (active: equal to it within Ipopt's bound relaxation), 1,000 Monte Carlo trials' total
    hand variance within 3 standard errors of it; under additive noise the plan co-contracts
    (index > 0.8) to meet it, under signal-dependent noise it does not (< 0.1), at a fraction of
    the effort."""
    out = {}
    for noise in ("acceleration", "activation"):
        spec = load_task("arm_reaching.yaml", {"q_var": 0.0, "hand_var_max": 4e-5, "noise_level": noise,
                                               "activation_sigma": 2.4})
        plan = solve(spec.problem)
        assert plan.success, plan.status
        arm = spec.context
        J = arm.jacobian_np(plan.mean[-1, :2])
        var = np.trace(J @ plan.cov[-1][:2, :2] @ J.T)
        assert var == pytest.approx(4e-5, abs=2e-8)  # Ipopt relaxes a bound by 1e-8
        mc = monte_carlo(spec.problem.system, plan, samples=1000, seed=6)
        ends = np.array([arm.hand_np(q) for q in mc.paths[:, -1, :2]])
        C = np.cov(ends.T)
        se = np.sqrt(2 * np.sum(C ** 2) / 999)  # the s.e. of a Gaussian sample's trace of covariance
        assert abs(np.trace(C) - var) < 3 * se, (np.trace(C), var, se)
        out[noise] = (arm6.cocontraction_index(plan.u), arm6.effort(plan.u, spec.task.T / spec.task.N))
    assert out["acceleration"][0] > 0.8 and out["activation"][0] < 0.1
    assert out["activation"][1] < 0.25 * out["acceleration"][1]
    with pytest.raises(ValueError, match="hand_var_max"):
        load_task("arm_reaching.yaml", {"hand_var_max": -1.0})


def test_spider_taylor_misses_the_noise():
    # with taylor1 the bridge looks as wide at g = 1 as at g = 0: the right target stays cheap
    task = spider.SpiderTask(g=1.0)
    p = solve(spider.problem(task, "right", propagation="taylor1"))
    assert p.cost < 0.25


def test_reproduce_cli_small(tmp_path):
    r = subprocess.run([sooc_exe(), "reproduce", "all", "--out", str(tmp_path),
                        "--g", "0", "1", "--qvar", "0", "--samples", "10"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["fig1"]["chosen"] == ["right", "left"] and len(s["fig1"]["cost_right"]) == 2
    assert s["fig2"]["lqg_max_abs_error"] < 1e-3 and len(s["fig2"]["cost27"]) == 8
    run = s["fig3"]["runs"][0]
    for key in ("q_var", "cost", "effort", "cocontraction_index", "endpoint_std_pred_m", "endpoint_std_mc_m",
                "endpoint_mean_error_m", "hit_rate", "samples"):
        assert key in run
    assert run["samples"] == 10
    # the paper states no cap on the activations: the last run is the largest q_var uncapped
    assert [r["u_max"] for r in s["fig3"]["runs"]] == [1.0, None]
    # (at q_var = 0 the cap is not active: the two optima agree to the solver's tolerance)
    assert s["fig3"]["runs"][1]["u_peak"] == pytest.approx(s["fig3"]["runs"][0]["u_peak"], rel=1e-6)
    # accuracy figures: grid-error estimates, the spider's spread, E|v| at T, variance gaps
    assert all(e >= 0 for e in s["fig1"]["grid_error_right"] + s["fig1"]["grid_error_left"])
    spread = {(r["g"], r["target"]): r for r in s["fig1"]["final_spread"]}
    assert set(spread) == {(0.0, "left"), (0.0, "right"), (1.0, "left"), (1.0, "right")}
    assert all(len(r["mc_std_final_se"]) == 2 for r in spread.values())
    assert set(s["fig1"]["mc_std_final"]) == {"left g=0", "right g=0", "left g=1", "right g=1"}
    assert all(r["std_T_mc"] > 0 and r["std_T_mc_se"] > 0 for r in s["fig2"]["cost27"])
    for key in ("grid_error_cost_abs", "speed_T_pred", "speed_T_mc", "var_rel_error_max", "var_rel_error_se"):
        assert run[key] >= 0, key
    assert run["var_rel_error_se"] == pytest.approx((2 / 9) ** 0.5)
    for f in ("fig1.png", "fig2.png", "fig3.png"):
        assert (tmp_path / f).stat().st_size > 10_000
    assert "hit_rate" in s["definitions"] and "cocontraction_index" in s["definitions"]


def test_arm_impedance_is_symmetric_positive_definite_and_the_torque_derivative():
    """Joint stiffness R = -dtau/dq and damping B = -dtau/dq_dot along a plan: symmetric, positive
    definite at every node, equal to central finite differences of the model's joint torques to
    1e-6 relative; hand stiffness = J^-T R J^-1."""
    from sooc_ros.models import arm6
    from sooc_ros.models.tasks import load_arm

    arm = load_arm("arm6.yaml")
    rng = np.random.default_rng(4)
    N = 12
    mean = np.column_stack([np.linspace(0.06, 0.6, N + 1), np.linspace(2.5, 1.7, N + 1),
                            rng.normal(0, 0.5, (N + 1, 2))])
    u = rng.uniform(0, 1, (N, 6))
    imp = arm6.impedance(arm, mean, u)
    U = np.vstack([u, u[-1:]])
    h = 1e-6
    for k in range(N + 1):
        q, dq, uk = mean[k, :2], mean[k, 2:], U[k]
        for M in (imp.joint_stiffness[k], imp.joint_damping[k], imp.hand_stiffness[k]):
            assert np.allclose(M, M.T, rtol=1e-9, atol=1e-9)
            assert np.linalg.eigvalsh(0.5 * (M + M.T)).min() > 0
        for which, M in ((0, imp.joint_stiffness[k]), (1, imp.joint_damping[k])):
            fd = np.zeros((2, 2))
            for j in range(2):
                e = np.zeros(2)
                e[j] = h
                args_p = (q + e, dq, uk) if which == 0 else (q, dq + e, uk)
                args_m = (q - e, dq, uk) if which == 0 else (q, dq - e, uk)
                fd[:, j] = -(np.asarray(arm.torque(*args_p)).ravel() - np.asarray(arm.torque(*args_m)).ravel()) / (2 * h)
            np.testing.assert_allclose(M, fd, rtol=1e-6, atol=1e-6 * np.abs(M).max())
        J = np.asarray(arm.jacobian(q))
        np.testing.assert_allclose(J.T @ imp.hand_stiffness[k] @ J, imp.joint_stiffness[k], rtol=1e-9)


def test_arm_impedance_along_a_plan_is_the_per_node_evaluation():
    """The mapped evaluation (one call over the N + 1 nodes) gives what the model's functions give
    node by node (joint_stiffness, joint_damping, hand_stiffness with a numeric J^-1) to 1e-10."""
    from sooc_ros.models import arm6
    from sooc_ros.models.tasks import load_arm

    arm = load_arm("arm6.yaml")
    rng = np.random.default_rng(7)
    for N in (1, 60):
        mean = np.column_stack([np.linspace(0.06, 0.6, N + 1), np.linspace(2.5, 1.7, N + 1),
                                rng.normal(0, 0.5, (N + 1, 2))])
        u = rng.uniform(0, 1.5, (N, 6))
        imp = arm6.impedance(arm, mean, u)
        U = np.vstack([u, u[-1:]])
        for k in range(N + 1):
            q, dq = mean[k, :2], mean[k, 2:]
            for got, want in ((imp.joint_stiffness[k], arm.joint_stiffness(q, dq, U[k])),
                              (imp.joint_damping[k], arm.joint_damping(q, dq, U[k])),
                              (imp.hand_stiffness[k], arm.hand_stiffness(q, U[k]))):
                want = np.asarray(want)
                np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    q = rng.normal(0, 1.5, (20, 2))  # the vectorised Jacobian the scene uses: the model's own
    np.testing.assert_allclose(arm.jacobian_np(q), [np.asarray(arm.jacobian(x)) for x in q], rtol=1e-12, atol=1e-14)


def test_sooc_models_lists_every_model_with_its_task_file():
    """`sooc models`: the built-in models (the default marked) and the installed ones, each with a
    task file that exists and names it (so the nodes can start from it)."""
    import json
    import subprocess
    import sys

    from sooc_ros.models.base import BUILTIN, DEFAULT
    from sooc_ros.models.files import load_yaml, resolve_config

    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "models", "--json"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    rows = {row["name"]: row for row in json.loads(r.stdout)}
    assert set(BUILTIN) <= set(rows) and [n for n, row in rows.items() if row.get("default")] == [DEFAULT]
    for name in BUILTIN:
        assert load_yaml(resolve_config(rows[name]["task_file"]))["model"] == name
    assert rows[DEFAULT]["outputs"] == ["stiffness", "hand_stiffness"]


def test_the_activation_cap_bounds_the_hand_stiffness_the_docs_quote():
    """docs/reproducing.md's stiffness figures: at the target posture the hand stiffness is
    21/42 N/m at rest and 63/125 N/m with every muscle at u = 1 (the most the cap allows); the
    capped plan (q_var 1e4, N 60) reaches about 160 N/m along the reach, the uncapped one
    (u_max 1000: the cross-check's u >= 0 row, cost 8.712) 216 N/m."""
    from sooc_ros.core import Solver
    from sooc_ros.models.tasks import load_arm, load_task

    arm = load_arm("arm6.yaml")
    q_T = arm.inverse_kinematics(load_task("arm_reaching.yaml").task.target_hand)  # (0, 0.4) m
    for u, expected in ((0.0, (21, 42)), (1.0, (63, 125))):
        np.testing.assert_allclose(np.linalg.eigvalsh(arm.hand_stiffness(q_T, np.full(6, u))), expected, atol=1.0)
    peaks = {}
    for u_max in (1.0, 1000.0):
        s = load_task("arm_reaching.yaml", {"N": 60, "q_var": 1e4, "u_max": u_max})
        plan = Solver(s.problem, **s.solver).solve()
        assert plan.success, plan.status
        peaks[u_max] = (plan.cost, max(np.linalg.eigvalsh(arm.hand_stiffness(plan.mean[k, :2], plan.u[min(k, plan.N - 1)])).max()
                                       for k in range(plan.N + 1)))
    assert abs(peaks[1.0][0] - 10.911) < 1e-3 and 150 < peaks[1.0][1] < 165
    assert abs(peaks[1000.0][0] - 8.712) < 1e-3 and abs(peaks[1000.0][1] - 216) < 2


def test_the_spiders_gaussian_is_exact_where_its_trials_never_reach_the_step():
    """The spider from m0 = (-0.5, 0), P0 = 1e-4 I, to the left target at g = 0.05: every trial
    stays where phi = c (x <= 0: the step at x = 0 is 10 standard deviations away), the dynamics
    are linear and one Gaussian is their exact law. 4,000 trials: the final mean within 3 SE and
    every entry of the final covariance within 3 SE of the plan's (docs/reproducing.md: the
    spider's mismatch elsewhere is the step's, not the planner's)."""
    import dataclasses

    from sooc_ros.core import Solver, monte_carlo
    from sooc_ros.models import spider

    task = spider.SpiderTask(g=0.05, N=50)
    pb = dataclasses.replace(spider.problem(task, "left"), m0=[-0.5, 0.0], P0=1e-4 * np.eye(2))
    plan = Solver(pb).solve()
    assert plan.success, plan.status
    mc = monte_carlo(pb.system, plan, samples=4000, seed=5)
    assert mc.paths[:, :, 0].max() < 0.0  # never on the bridge's side
    P, S = plan.cov[-1], 4000
    assert np.all(np.abs(mc.mean[-1] - plan.mean[-1]) < 3 * np.sqrt(np.diag(P) / S))
    se = np.sqrt((np.outer(np.diag(P), np.diag(P)) + P ** 2) / (S - 1))
    assert np.all(np.abs(mc.cov[-1] - P) < 3 * se), (mc.cov[-1], P)
