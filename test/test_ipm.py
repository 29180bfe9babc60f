"""The Riccati interior-point method (core.ipm) against Ipopt and the KKT conditions of an
independently built (CasADi AD) NLP."""
import dataclasses

import casadi as ca
import numpy as np
import pytest

from sooc_ros.core import Solver
from sooc_ros.models import stiffness1d
from sooc_ros.models.tasks import load_task

UNSCALED = {"nlp_scaling_method": "none"}


@pytest.fixture(scope="module")
def arm():
    spec = load_task("arm_reaching.yaml", {"N": 24, "q_var": 1e4})
    assert spec.solver["ipopt"]["nlp_scaling_method"] == "none"  # which lets the IPM stand in
    solver = Solver(spec.problem, **spec.solver)
    return spec, solver, solver.solve()


def _kkt_interior(spec, plan):
    """(max |c|, max |grad L|, max complementarity |lam_i| * distance to its bound, wrong-sign
    multiplier mass, min distance to a bound) from CasADi's own AD of the same NLP."""
    ref = Solver(spec.problem, structured=False, newton=False, ipm=False)
    p = ref.parameter_vector()
    g, J = ref.nlp_solver.get_function("nlp_jac_g")(plan.w, p)
    _, grad = ref.nlp_solver.get_function("nlp_grad_f")(plan.w, p)
    g = np.asarray(g).ravel()
    dual = np.asarray(grad + ca.mtimes(J.T, plan.lam_g)).ravel() + plan.lam_x
    primal = np.max(np.abs(g - ref.lbg))
    nZ = ref._nZ
    u, lu = plan.w[nZ:], plan.lam_x[nZ:]
    lb, ub = ref.lbw[nZ:], ref.ubw[nZ:]
    comp = np.max(np.where(lu < 0, -lu * (u - lb), lu * (ub - u)))
    # a lower-bound multiplier (< 0) far from the lower bound, or an upper one far from the upper
    wrong = np.max(np.r_[np.where((lu < 0) & (u - lb > 0.5), -lu, 0), np.where((lu > 0) & (ub - u > 0.5), lu, 0)])
    return primal, np.max(np.abs(dual)), comp, wrong, min(np.min(u - lb), np.min(ub - u))


def test_ipm_cold_plan_is_a_kkt_point_and_matches_ipopt(arm):
    spec, solver, plan = arm
    assert solver.ipm is not None
    assert plan.success and plan.status == "IPM_Converged" and plan.meta["method"] == "riccati_ipm"
    primal, dual, comp, wrong, dist = _kkt_interior(spec, plan)
    assert primal < 1e-9 and dual < 1e-7       # tol = 1e-8 on the unscaled problem
    assert comp < 1e-7 and wrong < 1e-8        # complementarity (mu -> 1e-9) and multiplier signs
    assert dist >= 0.0                         # an interior point: bounds hold
    ipopt = Solver(spec.problem, **spec.solver, ipm=False).solve()
    assert ipopt.status == "Solve_Succeeded" and ipopt.meta["method"] == "ipopt"
    # the same algorithm (Ipopt's monotone barrier and filter): the same optimum, similar work
    assert abs(plan.cost - ipopt.cost) < 1e-7 * ipopt.cost
    assert np.max(np.abs(plan.u - ipopt.u)) < 1e-4
    assert plan.iterations <= ipopt.iterations + 5


def test_a_replan_from_an_ipm_plan_is_newtons(arm):
    spec, solver, plan = arm
    m0 = plan.mean[0] + np.deg2rad([2.0, -2.0, 0, 0])
    w = solver.solve(m0=m0, warm_start=plan)
    assert w.success and w.status == "Newton_Converged" and w.meta["method"] == "newton"


def test_ipm_without_bounds_matches_ipopt():
    """stiffness1d: no control bounds (no barrier at all), a pure equality-constrained NLP."""
    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=40, m0=1.0, P0=0.05))
    plan = Solver(pb, ipopt=UNSCALED).solve()
    ref = Solver(pb, ipopt=UNSCALED, ipm=False).solve()
    assert plan.status == "IPM_Converged" and ref.status == "Solve_Succeeded"
    assert abs(plan.cost - ref.cost) < 1e-9 and np.max(np.abs(plan.u - ref.u)) < 1e-6


def test_ipm_compiled_and_interpreted_take_the_same_steps(tmp_path, monkeypatch):
    """The compiled kernels run through raw C calls on numpy buffers (core.fastcall), the
    interpreted ones through CasADi: same iterates."""
    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path))
    spec = load_task("arm_reaching.yaml", {"N": 12, "q_var": 1e4})
    a = Solver(spec.problem, **spec.solver, codegen=True).solve()
    b = Solver(spec.problem, **spec.solver, codegen=False).solve()
    assert a.status == b.status == "IPM_Converged" and a.iterations == b.iterations
    assert np.max(np.abs(a.u - b.u)) < 1e-9 and abs(a.cost - b.cost) < 1e-12 * b.cost


def test_ipm_that_cannot_finish_gives_way_to_ipopt():
    spec = load_task("arm_reaching.yaml", {"N": 12, "q_var": 1e4})
    s = Solver(spec.problem, ipopt={**UNSCALED, "max_iter": 5})
    plan = s.solve()
    # the IPM stops at its iteration limit without an answer; Ipopt then reports its own status
    assert s.ipm is not None and plan.meta["method"] == "ipopt"
    assert not plan.success and plan.status == "Maximum_Iterations_Exceeded"


def test_ipm_time_limit_is_a_timeout():
    spec = load_task("arm_reaching.yaml", {"N": 12, "q_var": 1e4})
    plan = Solver(spec.problem, **spec.solver, max_solve_time=1e-4).solve()
    assert plan.meta["method"] == "riccati_ipm"
    assert not plan.success and plan.status == "Maximum_WallTime_Exceeded"


@pytest.mark.parametrize("N,q_var", [(12, 1e2), (24, 1e4), (40, 1e4)])
def test_ipm_takes_ipopts_iterations_to_the_same_optimum(N, q_var):
    """The same algorithm as Ipopt (only the linear algebra differs): the same number of
    iterations give or take one, the same optimum (measured on N = 12..80, q_var = 1e2, 1e4)."""
    spec = load_task("arm_reaching.yaml", {"N": N, "q_var": q_var})
    plan = Solver(spec.problem, **spec.solver).solve()
    ref = Solver(spec.problem, **spec.solver, ipm=False).solve()
    assert plan.status == "IPM_Converged" and ref.status == "Solve_Succeeded"
    assert abs(plan.iterations - ref.iterations) <= 1
    assert abs(plan.cost - ref.cost) < 1e-7 * ref.cost


@pytest.mark.parametrize("config,overrides,max_gradient", [
    ("arm_reaching.yaml", {"N": 24, "q_var": 1e4}, 100.0),  # the objective scaled (df 0.01)
    ("arm_reaching.yaml", {"N": 24, "q_var": 1e4}, 2.0),    # and 87 constraint rows
    ("planar2.yaml", {"N": 30}, 0.5),                       # every row (the urdf model)
])
def test_ipm_follows_ipopts_gradient_based_scaling(config, overrides, max_gradient):
    """Under Ipopt's default scaling (the objective, and the constraints whose gradient exceeds
    nlp_scaling_max_gradient, scaled at the starting point) the IPM is in the default method
    list and takes Ipopt's iterations to Ipopt's point (measured: equal counts at 100, 5, 2;
    Ipopt 38 against 36 at 0.5 on the arm, where both stop at a tolerance of the scaled problem)."""
    spec = load_task(config, overrides)
    ipopt = {**spec.solver.get("ipopt", {}), "nlp_scaling_method": "gradient-based",
             "nlp_scaling_max_gradient": max_gradient}
    solver = Solver(spec.problem, **{**spec.solver, "ipopt": ipopt})
    assert [m.name for m in solver.methods][:2] == ["newton", "riccati_ipm"]
    plan = solver.solve()
    ref = Solver(spec.problem, **{**spec.solver, "ipopt": ipopt}, methods=["ipopt"],
                 kernels=solver.kernels).solve()
    assert plan.status == "IPM_Converged" and ref.status == "Solve_Succeeded"
    ipm = solver.ipm
    assert ipm.df < 1.0 and (max_gradient == 100.0) == bool(np.all(ipm.buf["dcs"] == 1.0))
    assert abs(plan.iterations - ref.iterations) <= 1
    # both stop at the scaled problem's tolerance (tol / df on the unscaled dual), one iteration
    # apart at most: the controls then differ by up to 5.5e-4 (measured), the cost by 4e-7
    assert abs(plan.cost - ref.cost) < 1e-6 * ref.cost and np.max(np.abs(plan.u - ref.u)) < 2e-3
    # the multipliers are the unscaled problem's (Ipopt's), and its KKT conditions hold to the
    # scaled tolerance over df
    assert np.max(np.abs(plan.lam_g - ref.lam_g)) < 1e-4 * max(1.0, np.max(np.abs(ref.lam_g)))
    _, dual, *_ = _kkt_interior(spec, plan) if config == "arm_reaching.yaml" else (0, 0)
    assert dual < 1e-8 / ipm.df * 10


def test_concurrent_solves_are_serialised(arm):
    """The IPM and Newton keep their vectors in fixed buffers; two threads must not interleave."""
    import threading

    spec, solver, plan = arm
    out = [None, None]

    def run(i):
        out[i] = solver.solve(m0=plan.mean[0] + np.deg2rad([1.0 + i, 0, 0, 0]))

    ts = [threading.Thread(target=run, args=(i,)) for i in range(2)]
    [t.start() for t in ts]
    [t.join() for t in ts]
    for i in range(2):
        ref = solver.solve(m0=plan.mean[0] + np.deg2rad([1.0 + i, 0, 0, 0]))
        assert out[i].success and np.array_equal(out[i].u, ref.u)


def test_warm_ipm_reaches_the_cold_optimum_in_fewer_iterations(arm):
    """riccati_ipm_warm (Newton's fallback): from a plan for another initial state, the optimum the
    cold IPM finds from the default guess, a KKT point, in fewer iterations."""
    spec, _, plan = arm
    warm_only = Solver(spec.problem, **spec.solver, methods=["riccati_ipm_warm"])
    cold = Solver(spec.problem, **spec.solver, methods=["riccati_ipm"], kernels=warm_only.kernels)
    m0 = plan.mean[0] + np.deg2rad([5.0, -5.0, 20.0, -20.0])  # beyond Newton's comfort
    w, c = warm_only.solve(m0=m0, warm_start=plan), cold.solve(m0=m0)
    assert w.meta["method"] == "riccati_ipm_warm" and w.status == "IPM_Converged"
    assert abs(w.cost - c.cost) < 1e-7 * c.cost and np.max(np.abs(w.u - c.u)) < 1e-4
    assert w.iterations < c.iterations
    with pytest.raises(ValueError, match="no method of \\['riccati_ipm_warm'\\] takes a cold start"):
        warm_only.solve()


def test_a_solve_deadline_returns_an_iterate_inside_the_bounds_or_gives_up(arm):
    """time_limit: the interior-point iterate at the deadline is returned only once it is close
    to feasible; Ipopt, which cannot be stopped at it, does not run."""
    from sooc_ros.core.methods import DEADLINE_PRIMAL

    spec, solver, _ = arm
    cold = Solver(spec.problem, **spec.solver, methods=["riccati_ipm"], kernels=solver.kernels)
    full = cold.solve()
    for limit in (1e-3, 3e-3, 1e-2):
        try:
            p = cold.solve(time_limit=limit)
        except RuntimeError as exc:
            assert "not yet feasible" in str(exc)
            continue
        if p.success:
            assert p.iterations == full.iterations
            continue
        assert p.meta["deadline_iterate"] and p.meta["ipm"]["primal_inf"] <= DEADLINE_PRIMAL
        assert 0 < p.iterations < full.iterations and p.solve_time < limit + 0.005
        assert np.all(p.u >= 0.0) and np.all(p.u <= 1.0)
    ipopt = Solver(spec.problem, **spec.solver, methods=["ipopt"], kernels=solver.kernels)
    with pytest.raises(RuntimeError, match="Ipopt cannot be stopped at the solve's deadline"):
        ipopt.solve(time_limit=1.0)
    with pytest.raises(ValueError, match="time_limit"):
        cold.solve(time_limit=-1.0)


@pytest.fixture(scope="module")
def planar2():
    """The urdf model's planar two-link arm and its own IPM and Ipopt, on one set of kernels."""
    spec = load_task("planar2.yaml")
    ours = Solver(spec.problem, **spec.solver, codegen=True, methods=["riccati_ipm"])
    ipopt = Solver(spec.problem, **spec.solver, methods=["ipopt"], kernels=ours.kernels)
    return spec, ours, ipopt


# the planar arm's hand at these joint angles as its target: the filter line search finds no
# acceptable step on the way (found among 20 random targets, 6 of which did so)
RESTORED = [(-0.6180529521276106, 0.23305527105705814), (1.0148085531751387, 0.26717115061092866)]


@pytest.mark.parametrize("q", RESTORED)
def test_ipm_restores_feasibility_where_its_line_search_fails_and_reaches_ipopts_optimum(planar2, q):
    """Without a feasibility restoration the IPM gave up on these (and Ipopt ran from scratch);
    with it, it converges by itself to Ipopt's optimum, every restoration step reducing the
    constraint violation."""
    spec, ours, ipopt = planar2
    ipm = ours.ipm
    ipm.trace = []
    try:
        plan = ours.solve(params={"target": spec.context.hand(np.array(q))})
    finally:
        trace, ipm.trace = ipm.trace, None
    assert plan.meta["method"] == "riccati_ipm" and plan.status == "IPM_Converged"
    assert plan.meta["ipm"]["restorations"] >= 1
    resto = [t for t in trace if t[9] == "restoration"]
    assert resto and all(0 < t[5] <= 1 for t in resto)
    ref = ipopt.solve(params={"target": spec.context.hand(np.array(q))})
    assert ref.status == "Solve_Succeeded"
    assert abs(plan.cost - ref.cost) <= 1e-7 * abs(ref.cost), (plan.cost, ref.cost)
    np.testing.assert_allclose(plan.u, ref.u, atol=1e-4)


def test_the_filter_bounds_the_constraint_violation_where_the_objective_is_unbounded(planar2):
    """theta_max_fact = 10 (Ipopt's is 1e4), the default of both the IPM and Ipopt: off the
    feasible set an indefinite covariance makes the variance cost as negative as it likes, and
    with 1e4 the IPM traded violation for it on this target (violation 1.8e3 at its iteration
    limit, 3 of 60 random targets so); bounded, it converges to Ipopt's optimum."""
    from sooc_ros.core.transcription import DEFAULT_IPOPT

    assert DEFAULT_IPOPT["theta_max_fact"] == 10.0
    spec, ours, ipopt = planar2
    target = spec.context.hand(np.array([0.3872499829308457, 2.0701448475755364]))
    plan, ref = ours.solve(params={"target": target}), ipopt.solve(params={"target": target})
    assert plan.meta["method"] == "riccati_ipm" and plan.success and ref.success
    assert abs(plan.cost - ref.cost) <= 1e-7 * abs(ref.cost), (plan.cost, ref.cost)


def test_ipm_gives_up_at_once_with_the_reason_on_an_unreachable_target(planar2):
    """A target 0.9 m from the shoulder of an arm 0.6 m long: the restoration stalls at a point
    of least infeasibility and the IPM says so (Ipopt takes hundreds of iterations to declare
    the problem infeasible)."""
    spec, ours, _ = planar2
    with pytest.raises(RuntimeError) as err:
        ours.solve(params={"target": np.array([0.9, 0.0, 0.0])})
    msg = str(err.value)
    assert "feasibility restoration stalled" in msg and "locally least infeasibility" in msg, msg


def _bounded_plans(pb, solver_options, lb, ub):
    """The Riccati IPM's plan (no Ipopt) and Ipopt's of pb with the mean bounded by lb, ub. Ipopt
    with bound_relax_factor 0: by default it relaxes every bound by 1e-8, which moves the chain's
    optimum by 5e-7 of its cost (the IPM keeps bounds unrelaxed)."""
    bounded = dataclasses.replace(pb, mean_lb=lb, mean_ub=ub)
    ours = Solver(bounded, **solver_options, methods=["riccati_ipm"])
    exact = {**solver_options, "ipopt": {**solver_options.get("ipopt", {}), "bound_relax_factor": 0.0}}
    ipopt = Solver(bounded, **exact, methods=["ipopt"], kernels=ours.kernels)
    return bounded, ours, ours.solve(), ipopt.solve()


def _same_bounded_optimum(plan, ref, lb, ub, active):
    assert plan.meta["method"] == "riccati_ipm" and plan.status == "IPM_Converged"
    assert ref.status == "Solve_Succeeded"
    assert abs(plan.cost - ref.cost) <= 1e-9 * abs(ref.cost), (plan.cost, ref.cost)
    np.testing.assert_allclose(plan.u, ref.u, atol=1e-6)
    np.testing.assert_allclose(plan.mean, ref.mean, atol=1e-6)
    m = plan.mean[1:]  # m(t_1) .. m(t_N): the bounded nodes
    assert np.all(m >= np.asarray(lb) - 1e-9) and np.all(m <= np.asarray(ub) + 1e-9)
    for i, side in active:  # the bound binds: the unbounded plan crossed it
        reach = m[:, i].max() if side == "ub" else m[:, i].min()
        assert abs(reach - (ub if side == "ub" else lb)[i]) < 1e-6, (i, side, reach)


def test_ipm_keeps_bounds_on_the_mean_states_and_reaches_ipopts_optimum(planar2):
    """Joint limits on the planar arm's shoulder (above) and elbow (both sides), inside the range
    its unbounded plan sweeps (shoulder to 0.98 rad, elbow 0.51 to 1.46 rad; with the elbow's
    limits alone the shoulder reaches 0.925): the Riccati IPM keeps them by its barrier, without
    Ipopt, and ends at Ipopt's optimum on the bounds."""
    spec, ours, _ = planar2
    free = ours.solve()
    inf = np.inf
    lb, ub = np.array([-inf, 0.7, -inf, -inf]), np.array([0.915, 1.3, inf, inf])
    assert free.mean[:, 0].max() > ub[0] + 0.05 and free.mean[:, 1].max() > ub[1] + 0.1 \
        and free.mean[:, 1].min() < lb[1] - 0.1
    bounded, solver, plan, ref = _bounded_plans(spec.problem, {**spec.solver, "codegen": True}, lb, ub)
    _same_bounded_optimum(plan, ref, lb, ub, [(0, "ub"), (1, "ub"), (1, "lb")])
    assert plan.cost > free.cost
    # Newton's steps keep the control bounds only: from this plan (its state bounds active) its
    # re-plan crosses them and the warm IPM re-plans; with bounds the plan never reaches,
    # Newton's re-plan stands (a KKT point of the bounded problem, every state bound inactive)
    replan = Solver(bounded, **spec.solver, kernels=solver.kernels)
    m0 = plan.mean[0] + np.array([0.02, -0.02, 0, 0])
    warm = replan.solve(m0=m0, warm_start=plan)
    assert warm.success and warm.meta["method"] == "riccati_ipm_warm", warm.meta
    assert any(g.startswith("newton: the plan it starts from holds the mean state") for g in warm.meta["gave_up"])
    assert np.all(warm.mean[1:] >= lb - 1e-9) and np.all(warm.mean[1:] <= ub + 1e-9)
    cold = Solver(bounded, **spec.solver, kernels=solver.kernels, methods=["riccati_ipm"]).solve(m0=m0)
    assert abs(warm.cost - cold.cost) <= 1e-7 * cold.cost
    wide = dataclasses.replace(spec.problem, mean_lb=[-3.0, 0.05, -inf, -inf], mean_ub=[3.0, 3.0, inf, inf])
    wide_solver = Solver(wide, **spec.solver, kernels=solver.kernels)
    near = wide_solver.solve()
    assert near.meta["method"] == "riccati_ipm" and abs(near.cost - free.cost) <= 1e-6 * free.cost
    again = wide_solver.solve(m0=near.mean[0] + np.array([0.01, -0.01, 0, 0]), warm_start=near)
    assert again.meta["method"] == "newton" and "gave_up" not in again.meta, again.meta
    # a bound just below the plan's lowest elbow angle: Newton's re-plan from a lower start
    # crosses it, and the warm IPM's keeps it
    low = free.mean[1:, 1].min() - 5e-4
    edge = dataclasses.replace(spec.problem, mean_lb=[-inf, low, -inf, -inf], mean_ub=[inf] * 4)
    edge_solver = Solver(edge, **spec.solver, kernels=solver.kernels)
    start = edge_solver.solve()
    assert start.meta["method"] == "riccati_ipm" and abs(start.cost - free.cost) <= 1e-6 * free.cost
    down = edge_solver.solve(m0=start.mean[0] + np.array([0.0, -0.05, 0, 0]), warm_start=start)
    assert any(g.startswith("newton: the re-plan crosses the bound on the mean state elbow")
               for g in down.meta.get("gave_up", [])), down.meta
    assert down.success and down.mean[1:, 1].min() >= low - 1e-9


def test_ipm_keeps_a_bound_on_a_state_the_lagrangian_is_not_curved_in():
    """The chain of masses (linear dynamics): its Hessian has no curvature in the positions, yet
    the barrier of a bound on the first mass's position needs a place on the diagonal (every
    stage Hessian holds the mean's diagonal, zero here). The bound cuts the first mass's overshoot
    by half; the IPM keeps it and ends at Ipopt's optimum."""
    from sooc_ros.models import chain

    pb = chain.problem(chain.ChainTask(k=2, N=30))
    options = {"ipopt": UNSCALED, "codegen": True}
    free = Solver(pb, **options).solve()
    top = free.mean[:, 0].max()
    ub = np.full(pb.system.n, np.inf)
    ub[0] = 0.5 * top
    lb = np.full(pb.system.n, -np.inf)
    _, _, plan, ref = _bounded_plans(pb, options, lb, ub)
    _same_bounded_optimum(plan, ref, lb, ub, [(0, "ub")])


@pytest.mark.parametrize("fields,message", [
    ({"mean_lb": [np.nan]}, "mean_lb contains NaN"),
    ({"mean_ub": [1.0, 2.0]}, r"mean_ub must be a scalar or have shape \(1,\)"),
    ({"mean_lb": 1.0, "mean_ub": 0.5}, r"mean_lb\[0\] = 1.0 exceeds mean_ub\[0\] = 0.5"),
])
def test_bad_mean_bounds_are_refused_by_name(fields, message):
    from sooc_ros.core import InvalidProblem

    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=10))
    with pytest.raises(InvalidProblem, match=message):
        dataclasses.replace(pb, **fields)


def test_the_ipm_stops_at_ipopts_acceptable_point_where_tol_is_out_of_reach(planar2):
    """tol 1e-14, below the rounding of the planar arm's dual infeasibility: no iterate meets it,
    and after acceptable_iter (15) iterations within acceptable_tol (1e-6) the IPM stops there,
    as Ipopt does (Solved_To_Acceptable_Level), at the optimum of tol 1e-8."""
    spec, ours, _ = planar2
    ref = ours.solve()
    tight = Solver(spec.problem, **{**spec.solver, "ipopt": {**spec.solver["ipopt"], "tol": 1e-14}},
                   methods=["riccati_ipm"], kernels=ours.kernels)
    plan = tight.solve()
    assert plan.status == "IPM_Acceptable" and plan.success and plan.meta["method"] == "riccati_ipm"
    assert plan.iterations >= ref.iterations + 15 - 1
    assert abs(plan.cost - ref.cost) <= 1e-8 * abs(ref.cost)
    from sooc_ros.planning import SUCCESS_STATUSES

    assert "IPM_Acceptable" in SUCCESS_STATUSES


def test_the_step_residual_is_the_kkt_systems_and_refinement_reduces_it(planar2):
    """Where mean states are bounded the IPM refines its steps: its KKT residual (r1, r2) equals
    the dense KKT matrix's (H + Sigma + delta I, J) times the step plus the right-hand side, and a
    refinement from a perturbed step brings it back below REFINE_FRACTION * tol."""
    from sooc_ros.core import ipm as IPM

    spec, ours, _ = planar2
    inf = np.inf
    bounded = dataclasses.replace(spec.problem, mean_lb=[-inf, 0.7, -inf, -inf], mean_ub=[0.915, 1.3, inf, inf])
    solver = Solver(bounded, **spec.solver, methods=["riccati_ipm"], kernels=ours.kernels)
    assert solver.solve().success
    ipm = solver.methods[0].ipm
    b = ipm.buf
    nlp = solver.nlp
    J = np.array(ca.DM(nlp.functions["jac_g"].sparsity_out(1), b["J"]).full())
    H = np.array(ca.DM(nlp.functions["hess_lag"].sparsity_out(0), b["Hb"]).full())
    H = H + H.T - np.diag(np.diag(H))
    nZ = nlp.layout.nZ
    H[nZ:, nZ:] += np.diag(b["sigma"])
    H += b["delta"][0] * np.eye(H.shape[0])
    b["dx"] += 1e-6 * np.sin(np.arange(b["dx"].size))  # a step with a residual to refine
    res = ipm._kkt_residual()
    r1 = H @ b["dx"] + J.T @ b["lam_new"] + b["gb"]
    r2 = J @ b["dx"] + b["c"]
    np.testing.assert_allclose(b["r1"], r1, atol=1e-12 * max(1.0, np.abs(r1).max()))
    np.testing.assert_allclose(b["r2"], r2, atol=1e-12)
    assert res > IPM.REFINE_FRACTION * ipm.tol
    ipm._refine()
    assert ipm._kkt_residual() <= IPM.REFINE_FRACTION * ipm.tol
