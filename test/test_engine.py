"""Engine tests against closed forms (LQG gain, linear-SDE moments) and Monte Carlo."""
import casadi as ca
import numpy as np
import pytest
from scipy_free import expm, van_loan

from sooc_ros.core import Plan, Problem, Solver, StochasticSystem, monte_carlo, solve
from sooc_ros.models import stiffness1d


def _lqg_error(q, qf, g, T, N, transcription="multiple_shooting"):
    task = stiffness1d.StiffnessTask(cost="cost24", q=q, q_f=qf, g=g, T=T, N=N, m0=1.0, P0=0.1)
    plan = solve(stiffness1d.problem(task), transcription=transcription)
    assert plan.success, plan.status
    tm = plan.t[:-1] + 0.5 * plan.t[1]
    return float(np.max(np.abs(plan.u[:, 0] - stiffness1d.lqg_gain(tm, q, qf, T))))


def test_readme_snippet_runs():
    g = 0.5
    system = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u * x,
                              dispersion=lambda x, u, t: ca.DM([[g]]))
    problem = Problem(system, T=2.0, N=200, m0=[1.0], P0=[[0.1]],
                      running_cost=lambda m, P, u, t: (m[0]**2 + P[0, 0]) * (u[0]**2 + 4.0),
                      terminal_cost=lambda m, P: 1.0 * (m[0]**2 + P[0, 0]),
                      propagation="taylor1")
    plan = solve(problem)
    assert plan.success
    assert plan.t.shape == (201,) and plan.u.shape == (200, 1)
    assert plan.mean.shape == (201, 1) and plan.cov.shape == (201, 1, 1)
    mc = monte_carlo(system, plan, samples=2000, dt=1e-3, seed=1)
    assert mc.mean.shape == (201, 1) and mc.cov.shape == (201, 1, 1)


@pytest.mark.parametrize("q,qf,g,T", [(4.0, 1.0, 0.5, 2.0), (1.0, 0.5, 1.0, 3.0), (9.0, 0.0, 0.2, 1.0)])
def test_sooc_optimum_of_cost24_is_lqg_gain(q, qf, g, T):
    coarse = _lqg_error(q, qf, g, T, 40)
    fine = _lqg_error(q, qf, g, T, 160)
    assert fine < 2e-3 * np.sqrt(q)
    assert fine < coarse / 3  # first-order-or-better convergence in N


def test_collocation_matches_lqg_gain():
    assert _lqg_error(4.0, 1.0, 0.5, 2.0, 100, transcription="collocation") < 2e-3


def test_cost24_optimum_does_not_depend_on_g():
    # exact in continuous time; with piecewise-constant u the g-dependence is a discretisation
    # effect that must vanish as N grows
    def diff(N):
        us = [solve(stiffness1d.problem(stiffness1d.StiffnessTask(cost="cost24", g=g, N=N))).u[:, 0]
              for g in (0.1, 1.0)]
        return float(np.max(np.abs(us[0] - us[1])))

    d40, d160 = diff(40), diff(160)
    assert d160 < 1e-4 and d160 < d40 / 3


def _linear_system():
    A = np.array([[0.0, 1.0], [-4.0, -0.8]])
    B = np.array([[0.0], [1.0]])
    H = np.array([[0.05, 0.0], [0.1, 0.3]])
    sys_ = StochasticSystem(n=2, m=1, k=2, drift=lambda x, u, t: ca.DM(A) @ x + ca.DM(B) @ u,
                            dispersion=lambda x, u, t: ca.DM(H))
    return sys_, A, B, H


def test_linear_propagation_equals_closed_form_and_monte_carlo():
    system, A, B, H = _linear_system()
    m0, P0 = np.array([1.0, 0.0]), np.diag([0.02, 0.01])
    pb = Problem(system, T=2.0, N=40, m0=m0, P0=P0, propagation="linear",
                 running_cost=lambda m, P, u, t: u[0] ** 2 + ca.sumsqr(m),
                 terminal_mean=[0.0, np.nan], u_min=-3, u_max=3)
    plan = Solver(pb, substeps=4).solve()
    assert plan.success
    h = pb.dt
    Ad = expm(A * h)
    Bd = van_loan_input(A, B, h)
    Qd = van_loan(A, H @ H.T, h)
    m, P = m0.copy(), P0.copy()
    for k in range(pb.N):
        m = Ad @ m + Bd @ plan.u[k]
        P = Ad @ P @ Ad.T + Qd
        np.testing.assert_allclose(plan.mean[k + 1], m, atol=1e-6)
        np.testing.assert_allclose(plan.cov[k + 1], P, atol=1e-7)
    assert np.allclose(plan.cov, np.swapaxes(plan.cov, 1, 2))  # symmetric by construction
    S = 4000
    mc = monte_carlo(system, plan, samples=S, dt=1e-3, seed=3)
    sd = np.sqrt(np.einsum("tii->ti", plan.cov))
    assert np.all(np.abs(mc.mean - plan.mean) <= 5 * sd / np.sqrt(S) + 1e-3)
    # relative covariance error of a sample covariance is ~ sqrt(2/S) per entry: allow 5x
    assert mc.final_cov_rel_error < 5 * np.sqrt(2 / S)


def van_loan_input(A, B, h):
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    return expm(M * h)[:n, n:]


def test_linear_refuses_nonlinear_system():
    # u x is linear in the sense of eq. 4 (A(u) x); x^2 is not
    sysn = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u * x - x ** 2,
                            dispersion=lambda x, u, t: ca.DM([[0.1]]))
    with pytest.raises(ValueError, match="linear"):
        Solver(Problem(sysn, T=1, N=5, m0=[1], P0=[[0]], propagation="linear",
                       running_cost=lambda m, P, u, t: u[0] ** 2))


def test_taylor2_beats_taylor1_against_monte_carlo():
    # dx = (u - x - x^2/2) dt + g dW: quadratic drift, so the eq. 49 mean correction -P/2 matters
    # (and Gaussian closure is exact for a quadratic drift: taylor2 should track Monte Carlo).
    g = 0.3
    system = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u - x - 0.5 * x ** 2,
                              dispersion=lambda x, u, t: ca.DM([[g]]))
    kw = dict(T=1.5, N=30, m0=[0.3], P0=[[0.3]], u_min=0.5, u_max=0.5,
              running_cost=lambda m, P, u, t: u[0] ** 2)
    p1 = solve(Problem(system, propagation="taylor1", **kw))
    p2 = solve(Problem(system, propagation="taylor2", **kw))
    assert p1.success and p2.success
    assert np.max(np.abs(p1.mean - p2.mean)) > 0.02
    mc = monte_carlo(system, p1, samples=8000, dt=1e-3, seed=7)
    err1 = np.max(np.abs(mc.mean - p1.mean))
    err2 = np.max(np.abs(mc.mean - p2.mean))
    assert err2 < err1 / 2, (err1, err2)


def test_plan_save_load_roundtrip(tmp_path):
    plan = solve(stiffness1d.problem(stiffness1d.StiffnessTask(N=20)))
    path = plan.save(tmp_path / "plan.npz")
    back = Plan.load(path)
    np.testing.assert_array_equal(back.u, plan.u)
    np.testing.assert_array_equal(back.cov, plan.cov)
    assert back.cost_terms == plan.cost_terms and back.status == plan.status


def test_resolve_new_initial_condition_and_warm_start():
    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=60))
    solver = Solver(pb)
    cold = solver.solve()
    moved = solver.solve(m0=[1.2], P0=[[0.05]], warm_start=cold)
    fresh = Solver(stiffness1d.problem(stiffness1d.StiffnessTask(N=60, m0=1.2, P0=0.05))).solve()
    assert moved.success and moved.mean[0, 0] == pytest.approx(1.2)
    np.testing.assert_allclose(moved.u, fresh.u, atol=1e-6)
    assert moved.iterations <= cold.iterations


BAD = [
    (dict(m0=[1.0, 2.0]), "m0"),
    (dict(m0=[np.nan]), "m0"),
    (dict(P0=[[0.1, 0.0]]), "P0"),
    (dict(P0=[[-0.1]]), "P0 is not positive semi-definite"),
    (dict(P0=[[np.inf]]), "P0"),
    (dict(T=-1.0), "T"),
    (dict(T=np.nan), "T"),
    (dict(N=0), "N"),
    (dict(propagation="magic"), "propagation"),
    (dict(u_min=1.0, u_max=0.0), "u_min"),
    (dict(u_min=[0.0, 1.0]), "u_min"),
    (dict(terminal_mean=[0.0, 1.0]), "terminal_mean"),
]


@pytest.mark.parametrize("kw,field", BAD)
def test_bad_problem_definitions_name_the_field(kw, field):
    system = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u * x,
                              dispersion=lambda x, u, t: ca.DM([[0.1]]))
    args = dict(T=1.0, N=10, m0=[1.0], P0=[[0.1]], running_cost=lambda m, P, u, t: u[0] ** 2)
    args.update(kw)
    with pytest.raises(ValueError, match=field):
        Problem(system, **args)


def test_non_symmetric_P0_is_named():
    system = StochasticSystem(n=2, m=1, k=1, drift=lambda x, u, t: ca.vertcat(x[1], u),
                              dispersion=lambda x, u, t: ca.DM([[0], [1]]))
    with pytest.raises(ValueError, match="P0 is not symmetric"):
        Problem(system, T=1, N=5, m0=[0, 0], P0=[[1, 0.5], [0, 1]])


def test_wrong_drift_shape_is_named():
    with pytest.raises(ValueError, match="drift"):
        StochasticSystem(n=2, m=1, k=1, drift=lambda x, u, t: x[0],
                         dispersion=lambda x, u, t: ca.DM.zeros(2, 1))


def test_callables_get_the_parameter_dict_only_when_they_ask():
    """The closure idiom `lambda m, P, u, t, q=q: ...` is called without the dict (before: it was
    handed the dict as q and failed); a parameter named p, or one more required positional
    argument, gets it."""
    from sooc_ros.core.problem import call_with_params, takes_params

    q = 3.0
    assert not takes_params(lambda m, P, u, t, q=q: m * q, 4)
    assert not takes_params(lambda m, P, u, t, *rest: m, 4)
    assert takes_params(lambda m, P, u, t, p: m, 4)
    assert takes_params(lambda m, P, u, t, p=None: m, 4)
    assert takes_params(lambda m, P, u, t, params: m, 4)
    assert call_with_params(lambda a, b, q=q: a * b * q, (2.0, 5.0), {"x": 1}) == 30.0
    assert call_with_params(lambda a, b, p: a + p["x"], (2.0, 5.0), {"x": 1}) == 3.0
    import casadi as ca

    from sooc_ros.core import Problem, StochasticSystem, solve

    system = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u * x,
                              dispersion=lambda x, u, t: ca.DM([[0.5]]))
    kw = dict(T=1.0, N=20, m0=[1.0], P0=[[0.1]], terminal_cost=lambda m, P: m[0] ** 2 + P[0, 0])
    closure = solve(Problem(system, running_cost=lambda m, P, u, t, w=4.0: (m[0] ** 2 + P[0, 0]) * (u[0] ** 2 + w), **kw))
    plain = solve(Problem(system, running_cost=lambda m, P, u, t: (m[0] ** 2 + P[0, 0]) * (u[0] ** 2 + 4.0), **kw))
    assert closure.success and abs(closure.cost - plain.cost) < 1e-10


def test_ipopt_reports_every_iteration_and_stops_at_the_one_after_a_cancel():
    """Ipopt's iterations reach progress() through its iteration callback: one call per iteration
    (0 .. iter_count), the last one's objective the plan's cost and its primal infeasibility
    within Ipopt's tolerance; cancelled() true stops Ipopt at the next iteration with
    errors.Cancelled, and the instance then solves as before."""
    from sooc_ros.core.errors import Cancelled
    from sooc_ros.models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"N": 20})
    s = Solver(spec.problem, methods=("ipopt",), codegen=False)
    seen = []
    plan = s.solve(progress=lambda *a: seen.append(a))
    assert plan.success and plan.meta["method"] == "ipopt"
    assert [a[1] for a in seen] == list(range(plan.iterations + 1)) and {a[0] for a in seen} == {"ipopt"}
    method, it, primal, dual, objective = seen[-1]
    assert objective == pytest.approx(plan.cost, rel=1e-9) and primal <= 1e-6 and np.isnan(dual)
    assert seen[0][2] > 1e-3  # the default guess is not feasible: the first iterate's violation shows
    asked = []

    def cancelled():
        asked.append(1)
        return len(asked) > 3

    with pytest.raises(Cancelled, match="ipopt iteration 2"):
        s.solve(cancelled=cancelled)
    assert len(asked) == 4  # asked before the method, then at iterations 0, 1 and 2 (True: stopped there)
    again = s.solve()
    assert again.success and again.cost == pytest.approx(plan.cost, rel=1e-12)


def _softened_pair(weight, **kw):
    """A linear problem with a terminal equality on the mean (x0(T) = 0.2) and one on mean and
    covariance (x1(T) + P11(T) = 0.01, a TerminalConstraint), and the same softened with weight."""
    from sooc_ros.core import TerminalConstraint, soften_terminal

    system, *_ = _linear_system()
    args = dict(T=1.0, N=20, m0=[1.0, 0.0], P0=np.diag([0.02, 0.01]), propagation="linear",
                running_cost=lambda m, P, u, t: u[0] ** 2 + ca.sumsqr(m),
                terminal_mean=[0.2, np.nan], u_min=-3, u_max=3,
                terminal_constraints=[TerminalConstraint(lambda m, P: m[1] + P[1, 1], [0.01], [0.01], "x1"),
                                      TerminalConstraint(lambda m, P: m[1], [-5.0], [5.0], "v_box")])
    args.update(kw)
    hard = Problem(system, **args)
    return hard, soften_terminal(hard, weight)


def test_a_softened_terminal_constraint_tends_to_the_hard_one_with_its_multipliers():
    """soften_terminal: the equalities become weight * (sum of squared residuals) and leave g;
    the inequality (v_box) stays. The penalty's stationarity says 2 w r(w) = lambda(w), so as w
    grows the residual times 2w tends to the hard problem's multiplier (KKT of the hard plan, an
    independent quantity) with an error O(1/w), and the controls tend to the hard plan's."""
    from sooc_ros.core.problem import PENALTY

    hard, _ = _softened_pair(1.0)
    s_hard = Solver(hard)
    ph = s_hard.solve()
    assert ph.success
    nz, N = 5, hard.N
    lam = ph.lam_g[nz + nz * N:nz + nz * N + 2]  # terminal_mean x0, then x1 (g order)
    assert np.all(np.abs(lam) > 1e-3)
    errs = []
    for w in (1e3, 1e5):
        _, soft = _softened_pair(w)
        assert soft.terminal_mean is None and [c.name for c in soft.terminal_constraints] == ["v_box"]
        assert PENALTY in soft.cost_terms("terminal") and float(soft.parameters[PENALTY][0]) == w
        ps = Solver(soft).solve()
        assert ps.success
        r = np.array([ps.mean[-1, 0] - 0.2, ps.mean[-1, 1] + ps.cov[-1, 1, 1] - 0.01])
        errs.append(np.max(np.abs(2 * w * r - lam)) / np.max(np.abs(lam)))
        assert ps.cost_terms[PENALTY] == pytest.approx(w * np.sum(r ** 2), rel=1e-6)
        if w == 1e5:
            np.testing.assert_allclose(ps.u, ph.u, atol=1e-3 * np.max(np.abs(ph.u)))
    assert errs[1] < 0.05 and errs[1] < errs[0] / 20  # O(1/w): 100x the weight, ~100x closer


def test_softening_makes_an_unreachable_target_a_plan_at_the_bounds():
    """Two intervals of |u| <= 0.1 cannot bring x1 from 1 to -5: the hard NLP fails, the softened
    one plans the nearest end, the control at its bound throughout (the penalty's gradient
    pushes it one way only)."""
    from sooc_ros.core import SolveError

    hard, soft = _softened_pair(1e6, N=2, T=0.1, u_min=-0.1, u_max=0.1, terminal_mean=[-5.0, np.nan],
                                terminal_constraints=[])
    try:
        ph = Solver(hard, methods=("ipopt",)).solve()
        assert not ph.success
    except SolveError:
        pass
    ps = Solver(soft).solve()
    assert ps.success
    np.testing.assert_allclose(ps.u, -0.1, atol=1e-6)


def test_softening_checks_its_weight_and_is_done_once():
    from sooc_ros.core import soften_terminal

    hard, soft = _softened_pair(10.0)
    for bad in (0.0, -1.0, np.inf, np.nan):
        with pytest.raises(ValueError, match="terminal penalty weight"):
            soften_terminal(hard, bad)
    with pytest.raises(ValueError, match="softened once"):
        soften_terminal(soft, 1.0)
