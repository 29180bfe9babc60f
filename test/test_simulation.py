"""ROS-free simulation service: compiled code independent of T, N, dt and trials."""
import time

import numpy as np
import pytest

from sooc_ros.core import Plan
from sooc_ros.core.montecarlo import Cancelled, Stepper, monte_carlo, simulate
from sooc_ros.simulation import PlantSimulator, SimulatorConfig


def constant_plan(T: float, N: int, u: float = 0.2) -> Plan:
    m0 = np.array([0.0625, 2.5347, 0.0, 0.0])
    return Plan(t=np.linspace(0.0, T, N + 1), u=np.full((N, 6), u), mean=np.tile(m0, (N + 1, 1)),
                cov=np.zeros((N + 1, 4, 4)), cost=float("nan"), cost_terms={}, success=True,
                status="test", iterations=0, solve_time=0.0)


def test_any_T_N_dt_and_trials_run_without_a_compile(tmp_path, monkeypatch):
    """After one batch has compiled the kernels, T = 10 with N = 4 (2,500 steps an interval),
    dt = 1e-6 and other trial counts start at once and compile nothing (before: the interval was
    unrolled in C, T = 10 / N = 4 gave no summary after 80 s and cc1 grew to 4.8 GB)."""
    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path / "cache"))
    sim = PlantSimulator(SimulatorConfig(trials=20))
    sim.run((1, 0), constant_plan(0.6, 60))
    cached = sorted(p.name for p in (tmp_path / "cache").iterdir())
    assert cached, "the first batch compiles its kernels into the cache"
    for T, N, dt, trials in [(10.0, 4, 1e-3, 20), (0.6, 60, 1e-6, 3), (0.6, 60, 2e-4, 300), (1.0, 7, 0.1, 2)]:
        sim = PlantSimulator(SimulatorConfig(trials=trials, dt=dt))
        started = []
        t0 = time.perf_counter()

        def progress(k, n):
            started.append(time.perf_counter() - t0)
            if k == 1 and N > 10:
                raise Cancelled  # the first interval shows it simulates; the rest is the same loop

        try:
            sim.run((2, 0), constant_plan(T, N), progress=progress)
        except Cancelled:
            pass
        assert started and started[0] < 5.0, (T, N, dt, started)
        assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == cached, (T, N, dt, trials)


@pytest.mark.parametrize("scheme", ["heun", "euler"])
def test_block_loop_equals_one_step_at_a_time(scheme):
    """The blocked kernels (8 and 1 steps; 256 and 16 samples, padded) give the same paths as the
    scheme written out in numpy (stochastic Heun, or Euler-Maruyama) for a linear SDE, for odd step
    and sample counts."""
    from sooc_ros.models.stiffness1d import system as stiffness_system

    sysm = stiffness_system(0.5)
    S, steps, d = 37, 13, 0.01
    rng = np.random.default_rng(3)
    X0 = rng.normal(size=(S, sysm.n))
    u = np.full(sysm.m, 0.3)
    Xi = rng.standard_normal((S, steps, sysm.k))
    end, allx = Stepper(sysm, scheme=scheme).interval(X0, u, 0.0, d, Xi, fine=True)
    import casadi as ca

    xs, us, ts = ca.SX.sym("x", sysm.n), ca.SX.sym("u", sysm.m), ca.SX.sym("t")
    fG = ca.Function("fG", [xs, us, ts], [sysm.f(xs, us, ts), sysm.G(xs, us, ts)])

    def fg(x, t):
        return (np.asarray(v) for v in fG(x, u, t))

    X = X0.copy()
    for j in range(steps):
        for s in range(S):
            dW = Xi[s, j] * np.sqrt(d)
            f, G = fg(X[s], j * d)
            if scheme == "euler":
                X[s] = X[s] + f.ravel() * d + G @ dW
            else:  # additive noise: no Stratonovich correction
                xp = X[s] + f.ravel() * d + G @ dW
                f2, G2 = fg(xp, (j + 1) * d)
                X[s] = X[s] + (f + f2).ravel() * d / 2 + (G + G2) @ dW / 2
        np.testing.assert_allclose(allx[:, j], X, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(end, X, rtol=1e-12, atol=1e-12)


def test_heun_converges_to_the_ito_solution_of_multiplicative_noise():
    """Geometric Brownian motion dx = a x dt + b x dW (Ito): E[x_T] = x0 exp(a T) and
    E[x_T^2] = x0^2 exp((2 a + b^2) T). Heun on the Stratonovich form (drift a x - b^2 x / 2)
    matches both within 4 standard errors; without the correction its mean would be
    x0 exp((a + b^2 / 2) T), 30 standard errors away."""
    import casadi as ca

    from sooc_ros.core import StochasticSystem
    from sooc_ros.core.montecarlo import stratonovich_drift

    a, b, T, x0, S = 0.3, 0.6, 1.0, 1.0, 20000
    sysm = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: a * x + 0 * u,
                            dispersion=lambda x, u, t: b * x)
    xs, us, ts = ca.SX.sym("x"), ca.SX.sym("u"), ca.SX.sym("t")
    fs = ca.Function("fs", [xs], [stratonovich_drift(sysm, xs, us, ts, ca.SX.sym("p", 0))])
    assert abs(float(fs(2.0)) - (a - b ** 2 / 2) * 2.0) < 1e-12
    paths = simulate(sysm, np.array([0.0, T]), np.zeros((1, 1)), np.full((S, 1), x0), 1e-2,
                     np.random.default_rng(5))
    xT = paths[:, -1, 0]
    m1, m2 = x0 * np.exp(a * T), x0 ** 2 * np.exp((2 * a + b ** 2) * T)
    se1, se2 = xT.std(ddof=1) / np.sqrt(S), (xT ** 2).std(ddof=1) / np.sqrt(S)
    assert abs(xT.mean() - m1) < 4 * se1, (xT.mean(), m1, se1)
    assert abs((xT ** 2).mean() - m2) < 4 * se2, ((xT ** 2).mean(), m2, se2)
    assert abs(x0 * np.exp((a + b ** 2 / 2) * T) - m1) > 30 * se1


def test_linear_sde_moments_with_many_steps_per_interval():
    """dx = -a x dt + g dW over one interval of 3,000 steps (three noise chunks): the Monte Carlo
    mean and variance match the closed form within 4 standard errors."""
    import casadi as ca

    from sooc_ros.core import StochasticSystem

    a, g, T, x0, S = 2.0, 0.5, 3.0, 1.0, 4000
    sysm = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: -a * x + 0 * u,
                            dispersion=lambda x, u, t: ca.DM([[g]]))
    plan = Plan(t=np.array([0.0, T]), u=np.zeros((1, 1)), mean=np.array([[x0], [x0 * np.exp(-a * T)]]),
                cov=np.zeros((2, 1, 1)), cost=0.0, cost_terms={}, success=True, status="t", iterations=0,
                solve_time=0.0)
    mc = monte_carlo(sysm, plan, samples=S, dt=1e-3, seed=11)
    var = g**2 / (2 * a) * (1 - np.exp(-2 * a * T))
    end = mc.paths[:, -1, 0]
    assert abs(end.mean() - x0 * np.exp(-a * T)) < 4 * np.sqrt(var / S)
    assert abs(end.var(ddof=1) - var) < 4 * var * np.sqrt(2 / (S - 1))


def test_cancelled_stops_within_a_block():
    sim = PlantSimulator(SimulatorConfig(trials=16, dt=1e-5))
    calls = [0]

    def cancelled():
        calls[0] += 1
        return calls[0] > 3

    t0 = time.perf_counter()
    with pytest.raises(Cancelled):
        simulate(sim.system, np.array([0.0, 5.0]), np.full((1, 6), 0.2), np.zeros((16, 4)) + 0.5,
                 dt=1e-5, stepper=sim.stepper, cancelled=cancelled)
    assert time.perf_counter() - t0 < 5.0  # 500,000 steps were asked for


def test_plan_scene_geometry_is_the_arm_and_its_2_sigma_ellipses():
    """The marker geometry, checked independently: links of lengths L1 and L2 ending at the hand;
    every ellipse point at Mahalanobis distance 2 from the predicted hand mean; the target circle
    at the hit radius."""
    from sooc_ros.models.tasks import load_arm
    from sooc_ros.models.arm6 import batch_scene, plan_scene

    arm = load_arm("arm6.yaml")
    rng = np.random.default_rng(2)
    mean = np.column_stack([np.linspace(0.06, 0.5, 11), np.linspace(2.5, 1.8, 11), np.zeros((11, 2))])
    A = rng.normal(size=(11, 4, 4)) * 0.01
    cov = A @ np.transpose(A, (0, 2, 1))
    sc = plan_scene(arm, mean, cov, target=[0.0, 0.4], hit_radius=0.01, ellipses=4)
    for q, pts in ((mean[0, :2], sc.arm_start), (mean[-1, :2], sc.arm_end)):
        assert np.allclose(pts[0], 0) and np.isclose(np.linalg.norm(pts[1] - pts[0]), arm.p.L1)
        assert np.isclose(np.linalg.norm(pts[2] - pts[1]), arm.p.L2) and np.allclose(pts[2], arm.hand_np(q))
    assert len(sc.ellipses) == 4
    for k, e in zip([0, 3, 7, 10], sc.ellipses):
        c = arm.hand_np(mean[k, :2])
        S = arm.hand_covariance(mean[k, :2], cov[k][:2, :2])
        d = np.einsum("ni,ij,nj->n", e - c, np.linalg.inv(S), e - c)
        np.testing.assert_allclose(d, 4.0, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(sc.target - [0.0, 0.4], axis=1), 0.01)
    paths = np.tile(mean, (30, 1, 1))
    bs = batch_scene(arm, paths, max_paths=5)
    assert bs.endpoints.shape == (30, 2) and len(bs.paths) == 5


def test_closed_loop_reports_the_simulators_own_stalls():
    """real_time_factor 1: an interval in which the simulator's lateness behind wall-clock jumps
    (here its thread stands still for 60 ms inside one request) is a stall, and the request whose
    window it overlaps is a miss counted among deadline_misses_in_stalls; the other requests,
    answered at once, are not misses. With real_time_factor 0 no stalls are looked for (no such
    keys)."""
    plan = constant_plan(0.6, 30)
    sim = PlantSimulator(SimulatorConfig(trials=2, closed_loop=True, real_time_factor=1.0,
                                         replan_period=0.04, seed=3))
    replies = {}

    def send(i, k, y):
        if (i, k) == (1, 10):
            time.sleep(0.06)
        replies.setdefault(i, {})[k] = (plan.u[k:], time.monotonic())

    res = sim.run_closed_loop((1, 0), plan, send, lambda i, k, t: None, lambda i: replies.get(i, {}))
    s = res.summary
    assert s["replans"] == 2 * 14 and s["deadline_misses"] >= 1 and s["deadline_misses_in_stalls"] >= 1
    assert s["deadline_misses"] - s["deadline_misses_in_stalls"] == 0  # the others were in time
    st = s["simulator_stalls"]
    assert st["count"] >= 1 and 0.03 <= st["max_s"] <= 0.07  # 60 ms less the interval's slack
    fast = PlantSimulator(SimulatorConfig(trials=2, closed_loop=True, real_time_factor=0.0,
                                          replan_period=0.04, seed=3))
    out = fast.run_closed_loop((1, 0), plan, lambda i, k, y: None,
                               lambda i, k, t: plan.u[k:], lambda i: {}).summary
    assert "simulator_stalls" not in out and "deadline_misses_in_stalls" not in out


def test_heuns_weak_order_follows_the_noise():
    """Stepper.order (dt_bias's Richardson factor): 2 for Heun where the noise does not feed back
    on itself (the arm: noise on the velocities), 1 where it does (geometric Brownian motion), 1
    for Euler."""
    from sooc_ros.core import StochasticSystem
    from sooc_ros.models.stiffness1d import system as stiffness_system

    gbm = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: 0.3 * x + 0 * u,
                           dispersion=lambda x, u, t: 0.6 * x)
    assert Stepper(stiffness_system(0.5)).order == 2 and Stepper(gbm).order == 1
    assert Stepper(stiffness_system(0.5), scheme="euler").order == 1
