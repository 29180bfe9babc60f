"""Monte Carlo of the original SDE under a plan's open-loop controls (Euler-Maruyama)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import casadi as ca
import numpy as np

from .plan import Plan
from .system import StochasticSystem


@dataclass
class MonteCarloResult:
    """Sample paths on the plan grid and their statistics.

    paths (S, N+1, n); mean (N+1, n); cov (N+1, n, n) (unbiased); t (N+1,).
    mean_error: max over t of |mc.mean - plan.mean| (inf-norm over states);
    cov_rel_error: max over t of ||mc.cov - plan.cov||_F / ||plan.cov||_F where ||plan.cov||_F > 0.
    """

    t: np.ndarray
    paths: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    mean_error: float
    cov_rel_error: float
    final_cov_rel_error: float
    samples: int
    dt: float
    seed: Optional[int]
    fine_t: Optional[np.ndarray] = None
    fine_paths: Optional[np.ndarray] = None


class EulerMaruyama:
    """Vectorised EM stepper built once per system: x + f dt + G sqrt(dt) xi, for S samples."""

    def __init__(self, system: StochasticSystem, samples: int) -> None:
        self.system = system
        self.samples = samples
        x = ca.SX.sym("x", system.n)
        u = ca.SX.sym("u", system.m)
        t = ca.SX.sym("t")
        dt = ca.SX.sym("dt")
        xi = ca.SX.sym("xi", system.k)
        step = x + system.f(x, u, t) * dt + system.G(x, u, t) @ xi * ca.sqrt(dt)
        self._step = ca.Function("em", [x, u, t, dt, xi], [step]).map(samples, "serial")

    def step(self, X: np.ndarray, u: np.ndarray, t: float, dt: float, Xi: np.ndarray) -> np.ndarray:
        """X (n, S) -> (n, S); u (m,) broadcast over samples; Xi (k, S) standard normals."""
        return np.asarray(self._step(X, u, t, dt, Xi))


def simulate(system: StochasticSystem, t_grid: np.ndarray, u: np.ndarray, x0: np.ndarray,
             dt: float = 1e-3, rng: Optional[np.random.Generator] = None,
             progress: Optional[Callable[[int, int], None]] = None,
             stepper: Optional[EulerMaruyama] = None, fine: bool = False):
    """Integrate S samples from x0 (S, n) with piecewise-constant u (N, m) held on each interval.

    Each interval [t_k, t_k+1) is split into ceil(h/dt) equal EM steps, so dt is an upper bound
    and the grid nodes are hit exactly. Returns states on t_grid, shape (S, N+1, n); with
    ``fine`` also (t_fine (K,), states at every EM step (S, K, n)).
    """
    rng = rng if rng is not None else np.random.default_rng()
    S, n = x0.shape
    N = u.shape[0]
    stepper = stepper if stepper is not None and stepper.samples == S else EulerMaruyama(system, S)
    X = np.array(x0.T, dtype=float)
    out = np.empty((S, N + 1, n))
    out[:, 0] = x0
    fine_t, fine_x = [float(t_grid[0])], [X.T.copy()] if fine else None
    for kk in range(N):
        h = t_grid[kk + 1] - t_grid[kk]
        steps = max(1, int(np.ceil(h / dt - 1e-9)))
        d = h / steps
        for j in range(steps):
            Xi = rng.standard_normal((system.k, S))
            X = stepper.step(X, u[kk], t_grid[kk] + j * d, d, Xi)
            if fine:
                fine_t.append(float(t_grid[kk] + (j + 1) * d))
                fine_x.append(X.T.copy())
        out[:, kk + 1] = X.T
        if progress is not None:
            progress(kk + 1, N)
    if fine:
        fine_t[-1] = float(t_grid[-1])
        return out, np.asarray(fine_t), np.stack(fine_x, axis=1)
    return out


def sample_statistics(paths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (N+1, n) and unbiased covariance (N+1, n, n) of paths (S, N+1, n)."""
    mean = paths.mean(axis=0)
    dev = paths - mean
    cov = np.einsum("sti,stj->tij", dev, dev) / max(1, paths.shape[0] - 1)
    return mean, cov


def compare(plan_mean: np.ndarray, plan_cov: np.ndarray, mean: np.ndarray, cov: np.ndarray):
    """(mean_error, cov_rel_error over time, cov_rel_error at T) as defined in MonteCarloResult."""
    mean_error = float(np.max(np.abs(mean - plan_mean)))
    num = np.linalg.norm(cov - plan_cov, axis=(1, 2))
    den = np.linalg.norm(plan_cov, axis=(1, 2))
    ok = den > 1e-12
    rel = float(np.max(num[ok] / den[ok])) if np.any(ok) else float("nan")
    final = float(num[-1] / den[-1]) if den[-1] > 1e-12 else float("nan")
    return mean_error, rel, final


def monte_carlo(system: StochasticSystem, plan: Plan, samples: int = 1000, dt: float = 1e-3,
                seed: Optional[int] = None, x0: Optional[np.ndarray] = None,
                progress: Optional[Callable[[int, int], None]] = None,
                fine: bool = False) -> MonteCarloResult:
    """Run the SDE under plan.u from x0 ~ N(plan.mean[0], plan.cov[0]) (or the given x0 (S, n)).

    ``fine`` keeps the states at every Euler-Maruyama step too (fine_t, fine_paths)."""
    if samples < 2:
        raise ValueError(f"samples must be >= 2, got {samples}")
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    rng = np.random.default_rng(seed)
    if x0 is None:
        x0 = draw_initial_states(plan.mean[0], plan.cov[0], samples, rng)
    fine_t = fine_paths = None
    if fine:
        paths, fine_t, fine_paths = simulate(system, plan.t, plan.u, x0, dt, rng, progress, fine=True)
    else:
        paths = simulate(system, plan.t, plan.u, x0, dt, rng, progress)
    mean, cov = sample_statistics(paths)
    me, rel, final = compare(plan.mean, plan.cov, mean, cov)
    return MonteCarloResult(t=plan.t, paths=paths, mean=mean, cov=cov, mean_error=me,
                            cov_rel_error=rel, final_cov_rel_error=final, samples=samples,
                            dt=dt, seed=seed, fine_t=fine_t, fine_paths=fine_paths)


def draw_initial_states(m0: np.ndarray, P0: np.ndarray, samples: int,
                        rng: np.random.Generator) -> np.ndarray:
    """S draws of N(m0, P0), shape (S, n); P0 may be singular (uses an eigen-factor)."""
    w, V = np.linalg.eigh(0.5 * (P0 + P0.T))
    L = V * np.sqrt(np.clip(w, 0.0, None))
    return m0 + rng.standard_normal((samples, m0.shape[0])) @ L.T
