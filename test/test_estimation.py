"""The Kalman filter of re-planning (core.estimation) against Monte Carlo: the arm's plant under
its open-loop plan, measured every 2 intervals with noise; the filter's error covariance and its
innovations' statistics against the trials'."""
import numpy as np
import pytest

from sooc_ros.core.estimation import KalmanFilter
from sooc_ros.core.montecarlo import draw_initial_states, simulate
from sooc_ros.models.tasks import load_task
from sooc_ros.replanning import ShrinkingHorizon

S = 600  # trials
EVERY = 2
M = 1e-4  # measurement covariance: 0.01 rad (and rad/s) per state entry


@pytest.fixture(scope="module")
def filtered():
    spec = load_task("arm_reaching.yaml", {"N": 60})
    ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=M * np.eye(4))
    plan = ctrl.plan(spec.problem.m0, P0=spec.problem.P0 + 1e-4 * np.eye(4))
    rng = np.random.default_rng(8)
    x0 = draw_initial_states(plan.mean[0], plan.cov[0], S, rng)
    # at dt 1e-3 Euler-Maruyama's own bias of the joint angles' mean (weak order 1) was 4-6 SE of
    # this filter's error; stochastic Heun's (weak order 2 here) is far below it
    paths = simulate(ctrl.system, plan.t, plan.u, x0, 1e-3, rng)
    nodes = list(range(EVERY, plan.N, EVERY))
    y = paths[:, nodes] + np.sqrt(M) * rng.standard_normal((S, len(nodes), 4))
    errors, covs, innov = [], [], []
    for s in range(S):
        kf = KalmanFilter(ctrl.predict, M * np.eye(4), plan.mean[0], plan.cov[0])
        for i, k in enumerate(nodes):
            kf.advance(plan.u[kf.k:k])
            kf.update(y[s, i])
        errors.append(paths[s, nodes[-1]] - kf.x)
        covs.append(kf.P)
        # whitened innovations: N(0, I) and independent over time if the filter is right
        innov.append([np.linalg.solve(np.linalg.cholesky(Sk), nu) for _, nu, Sk in kf.innovations])
    return np.array(errors), np.array(covs), np.array(innov)


def test_the_filters_error_covariance_holds_in_monte_carlo(filtered):
    """At the last measured node: every entry of the trials' estimation-error covariance within 3
    SE of the filter's (mean over trials: the EKF's covariance depends a little on the path), and
    the error's mean within 3 SE of zero; and the filter's error is well below the measurement's."""
    e, P, _ = filtered
    Pm = P.mean(axis=0)
    C = np.cov(e.T)
    se = np.sqrt((np.outer(np.diag(Pm), np.diag(Pm)) + Pm ** 2) / (S - 1))
    assert np.all(np.abs(C - Pm) < 3 * se), np.round((C - Pm) / se, 2)
    assert np.all(np.abs(e.mean(axis=0)) < 3 * np.sqrt(np.diag(Pm) / S))
    assert np.all(np.diag(Pm) < M)


def test_the_innovations_are_white(filtered):
    """The whitened innovations, pooled over trials and updates: covariance the identity (each
    entry within 3 SE), and their correlation one and two updates apart zero (within 3 SE)."""
    _, _, v = filtered  # (S, updates, n)
    flat = v.reshape(-1, v.shape[2])
    cnt = flat.shape[0]
    C0 = flat.T @ flat / cnt
    se0 = np.sqrt((1 + np.eye(4)) / cnt)  # var of a product of independent / equal N(0, 1)
    assert np.all(np.abs(C0 - np.eye(4)) < 3 * se0), np.round((C0 - np.eye(4)) / se0, 2)
    for lag in (1, 2):
        a, b = v[:, :-lag].reshape(-1, 4), v[:, lag:].reshape(-1, 4)
        C = a.T @ b / a.shape[0]
        assert np.all(np.abs(C) < 3 / np.sqrt(a.shape[0])), (lag, np.round(C * np.sqrt(a.shape[0]), 2))


def test_replanning_from_the_filter_beats_replanning_from_raw_measurements():
    """The ROS-free closed loop (replanning.closed_loop) under 0.01 measurement noise, no delay,
    re-planning every 2 intervals, q_var 0, the same noise in both: from the filter's estimate and
    covariance the hand's end-point spread is below half of what re-planning from each raw
    measurement gives (16 trials: each spread's SE is ~18 %). With the hard terminal constraint in
    every re-plan (soft_terminal 0) fewer re-plans fail from the filter; with the soft last
    re-plans (the default) none fails either way."""
    from sooc_ros.replanning import compare, closed_loop

    spec = load_task("arm_reaching.yaml", {"N": 60, "q_var": 0.0})
    for soft in (4, 0):
        ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=M * np.eye(4), soft_terminal=soft)
        plan = ctrl.plan(spec.problem.m0, P0=spec.problem.P0)
        out = {}
        for est in (False, True):
            res = closed_loop(ctrl, plan, 16, every=2, seed=4, measurement_noise=M * np.eye(4), estimate=est)
            out[est] = (np.array(compare(ctrl, plan, res)["replanned"]["endpoint_std_mc_m"]), res.failures)
        (raw, raw_failed), (filt, filt_failed) = out[False], out[True]
        assert np.all(filt < 0.5 * raw), (soft, filt, raw)
        if soft:
            assert raw_failed == filt_failed == 0
        else:
            assert filt_failed < raw_failed, (filt_failed, raw_failed)


def test_the_plans_lqg_gains_on_the_filters_estimate_close_the_loop():
    """closed_loop(law=...): the planar arm's plan with its LQG gains applied to the Kalman
    filter's estimate (measured every 2 intervals, std 0.01, no re-plans): the hand's end-point
    spread a fifth of the open loop's or less (30 trials, the same noise)."""
    from sooc_ros.core.feedback import FeedbackDesigner
    from sooc_ros.replanning import compare, closed_loop

    spec = load_task("planar2.yaml")
    n = spec.problem.system.n
    ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=M * np.eye(n))
    plan = ctrl.plan(spec.problem.m0, P0=spec.problem.P0)
    law = FeedbackDesigner(ctrl.problem_of(ctrl.task)).law(plan)
    res = closed_loop(ctrl, plan, 30, every=2, seed=4, measurement_noise=M * np.eye(n), law=law)
    out = compare(ctrl, plan, res)
    key = next(k for k in out["replanned"] if k.startswith("endpoint_std_mc"))
    closed, open_ = np.array(out["replanned"][key][:2]), np.array(out["open_loop"][key][:2])
    assert np.all(closed < 0.2 * open_), (closed, open_)
    assert out["replan"]["replans"] == 0


def test_the_compiled_update_is_numpys():
    """The measurement update as compiled C equals the numpy one (Joseph form) to 1e-12 along a
    filtered run of the arm; an exact measurement makes the estimate the measurement, and of a
    known state (P + M singular) both keep the state."""
    spec = load_task("arm_reaching.yaml", {"N": 20})
    ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=M * np.eye(4))
    plan = ctrl.plan(spec.problem.m0, P0=spec.problem.P0 + 1e-4 * np.eye(4))
    rng = np.random.default_rng(4)
    a = KalmanFilter(ctrl.predict, M * np.eye(4), plan.mean[0], plan.cov[0], compiled=True)
    b = KalmanFilter(ctrl.predict, M * np.eye(4), plan.mean[0], plan.cov[0], compiled=False)
    assert a._update is not None and b._update is None
    for k in range(plan.N):
        y = plan.mean[k] + 0.01 * rng.standard_normal(4)
        a.update(y)
        b.update(y)
        np.testing.assert_allclose(a.x, b.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.P, b.P, rtol=0, atol=1e-12)
        np.testing.assert_allclose(a.innovations[-1][2], b.innovations[-1][2], rtol=0, atol=1e-15)
        a.predict(plan.u[k])
        b.predict(plan.u[k])
    # an exact measurement (M = 0) of an uncertain state: the estimate is the measurement, P = 0
    exact = KalmanFilter(ctrl.predict, np.zeros((4, 4)), plan.mean[0], 1e-2 * np.eye(4), compiled=True)
    exact.update(plan.mean[0] + 0.1)
    np.testing.assert_allclose(exact.x, plan.mean[0] + 0.1, atol=1e-12)
    np.testing.assert_allclose(exact.P, 0.0, atol=1e-15)
    # and of a known state (P = M = 0: P + M singular): both updates keep the state
    for compiled in (True, False):
        known = KalmanFilter(ctrl.predict, np.zeros((4, 4)), plan.mean[0], np.zeros((4, 4)), compiled=compiled)
        known.update(plan.mean[0] + 0.1)
        np.testing.assert_allclose(known.x, plan.mean[0], atol=1e-12)
        assert np.all(known.P == 0.0)
