"""Discretisation-error estimates of a plan (Solver.grid_error) against the orders the methods
have: the optimum's cost converges as h^2 with piecewise-constant controls (the LQG gap of the
stiffness task, eq. 22), RK4's integration of a fixed control as h^4."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from sooc_ros.core import Solver
from sooc_ros.models import spider, stiffness1d


def _estimate(N):
    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=N))
    s = Solver(pb)
    plan = s.solve()
    return plan, s.grid_error(plan)


def test_grid_error_has_the_orders_of_the_method():
    (p50, e50), (p100, e100) = _estimate(50), _estimate(100)
    # N vs 2N of the optimum: h^2 (halving h divides it by about 4)
    assert 3.0 < e50["cost_abs_2N"] / e100["cost_abs_2N"] < 6.0
    # the same controls integrated 8x finer: RK4's h^4 (about 16)
    assert 10.0 < e50["cost_abs_refined"] / e100["cost_abs_refined"] < 24.0
    # the estimate brackets the actual error of the N = 50 cost against the N = 400 one
    ref = Solver(stiffness1d.problem(stiffness1d.StiffnessTask(N=400))).solve().cost
    assert abs(p50.cost - ref) <= 2.0 * e50["cost_abs"]
    assert p50.meta["grid_error"] is e50


def test_spider_cost_carries_its_grid_error():
    """The right target at g = 1 (expectations over both sides of x = 0): 1.014 at N = 50 against
    0.996 at N = 100, a grid error of almost 2 %; the estimate says so."""
    s = Solver(spider.problem(spider.SpiderTask(g=1.0, N=50), "right"))
    plan = s.solve()
    e = s.grid_error(plan)
    assert plan.cost == pytest.approx(1.0143, abs=1e-3)
    assert e["cost_2N"] == pytest.approx(0.9962, abs=1e-3) and e["cost_abs"] > 0.015


def test_sooc_plan_prints_and_saves_the_estimate():
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "plan", "stiffness1d.yaml", "--N", "40",
                        "--json"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    (summary,) = [v for v in out.values() if isinstance(v, dict)]
    assert summary["grid_error"]["cost_abs"] > 0 and "cost_2N" in summary["grid_error"]
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "plan", "stiffness1d.yaml", "--N", "40"],
                       capture_output=True, text=True, timeout=300)
    assert "(grid: N vs 2N)" in r.stdout


def test_planner_reports_the_grid_error_when_asked():
    """planner parameter grid_error: plan_status values carry the N vs 2N estimate (the 2N cost
    is the plan of the same request on twice the intervals)."""
    from sooc_ros.models import arm6
    from sooc_ros.planning import PlannerConfig, PlanningService, PlanRequest

    svc = PlanningService(PlannerConfig(task={"N": 20}, grid_error=True, codegen=False))
    q0 = svc.spec.context.inverse_kinematics((0.0, 0.2))
    out = svc.plan(PlanRequest(names=arm6.JOINTS, position=q0, velocity=[0.0, 0.0], covariance=None,
                               target=(0.0, 0.4)))
    assert out.error == "NONE"
    v = out.values
    ref = Solver(arm6.reaching_problem(svc.spec.context, arm6.ReachingTask(N=40)),
                 ipopt={"nlp_scaling_method": "none", "barrier_tol_factor": 100.0}).solve()
    assert v["grid_error_cost_2N"] == pytest.approx(ref.cost, rel=1e-7)
    assert v["grid_error_cost_abs"] == pytest.approx(abs(ref.cost - out.plan.cost), rel=1e-5)
    svc.configure(PlannerConfig(task={"N": 20}, codegen=False))
    assert "grid_error_cost_abs" not in svc.plan(PlanRequest(
        names=arm6.JOINTS, position=q0, velocity=[0.0, 0.0], covariance=None, target=(0.0, 0.4))).values


def test_richardson_covers_the_fine_grid_where_n_against_2n_does_not():
    """The spider's right target at g = 1 (its plan starts on the step of phi, convergence of order
    ~0.5): at N = 100, N vs 2N (0.024) does not cover the N = 800 cost; the three-grid estimate
    (observed order from N, 2N, 4N) does, and its extrapolated cost is nearer N = 800's than the
    N = 100 cost is."""
    from sooc_ros.core import Solver
    from sooc_ros.models import spider

    s = Solver(spider.problem(spider.SpiderTask(g=1.0, N=100), "right"))
    plan = s.solve()
    fine = Solver(spider.problem(spider.SpiderTask(g=1.0, N=800), "right")).solve().cost
    e = s.grid_error(plan, richardson=True)
    assert e["cost_abs_2N"] < abs(plan.cost - fine) <= e["cost_abs"]
    assert 0.3 < e["order"] < 1.0
    assert abs(e["cost_extrapolated"] - fine) < abs(plan.cost - fine)


def test_richardson_on_a_smooth_problem_sees_its_order():
    """On the arm (smooth), the observed order from N = 20, 40, 80 is near the method's (RK4 and
    piecewise-constant controls: the cost converges at order 2 in h, the controls' grid), and the
    extrapolated error is of the size of N vs 2N's."""
    from sooc_ros.core import Solver
    from sooc_ros.models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"N": 20, "q_var": 0.0})
    s = Solver(spec.problem, **spec.solver)
    e = s.grid_error(s.solve(), richardson=True)
    assert 1.5 < e["order"] < 3.0, e
    assert e["cost_abs_extrapolated"] < 2 * e["cost_abs_2N"]


def test_monte_carlos_dt_bias_leaves_the_paths_alone_euler_is_first_order_and_heun_resolves_it():
    """monte_carlo(measure_dt_bias): the paths are the run's without it (same seed). With
    Euler-Maruyama the bias of the arm's final mean it measures (the same samples on half the step,
    paired) shrinks 4x from dt = 1e-3 to 2.5e-4, as its weak order 1 says (within 15 %, on every
    state whose bias is 5 of its standard errors or more), and at 1e-3 it is more than 1 SE of a
    4,000-trial mean on some state: that step does not resolve that sample size (issue 41 item 1).
    Stochastic Heun, the default (weak order 2: the arm's noise is on its velocities), at 1e-3:
    below 0.2 SE on every state, and at least 20x below Euler's on those states."""
    import numpy as np

    from sooc_ros.core import Solver, monte_carlo
    from sooc_ros.models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"N": 60})
    plan = Solver(spec.problem, **spec.solver).solve()
    sys_ = spec.problem.system
    a = monte_carlo(sys_, plan, samples=4000, dt=1e-3, seed=3, measure_dt_bias=True, scheme="euler")
    np.testing.assert_array_equal(a.paths, monte_carlo(sys_, plan, samples=4000, dt=1e-3, seed=3,
                                                       scheme="euler").paths)
    b = monte_carlo(sys_, plan, samples=4000, dt=2.5e-4, seed=3, measure_dt_bias=True, scheme="euler")
    ba, bb = np.array(a.dt_bias["mean"]), np.array(b.dt_bias["mean"])
    sig = np.abs(ba) > 5 * np.array(a.dt_bias["mean_se"])
    assert sig.sum() >= 2
    np.testing.assert_allclose(ba[sig] / bb[sig], 4.0, rtol=0.15)
    assert a.dt_bias["max_mean_in_se"] > 1.0
    h = monte_carlo(sys_, plan, samples=4000, dt=1e-3, seed=3, measure_dt_bias=True)
    assert h.dt_bias["max_mean_in_se"] < 0.2, h.dt_bias
    assert np.all(np.abs(np.array(h.dt_bias["mean"]))[sig] < np.abs(ba[sig]) / 20), (h.dt_bias, ba)