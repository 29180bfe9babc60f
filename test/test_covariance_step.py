"""The congruent and midpoint covariance steps (core.integrate.rk4_congruent, rk4_midpoint, issue
38 items 2 and 4): positive semidefinite by construction where RK4 on the Lyapunov equation is
not, converging to the exact covariance of a linear SDE (Van Loan's matrix exponential), and a
robot task whose RK4 variance cost was unbounded below planned to a positive cost."""
from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
import scipy.linalg as sl

from sooc_ros.core import InvalidProblem, Solver
from sooc_ros.core.covariance import unvech, vech
from sooc_ros.core.integrate import rk4, rk4_congruent, rk4_midpoint

STEPS = {"congruent": rk4_congruent, "midpoint": rk4_midpoint}

A = np.array([[0.0, 1.0], [-400.0, -4.0]])  # a stiff joint: 20 rad/s, lightly damped
HH = np.diag([0.0, 1.0])
P0 = np.diag([1e-4, 1e-3])
T = 0.5


def _exact(T_: float) -> np.ndarray:
    """P(T) of dx = A x dt + dW (cov HH), Van Loan's block exponential."""
    n = A.shape[0]
    E = sl.expm(np.block([[-A, HH], [np.zeros((n, n)), A.T]]) * T_)
    Phi = E[n:, n:].T
    return Phi @ P0 @ Phi.T + Phi @ E[:n, n:]


def _steps(which="congruent"):
    """(the congruent or midpoint step, RK4 step) as functions of (P, h)."""
    n = A.shape[0]
    m, P, h = ca.SX.sym("m", n), ca.SX.sym("P", n, n), ca.SX.sym("h")
    _, Pn, _ = STEPS[which](lambda mm, PP, tt: (ca.DM(A) @ mm, ca.DM(A), ca.DM(HH)), None, m, P, 0.0, h, 1)
    congruent = ca.Function("c", [P, h], [Pn])
    z = ca.SX.sym("z", n + 3)

    def ode(zz, tt):
        PP = unvech(zz[n:], n)
        return ca.vertcat(ca.DM(A) @ zz[:n], vech(A @ PP + PP @ A.T + HH))

    step = ca.Function("r", [z, h], [rk4(ode, z, 0.0, h, 1, n + 3)])
    return (lambda P_, h_: np.array(congruent(P_, h_))), \
        (lambda P_, h_: unvech(np.array(step(np.r_[0.0, 0.0, vech(P_)], h_)).ravel()[n:], n))


def _run(step, N):
    P = P0.copy()
    for _ in range(N):
        P = step(P, T / N)
    return P


@pytest.mark.parametrize("which,order,at40", [("congruent", 2.5, 3e-4), ("midpoint", 1.8, 3e-3)])
def test_the_covariance_step_converges_to_the_exact_covariance(which, order, at40):
    """Relative error against Van Loan's exact P(T) falls at the step's order: congruent >= 2.5
    (measured 2.6-3.4 for N = 20..320; within 3e-4 at N = 40, where RK4's is 3e-4 too), midpoint
    >= 1.8 (its noise integral is the midpoint rule's: second order globally)."""
    congruent, _ = _steps(which)
    Pe = _exact(T)
    err = [np.linalg.norm(_run(congruent, N) - Pe) / np.linalg.norm(Pe) for N in (40, 80, 160)]
    assert err[0] < at40
    assert err[0] / err[1] > 2 ** order and err[1] / err[2] > 2 ** order


@pytest.mark.parametrize("which", list(STEPS))
@pytest.mark.parametrize("N", [3, 4, 5])
def test_the_congruent_step_stays_psd_where_rk4_does_not(N, which):
    """h |A| = 2 .. 3.3: RK4's covariance is indefinite (the failure the step exists for), the
    congruent and midpoint ones positive definite."""
    congruent, rk4_step = _steps(which)
    assert np.linalg.eigvalsh(_run(rk4_step, N)).min() < 0
    assert np.linalg.eigvalsh(_run(congruent, N)).min() > 0


@pytest.mark.parametrize("which", list(STEPS))
def test_the_congruent_step_keeps_any_psd_covariance_psd(which):
    """Random A (any eigenvalues), a random rank-deficient PSD diffusion and covariance, long
    steps: P+ is PSD to rounding."""
    n = 4
    m, P, h = ca.SX.sym("m", n), ca.SX.sym("P", n, n), ca.SX.sym("h")
    Asym, Hsym = ca.SX.sym("A", n, n), ca.SX.sym("H", n, n)
    _, Pn, _ = STEPS[which](lambda mm, PP, tt: (Asym @ mm, Asym, Hsym), None, m, P, 0.0, h, 2)
    f = ca.Function("f", [P, Asym, Hsym, h], [Pn])
    rng = np.random.default_rng(3)
    for _ in range(50):
        Am = rng.normal(scale=rng.uniform(1, 50), size=(n, n))
        G = rng.normal(size=(n, 2))
        S = rng.normal(size=(n, 3))
        out = np.array(f(S @ S.T, Am, G @ G.T, rng.uniform(0.01, 1.0)))
        assert np.allclose(out, out.T, rtol=0, atol=1e-12 * np.abs(out).max())
        assert np.linalg.eigvalsh(0.5 * (out + out.T)).min() >= -1e-10 * np.abs(out).max()


def test_a_robot_task_rk4_made_unbounded_plans_to_a_positive_cost(tmp_path, monkeypatch):
    """The planar arm at sigma = 0.051 N m/sqrt(s), q_var = 619, +-2 N m, T = 1.16 s, N = 30 (found
    by a random search of tasks): with RK4's covariance step the solver drives the final
    covariance indefinite and the cost to about -2e6 (Ipopt 'succeeds'); with the congruent step,
    the urdf model's default, and with the midpoint one, the Riccati IPM converges to a positive
    cost and a PSD covariance."""
    pytest.importorskip("adam")
    from sooc_ros.models.files import config_dir
    from sooc_ros.models.tasks import load_task

    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path))
    spec = load_task(config_dir() / "planar2.yaml", {"N": 30, "q_var": 618.55, "sigma": 0.05138,
                                                     "tau_max": 2.0, "T": 1.1589})
    assert spec.problem.covariance_step == "congruent"
    for step in ("congruent", "midpoint"):
        plan = Solver(dataclasses.replace(spec.problem, covariance_step=step), **spec.solver, codegen=True).solve()
        assert plan.success and plan.meta["method"] == "riccati_ipm", (step, plan.status)
        assert plan.cost > 0 and plan.cost_terms["variance"] > 0
        assert min(np.linalg.eigvalsh(P).min() for P in plan.cov) >= -1e-12
    old = Solver(dataclasses.replace(spec.problem, covariance_step="rk4"), **spec.solver,
                 codegen=True).solve()
    assert old.cost < 0 and min(np.linalg.eigvalsh(P).min() for P in old.cov) < 0


def test_a_covariance_step_outside_the_choices_or_the_transcription_is_refused():
    from sooc_ros.models import stiffness1d

    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=10))
    with pytest.raises(InvalidProblem, match="covariance_step must be one of"):
        dataclasses.replace(pb, covariance_step="euler")
    with pytest.raises(InvalidProblem, match="needs the multiple_shooting transcription"):
        Solver(dataclasses.replace(pb, covariance_step="congruent"), transcription="collocation")
