"""Monte Carlo of the original SDE under a plan's open-loop controls (Euler-Maruyama)."""
from __future__ import annotations

import os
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
    """Vectorised Euler-Maruyama over S samples, built once per system and sample count.

    One call integrates a whole plan interval (``steps`` steps of size d with u held):
    x_{j+1} = x_j + f(x_j, u, t_j) d + G(x_j, u, t_j) sqrt(d) xi_j. The step function comes from the
    system's own CasADi expressions, mapped over samples and compiled to C when a compiler is there
    (called through ctypes on numpy memory), else evaluated by CasADi's virtual machine.
    """

    def __init__(self, system: StochasticSystem, samples: int, compiled: Optional[bool] = None) -> None:
        self.system = system
        self.samples = int(samples)
        if compiled is None:
            from .codegen import compiler

            compiled = compiler() is not None and os.environ.get("SOOC_NO_CODEGEN", "") == ""
        self.compiled = compiled
        self._fns: dict = {}

    def _function(self, steps: int):
        if steps in self._fns:
            return self._fns[steps]
        sysm = self.system
        x0 = ca.SX.sym("x", sysm.n)
        u = ca.SX.sym("u", sysm.m)
        t0 = ca.SX.sym("t0")
        d = ca.SX.sym("d")
        xi = ca.SX.sym("xi", sysm.k * steps)
        x, xs = x0, []
        for j in range(steps):
            t = t0 + j * d
            x = x + sysm.f(x, u, t) * d + sysm.G(x, u, t) @ xi[j * sysm.k:(j + 1) * sysm.k] * ca.sqrt(d)
            xs.append(x)
        one = ca.Function(f"em_{sysm.name}_{steps}", [x0, u, t0, d, xi], [x, ca.vertcat(*xs)])
        mapped = one.map(f"em_{sysm.name}_{steps}_x{self.samples}", "serial", self.samples, [1, 2, 3], [])
        fn = None
        if self.compiled:
            try:
                from .fastcall import CompiledFunction

                fn = CompiledFunction(mapped)
            except (RuntimeError, OSError) as exc:  # no working compiler: the VM still works
                import warnings

                warnings.warn(f"Monte Carlo without compiled code: {exc}")
        self._fns[steps] = (fn, mapped)
        return self._fns[steps]

    def interval(self, X: np.ndarray, u: np.ndarray, t0: float, d: float, Xi: np.ndarray,
                 fine: bool = False):
        """X (S, n) at t0 -> (X at t0 + steps*d (S, n), states after each step (S, steps, n) or None).

        Xi (S, steps, k): standard normals."""
        S, steps = Xi.shape[0], Xi.shape[1]
        fn, mapped = self._function(steps)
        n = self.system.n
        if fn is not None:
            # C-order (S, n) memory is the column-major (n, S) the mapped function reads
            out = np.empty((S, n))
            out_all = np.empty((S, steps, n))
            fn([np.ascontiguousarray(X, dtype=float), np.ascontiguousarray(u, dtype=float),
                np.array([t0], float), np.array([d], float), np.ascontiguousarray(Xi, dtype=float)],
               [out, out_all])
            return out, out_all
        end, allx = mapped(X.T, u, t0, d, Xi.reshape(S, -1).T)
        return np.asarray(end).T, (np.asarray(allx).T.reshape(S, steps, n) if fine else None)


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
    X = np.array(x0, dtype=float)
    out = np.empty((S, N + 1, n))
    out[:, 0] = x0
    fine_t, fine_x = [np.array([float(t_grid[0])])], [X[:, None, :].copy()]
    for kk in range(N):
        h = t_grid[kk + 1] - t_grid[kk]
        steps = max(1, int(np.ceil(h / dt - 1e-9)))
        d = h / steps
        Xi = rng.standard_normal((S, steps, system.k))
        X, X_all = stepper.interval(X, u[kk], float(t_grid[kk]), d, Xi, fine)
        if fine:
            fine_t.append(t_grid[kk] + d * np.arange(1, steps + 1))
            fine_x.append(X_all)
        out[:, kk + 1] = X
        if progress is not None:
            progress(kk + 1, N)
    if fine:
        ft = np.concatenate(fine_t)
        ft[-1] = float(t_grid[-1])
        return out, ft, np.concatenate(fine_x, axis=1)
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
