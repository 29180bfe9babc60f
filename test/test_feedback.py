"""Feedback gains around a SOOC plan (core.feedback): the linearisation against the plan's own
propagation, the Riccati gains against a batch least-squares solution of the same LQR, and the
closed loop's predicted covariance against Monte Carlo under the feedback law."""
import numpy as np
import pytest

from sooc_ros.core import InvalidProblem, Solver
from sooc_ros.core.feedback import FeedbackDesigner, closed_loop_covariance, riccati_gains
from sooc_ros.core.montecarlo import draw_initial_states, sample_statistics, simulate
from sooc_ros.models.tasks import load_task


@pytest.fixture(scope="module")
def planar2():
    """The urdf model's planar two-link arm (torques within +-5 N m, none on a bound)."""
    spec = load_task("planar2.yaml")
    plan = Solver(spec.problem, **spec.solver).solve()
    assert plan.success, plan.status
    return spec.problem, plan, FeedbackDesigner(spec.problem)


@pytest.fixture(scope="module")
def arm():
    """The paper's arm: activations in [0, 1], several on their bounds."""
    spec = load_task("arm_reaching.yaml", {"N": 40})
    plan = Solver(spec.problem, **spec.solver).solve()
    assert plan.success, plan.status
    return spec.problem, plan, FeedbackDesigner(spec.problem)


@pytest.mark.parametrize("which", ["planar2", "arm"])
def test_without_feedback_the_recursion_is_the_plans_own_covariance(which, request):
    """K = 0: P_{k+1} = Φ_k P_k Φ_kᵀ + W_k from the plan's P_0 reproduces the planned covariance
    (the arm's plan integrates the Lyapunov equation by RK4, planar2's by the congruent step on one
    RK4 step per interval; the linearisation takes two): relative error below 1e-3 at every node."""
    problem, plan, designer = request.getfixturevalue(which)
    law = designer.law(plan)
    num = np.linalg.norm(law.open_loop_cov - plan.cov, axis=(1, 2))
    den = np.linalg.norm(plan.cov, axis=(1, 2))
    assert np.all(num[1:] <= 1e-3 * den[1:]), (num[1:] / den[1:]).max()
    np.testing.assert_allclose(law.open_loop_cov[0], plan.cov[0])


def test_the_riccati_gains_are_the_batch_least_squares_optimum():
    """On random time-varying data (N = 6, n = 3, m = 2, a cross weight): for each unit initial
    deviation, the controls K_k δx_k along the closed loop equal the minimiser of the same
    quadratic cost over the whole control sequence (a dense least-squares solve); with one control
    held (not free) on an interval, that control's row of K is zero and the others are the
    optimum with it fixed at zero."""
    rng = np.random.default_rng(3)
    N, n, m = 6, 3, 2
    Phi = np.eye(n) + 0.3 * rng.standard_normal((N, n, n))
    Gam = rng.standard_normal((N, n, m))
    Q, R, S = [], [], []
    for _ in range(N):
        J = rng.standard_normal((n + m, n + m))
        J = J @ J.T + 0.1 * np.eye(n + m)
        Q.append(J[:n, :n]), R.append(J[n:, n:]), S.append(J[:n, n:])
    Q, R, S = map(np.array, (Q, R, S))
    VN = np.eye(n) * 2.0
    for free in (np.ones((N, m), bool), np.array([[True, True]] * 2 + [[False, True]] + [[True, True]] * 3)):
        K = riccati_gains(Phi, Gam, Q, R, S, VN, free)
        assert np.all(K[~free] == 0.0)
        idx = [(k, j) for k in range(N) for j in range(m) if free[k, j]]

        def cost(x0, du):
            x, c = x0, 0.0
            u_all = np.zeros((N, m))
            for (k, j), v in zip(idx, du):
                u_all[k, j] = v
            for k in range(N):
                u = u_all[k]
                c += x @ Q[k] @ x + u @ R[k] @ u + 2 * x @ S[k] @ u
                x = Phi[k] @ x + Gam[k] @ u
            return c + x @ VN @ x

        for i in range(n):
            x0 = np.eye(n)[i]
            # the cost is quadratic in du: its Hessian and gradient by exact polarisation
            d = len(idx)
            c0 = cost(x0, np.zeros(d))
            E = np.eye(d)
            H = np.array([[cost(x0, E[a] + E[b]) - cost(x0, E[a]) - cost(x0, E[b]) + c0 for b in range(d)]
                          for a in range(d)])
            g = np.array([(cost(x0, E[a]) - cost(x0, -E[a])) / 2 for a in range(d)])
            du = np.linalg.solve(H, -g)
            x, fb = x0, []
            for k in range(N):
                u = K[k] @ x
                fb.extend(u[free[k]])
                x = Phi[k] @ x + Gam[k] @ u
            # (to 1e-6: riccati_gains adds 1e-9 of H_uu's mean eigenvalue to H_uu)
            np.testing.assert_allclose(fb, du, rtol=1e-6, atol=1e-8)


def test_the_closed_loop_covariance_holds_in_monte_carlo_and_is_far_below_the_open_loop(planar2):
    """4,000 trials of the planar arm under u = ū_k + K_k (x(t_k) − m̄_k) (seeded, dt 1e-3, no
    control reaches a bound): every entry of the final covariance within 3 standard errors of the
    predicted closed loop's (SE of a sample covariance entry: √((P_ii P_jj + P_ij²)/(S−1))), the
    mean within 3 SE of the plan's, and the hand's positional variance below a hundredth of the
    open loop's."""
    problem, plan, designer = planar2
    law = designer.law(plan)
    assert law.clip_risk() == 0.0
    S = 4000
    rng = np.random.default_rng(11)
    x0 = draw_initial_states(plan.mean[0], plan.cov[0], S, rng)
    paths = simulate(problem.system, plan.t, plan.u, x0, 1e-3, rng, feedback=law.controls)
    for k in range(plan.N):  # the law never clipped (else the linear prediction would not hold)
        raw = law.u[k] + (paths[:, k] - law.mean[k]) @ law.gains[k].T
        assert np.all((raw > law.u_min) & (raw < law.u_max))
    mean, cov = sample_statistics(paths)
    P = law.cov[-1]
    se = np.sqrt((np.outer(np.diag(P), np.diag(P)) + P ** 2) / (S - 1))
    z = (cov[-1] - P) / se
    assert np.all(np.abs(z) < 3.0), np.round(z, 2)
    # the mean, on the same run: stochastic Heun's bias is far below this tight closed loop's SE
    # (Euler-Maruyama's, weak order 1, was ~19 SE at dt 1e-3: the noise-free closed loop tracks the
    # plan's mean to 1e-7)
    z_mean = (mean[-1] - plan.mean[-1]) / np.sqrt(np.diag(P) / S)
    assert np.all(np.abs(z_mean) < 3.0), z_mean
    assert np.all(np.diag(P)[:2] < 0.01 * np.diag(plan.cov[-1])[:2])


def test_controls_on_a_bound_get_no_feedback_and_the_law_clips(arm):
    """The arm's activations planned at 0 or 1 are not fed back on their interval (their rows of
    K are zero), the others are; the law's controls stay within [0, 1] for states far off the plan."""
    problem, plan, designer = arm
    law = designer.law(plan)
    # its predicted control bands cross [0, 1] on most fed-back intervals: a clipped law, said
    # (in Monte Carlo, 4,000 trials at N = 60: clipped on half the intervals, the hand's spread
    # twice the open loop's)
    assert law.clip_risk() > 0.3
    on_bound = (plan.u <= 1e-6) | (plan.u >= 1 - 1e-6)
    assert on_bound.any() and (~on_bound).any()
    rows = np.abs(law.gains).sum(axis=2)
    assert np.all(rows[on_bound] == 0.0) and np.all(rows[~on_bound] > 0.0)
    X = plan.mean[10] + np.random.default_rng(0).standard_normal((50, problem.system.n))
    U = law.controls(10, X)
    assert np.all((U >= 0.0) & (U <= 1.0))
    np.testing.assert_allclose(closed_loop_covariance(*designer.linearise(plan), law.gains, plan.cov[0]), law.cov)


def test_per_sample_controls_simulate_what_shared_controls_do(planar2):
    """simulate's feedback path (each sample's own controls, a second set of Euler-Maruyama
    kernels) gives the open-loop path's states when every sample gets the plan's controls (same
    seed: the same noise)."""
    problem, plan, _ = planar2
    runs = []
    for fb in (None, lambda k, X: np.tile(plan.u[k], (X.shape[0], 1))):
        rng = np.random.default_rng(5)
        x0 = draw_initial_states(plan.mean[0], plan.cov[0], 300, rng)
        runs.append(simulate(problem.system, plan.t, plan.u, x0, 1e-3, rng, feedback=fb))
    np.testing.assert_allclose(runs[1], runs[0], rtol=0, atol=1e-12)


def test_the_planning_service_publishes_the_gains_and_the_simulator_applies_them():
    """PlanningService with gains: the plan carries the designer's gains and closed-loop
    covariance (and gains_s); PlantSimulator with feedback runs a plan rebuilt from the typed
    plan's arrays with them: never clipped on planar2, its trials' final covariance within 25 %
    (Frobenius) of the closed loop's (200 trials: each sample variance's relative SE is 10 %),
    and its end-point spread far below the open loop's prediction; a plan without gains runs
    open loop and says so."""
    from sooc_ros.nodes.conversions import plan_message
    from sooc_ros.planning import PlannerConfig, PlanningService, PlanRequest
    from sooc_ros.simulation import PlanMessageSet, PlantSimulator, SimulatorConfig
    from sooc_ros.typed_plan import plan_arrays

    svc = PlanningService(PlannerConfig(model="urdf", task_file="planar2.yaml", gains=True))
    out = svc.plan(PlanRequest(names=list(svc.io.position_names), position=[0.3, 1.2], velocity=[],
                               covariance=None, target=None))
    assert out.plan is not None, out.message
    plan = out.plan
    N, n, m = plan.N, plan.mean.shape[1], plan.u.shape[1]
    assert plan.gains.shape == (N, m, n) and plan.closed_loop_cov.shape == (N + 1, n, n)
    assert out.values["gains_s"] > 0 and "gains_error" not in out.values and out.values["gains_clip_risk"] == 0.0
    law = FeedbackDesigner(svc.spec.problems[plan.meta["label"]]).law(plan)
    np.testing.assert_allclose(plan.gains, law.gains, rtol=1e-12, atol=1e-12)
    a = plan_arrays(plan_message(plan, (1, 0), "urdf", "world", {}))
    np.testing.assert_array_equal(a["gains"], plan.gains)
    np.testing.assert_array_equal(a["closed_loop_covariance"], plan.closed_loop_cov)
    sim = PlantSimulator(SimulatorConfig(model="urdf", task_file="planar2.yaml", trials=200, feedback=True))
    q, dq = sim.io.split(a["mean"])
    pm = PlanMessageSet((1, 0), muscle_names=list(plan.control_names), t_u=a["t"],
                        u=np.vstack([a["controls"], a["controls"][-1:]]), joint_names=list(sim.io.position_names),
                        t_m=a["t"], q=q, dq=dq, cov=a["covariance"], gains=a["gains"],
                        closed_loop_cov=a["closed_loop_covariance"])
    res = sim.run((1, 0), sim.plan_from_messages(pm))
    s = res.summary
    assert s["feedback"] == "applied" and s["feedback_clipped_fraction"] == 0.0
    assert s["cov_rel_error_final"] < 0.25, s["cov_rel_error_final"]
    closed, open_ = np.array(s["endpoint_std_pred_closed_loop_m"]), np.array(s["endpoint_std_pred_m"])
    moving = open_ > 0  # (the planar arm's hand has no z spread)
    assert moving.sum() == 2
    assert np.all(closed[moving] < 0.1 * open_[moving])
    assert np.all(np.array(s["endpoint_std_mc_m"])[moving] < 0.2 * open_[moving])
    plain = PlantSimulator(SimulatorConfig(model="urdf", task_file="planar2.yaml", trials=20, feedback=True))
    pm.gains = pm.closed_loop_cov = None
    s2 = plain.run((1, 0), plain.plan_from_messages(pm)).summary
    assert s2["feedback"].startswith("none")


def test_the_simulators_feedback_on_the_filter_is_the_ros_free_loop(planar2):
    """SimulatorConfig(feedback_filter=True): the plan's gains act on a Kalman filter's estimate.
    With a sensory delay and a measurement every other interval its trials are the ROS-free
    closed_loop(law=...) for the same seed (the same measurements, delays and noise), and the
    open-loop trials beside them saw the same noise. Measured at every node without delay, with
    noise far below the process noise, the filtered loop holds the exact-state law's predicted
    spread (within 25 %, 200 trials); with noise far above it, the spread grows beyond that
    prediction but stays below the open loop's."""
    import dataclasses

    from sooc_ros.replanning import ShrinkingHorizon, closed_loop
    from sooc_ros.simulation import PlantSimulator, SimulatorConfig

    problem, plan, designer = planar2
    law = designer.law(plan)
    plan = dataclasses.replace(plan, gains=law.gains, closed_loop_cov=law.cov)
    spec = load_task("planar2.yaml")
    h = plan.t[1] - plan.t[0]

    def run(var, every, delay, trials=200):
        sim = PlantSimulator(SimulatorConfig(model="urdf", task_file="planar2.yaml", trials=trials, seed=4,
                                             feedback=True, feedback_filter=True, replan_period=every * h,
                                             sensory_delay=delay * h, measurement_covariance=(var,)))
        res = sim.run((1, 0), plan)
        assert res.summary["feedback"] == "applied on the Kalman filter's estimate"
        return sim, res

    sim, res = run(1e-4, 2, 1, trials=40)
    ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=1e-4 * np.eye(4))
    ref = closed_loop(ctrl, plan, 40, 2, dt=sim.config.dt, seed=4, measurement_noise=1e-4 * np.eye(4),
                      delay_in=1, law=law)
    np.testing.assert_allclose(res.mc.paths, ref.paths_replan, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.open_loop_paths, ref.paths_open, rtol=0, atol=1e-12)
    for var in (1e-10, 1e-3):
        s = run(var, 1, 0)[1].summary
        std = np.array(s["endpoint_std_mc_m"])[:2]
        closed, open_ = np.array(s["endpoint_std_pred_closed_loop_m"])[:2], np.array(s["endpoint_std_pred_m"])[:2]
        if var < 1e-6:
            np.testing.assert_allclose(std, closed, rtol=0.25)
        else:
            assert np.all(std > 1.25 * closed) and np.all(std < open_), (std, closed, open_)
    with pytest.raises(ValueError, match="feedback_filter needs feedback"):
        PlantSimulator(SimulatorConfig(model="urdf", task_file="planar2.yaml", feedback_filter=True))


@pytest.mark.parametrize("which", ["planar2", "arm"])
def test_the_compiled_recursions_are_numpys(which, request):
    """The gains and covariances from the compiled recursions (one generated function over the N
    stages, casadi's pivoted QR for each H_uu) equal numpy's loops (riccati_gains,
    closed_loop_covariance): to 1e-6 relative (the arm's H_uu is regularised at 1e-9 of its scale,
    so its condition number reaches ~1e9)."""
    problem, plan, designer = request.getfixturevalue(which)
    if not designer.compiled:
        pytest.skip("no C compiler")
    a, b = FeedbackDesigner(problem, compiled=False).law(plan), designer.law(plan)
    for x, y in ((a.gains, b.gains), (a.cov, b.cov), (a.open_loop_cov, b.open_loop_cov)):
        assert np.abs(x - y).max() <= 1e-6 * np.abs(x).max()


def test_the_compiled_psd_projection_is_numpys_eigen_clipping():
    """psd.c (Householder and implicit QL) against numpy's eigh with the negative eigenvalues set
    to zero, for indefinite, semidefinite (rank-deficient: returned as given) and 1 x 1 matrices:
    equal to 1e-12 of their scale, and positive semidefinite to rounding."""
    from sooc_ros.core.feedback import _psd_driver, psd_project

    if _psd_driver() is None:
        pytest.skip("no C compiler")
    rng = np.random.default_rng(7)
    for d in (1, 2, 10, 16):
        A = rng.standard_normal((40, d, d)) * np.logspace(-3, 3, 40)[:, None, None]
        J = A + A.transpose(0, 2, 1)
        B = rng.standard_normal((40, d, max(1, d // 2)))
        for M in (J, B @ B.transpose(0, 2, 1)):
            a, b = psd_project(M, compiled=True), psd_project(M, compiled=False)
            scale = np.abs(M).max(axis=(1, 2))[:, None, None]
            assert np.all(np.abs(a - b) <= 1e-12 * scale), np.max(np.abs(a - b) / scale)
            assert np.all(np.linalg.eigvalsh(a) >= -1e-13 * scale[:, :, 0])
        P = B @ B.transpose(0, 2, 1)
        assert np.all(np.abs(psd_project(P) - P) <= 1e-12 * np.abs(P).max(axis=(1, 2))[:, None, None])


@pytest.mark.parametrize("which", ["planar2", "arm"])
def test_the_linearisations_substeps_are_converged(which, request):
    """The default linearisation (core.feedback.SUBSTEPS RK4 steps per interval) against 8: the
    gains and the closed-loop covariance agree to 1e-4 of their scale, far inside any Monte Carlo
    standard error the covariance is judged by."""
    from sooc_ros.core.feedback import FeedbackDesigner

    problem, plan, designer = request.getfixturevalue(which)
    # the reference uncompiled (CasADi's virtual machine and numpy's recursions: no compile)
    a, b = designer.law(plan), FeedbackDesigner(problem, substeps=8, compiled=False).law(plan)
    for x, y in ((a.gains, b.gains), (a.cov, b.cov), (a.open_loop_cov, b.open_loop_cov)):
        assert np.max(np.abs(x - y)) < 1e-4 * np.max(np.abs(y))
    with pytest.raises(InvalidProblem, match="substeps"):
        FeedbackDesigner(problem, substeps=0)
