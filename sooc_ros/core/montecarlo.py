"""Monte Carlo of the original (Ito) SDE under a plan's open-loop controls: stochastic Heun (weak
order 2 where the noise does not feed back on itself, (dG/dx) G = 0, as in every model with noise on
the velocities or constant noise) or Euler-Maruyama (weak order 1)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Callable, Optional

import casadi as ca
import numpy as np

from .errors import CompileError, InvalidProblem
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
    dt_bias: Optional[dict] = None  # measure_dt_bias: the run's time-step bias at T (dt_bias)


class Cancelled(Exception):
    """Raised by simulate / monte_carlo when their ``cancelled()`` callable returns True."""


# the schemes of Stepper and their weak orders (the bias of a mean falls as dt**order; Heun's is 1
# where (dG/dx) G != 0, Stepper.order): dt_bias's Richardson factor
SCHEMES = {"heun": 2, "euler": 1}


def stratonovich_drift(system: StochasticSystem, x, u, t, p):
    """The drift of the Ito SDE written in Stratonovich form, f - 1/2 sum_j (dG_j/dx) G_j (G_j: G's
    columns), as an SX expression; f itself where the correction is structurally zero."""
    f = system.f_p(x, u, t, p)
    G = system.G_p(x, u, t, p)
    corr = _ito_correction(G, x, system)
    return f - 0.5 * corr if corr is not None else f


def _ito_correction(G, x, system: StochasticSystem):
    """sum_j (dG_j/dx) G_j as SX, or None where it is structurally zero (the noise does not feed
    back on itself: Heun's weak order is then 2, else 1)."""
    corr = ca.SX.zeros(system.n, 1)
    for j in range(system.k):
        corr += ca.mtimes(ca.jacobian(G[:, j], x), G[:, j])
    return corr if any(not corr[i].is_zero() for i in range(system.n)) else None


class Stepper:
    """A vectorised SDE integrator, compiled once per system whatever the step count or samples.

    ``heun`` (the default): stochastic Heun on the Stratonovich form of the Ito SDE (drift
    f~ = stratonovich_drift), u held:
    x~ = x + f~(x) d + G(x) dW,  x+ = x + (f~(x) + f~(x~)) d / 2 + (G(x) + G(x~)) dW / 2,
    dW = sqrt(d) xi. It converges to the Ito solution; its weak order is 2 for additive noise and
    where (dG/dx) G = 0 (noise on the velocities of a mechanical system, G depending on positions
    and controls), else 1. ``euler``: Euler-Maruyama, x+ = x + f(x) d + G(x) dW (weak order 1).
    The kernels are the system's own CasADi expressions for STEP_BLOCKS consecutive steps (8, and
    1 for the rest), mapped over SAMPLE_BLOCKS samples (256, and 16 for the rest, padded); an
    interval of any length is a loop of kernel calls, so the compiled code does not grow with
    h / dt (before, one interval was unrolled: 1,000 steps took a 27.9 s compile and 1.25 GB of
    compiler memory). Kernels are compiled to C when a compiler is there (cached on disk, called
    through ctypes on numpy memory), else evaluated by CasADi's virtual machine.
    """

    STEP_BLOCKS = (8, 1)
    SAMPLE_BLOCKS = (256, 16)

    def __init__(self, system: StochasticSystem, compiled: Optional[bool] = None,
                 scheme: str = "heun") -> None:
        if scheme not in SCHEMES:
            raise InvalidProblem(f"scheme must be one of {tuple(SCHEMES)}, got {scheme!r}")
        self.system = system
        self.scheme = scheme
        # the weak order dt_bias extrapolates with: Heun's is 1 where the noise feeds back on itself
        self.order = SCHEMES[scheme]
        if scheme == "heun":
            x = ca.SX.sym("x", system.n)
            G = system.G_p(x, ca.SX.sym("u", system.m), ca.SX.sym("t"), ca.SX.sym("p", int(system.default_parameter_vector().size)))
            self.order = 2 if _ito_correction(G, x, system) is None else 1
        if compiled is None:
            from .codegen import compiler

            compiled = compiler() is not None and os.environ.get("SOOC_NO_CODEGEN", "") == ""
        self.compiled = compiled
        self._kernels: dict = {}
        # the parameter values every kernel reads (one array: set_parameters updates it in place)
        self._p = np.array(system.default_parameter_vector(), float)

    def set_parameters(self, values: np.ndarray) -> None:
        """New values of the system's parameters (``system.parameter_layout`` order) for later
        batches; the kernels are not rebuilt."""
        values = np.asarray(values, float).reshape(-1)
        if values.shape != self._p.shape or not np.all(np.isfinite(values)):
            raise InvalidProblem(f"system parameters must be {self._p.size} finite numbers")
        self._p[:] = values

    def prepare(self, per_sample: bool = False) -> None:
        """Build (compile, or load from the cache) every kernel now: no later batch compiles
        (per_sample: those of a feedback law's controls)."""
        for K in self.STEP_BLOCKS:
            for B in self.SAMPLE_BLOCKS:
                self._kernel(K, B, per_sample)

    def _kernel(self, K: int, B: int, per_sample: bool = False):
        """(call, buffers) of K steps on B samples; buffers: x, u, t0, d, xi in and x_end, x_all
        out; per_sample: u is (B, m), each sample's own (a feedback law), else (m,), shared."""
        if (K, B, per_sample) in self._kernels:
            return self._kernels[(K, B, per_sample)]
        sysm = self.system
        x0, u = ca.SX.sym("x", sysm.n), ca.SX.sym("u", sysm.m)
        t0, d = ca.SX.sym("t0"), ca.SX.sym("d")
        xi = ca.SX.sym("xi", sysm.k * K)
        pv = self._p
        p = ca.SX.sym("p", pv.size)  # the system's parameters (noise magnitudes): an input, so a
        x, xs = x0, []               # new value compiles nothing
        if self.scheme == "heun":
            xa, ua, ta = ca.SX.sym("x", sysm.n), ca.SX.sym("u", sysm.m), ca.SX.sym("t")
            fs = ca.Function("fs", [xa, ua, ta, p], [stratonovich_drift(sysm, xa, ua, ta, p)])
        for j in range(K):
            t = t0 + j * d
            dW = xi[j * sysm.k:(j + 1) * sysm.k] * ca.sqrt(d)
            if self.scheme == "heun":
                f1, G1 = fs(x, u, t, p), sysm.G_p(x, u, t, p)
                xp = x + f1 * d + G1 @ dW
                x = x + (f1 + fs(xp, u, t + d, p)) * (d / 2) + (G1 + sysm.G_p(xp, u, t + d, p)) @ dW / 2
            else:
                x = x + sysm.f_p(x, u, t, p) * d + sysm.G_p(x, u, t, p) @ dW
            xs.append(x)
        tag = f"{self.scheme}_{sysm.name}_k{K}"
        one = ca.Function(tag, [x0, u, t0, d, xi, p], [x, ca.vertcat(*xs)])
        mapped = one.map(f"{tag}_b{B}" + ("_fb" if per_sample else ""), "serial", B,
                         [2, 3, 5] if per_sample else [1, 2, 3, 5], [])
        n, k = sysm.n, sysm.k
        buf = {"x": np.zeros((B, n)), "u": np.zeros((B, sysm.m) if per_sample else sysm.m),
               "t0": np.zeros(1), "d": np.zeros(1),
               "xi": np.zeros((B, K, k)), "p": pv, "end": np.zeros((B, n)), "all": np.zeros((B, K, n))}
        ins, outs = [buf[a] for a in ("x", "u", "t0", "d", "xi", "p")], [buf["end"], buf["all"]]
        call = None
        if self.compiled:
            try:
                from .fastcall import CompiledFunction

                call = CompiledFunction(mapped).bind(ins, outs)
            except (CompileError, OSError) as exc:  # no working compiler: the VM still works
                import warnings

                warnings.warn(f"Monte Carlo without compiled code: {exc}")
        if call is None:
            def call() -> None:  # C-order (B, n) memory is the column-major (n, B) CasADi reads
                end, allx = mapped(buf["x"].T, buf["u"].T, buf["t0"][0], buf["d"][0],
                                   buf["xi"].reshape(B, -1).T, buf["p"])
                buf["end"][:] = np.asarray(end).T
                buf["all"][:] = np.asarray(allx).T.reshape(B, K, n)
        self._kernels[(K, B, per_sample)] = (call, buf)
        return self._kernels[(K, B, per_sample)]

    def interval(self, X: np.ndarray, u: np.ndarray, t0: float, d: float, Xi: np.ndarray,
                 fine: bool = False, cancelled: Optional[Callable[[], bool]] = None):
        """X (S, n) at t0 -> (X after Xi.shape[1] steps of size d (S, n), states after each step
        (S, steps, n) or None). u: (m,), held for every sample, or (S, m), each sample's own.
        Xi (S, steps, k): standard normals. ``cancelled()`` is asked before each block of
        samples (Cancelled is raised)."""
        S, steps = Xi.shape[0], Xi.shape[1]
        n = self.system.n
        per_sample = np.ndim(u) == 2
        if not any(key[2] == per_sample for key in self._kernels):
            self.prepare(per_sample)  # all at once: a later batch of another size or step count compiles nothing
        out = np.empty((S, n))
        out_all = np.empty((S, steps, n)) if fine else None
        s = 0
        while s < S:
            if cancelled is not None and cancelled():
                raise Cancelled("simulation cancelled")
            B = next((b for b in self.SAMPLE_BLOCKS if S - s >= b), self.SAMPLE_BLOCKS[-1])
            b = min(B, S - s)
            x = np.empty((B, n))
            x[:b] = X[s:s + b]
            x[b:] = X[s]  # padding: finite values, results dropped
            j = 0
            while j < steps:
                K = next(kk for kk in self.STEP_BLOCKS if steps - j >= kk)
                call, buf = self._kernel(K, B, per_sample)
                buf["x"][:] = x
                if per_sample:
                    buf["u"][:b] = u[s:s + b]
                    buf["u"][b:] = u[s]
                else:
                    buf["u"][:] = u
                buf["t0"][0], buf["d"][0] = t0 + j * d, d
                buf["xi"][:b] = Xi[s:s + b, j:j + K]
                buf["xi"][b:] = 0.0
                call()
                x[:] = buf["end"]
                if fine:
                    out_all[s:s + b, j:j + K] = buf["all"][:b]
                j += K
            out[s:s + b] = x[:b]
            s += b
        return out, out_all


NOISE_CHUNK = 1024  # steps of noise drawn at once: memory stays bounded for any h / dt


def steps_per_interval(h: float, dt: float) -> int:
    """Steps on an interval of length h with step bound dt: ceil(h / dt), >= 1."""
    return max(1, int(np.ceil(h / dt - 1e-9)))


def simulate(system: StochasticSystem, t_grid: np.ndarray, u: np.ndarray, x0: np.ndarray,
             dt: float = 1e-3, rng: Optional[np.random.Generator] = None,
             progress: Optional[Callable[[int, int], None]] = None,
             stepper: Optional[Stepper] = None, fine: bool = False,
             cancelled: Optional[Callable[[], bool]] = None,
             feedback: Optional[Callable[[int, np.ndarray], np.ndarray]] = None,
             halved: Optional[list] = None):
    """Integrate S samples from x0 (S, n) with piecewise-constant u (N, m) held on each interval.

    halved: a list that receives the same samples integrated with half the step on the same
    Brownian paths (states on t_grid, (S, N+1, n)): each step's normal ξ is split into the two
    half-steps' (ξ + η)/√2 and (ξ − η)/√2, η from a generator of its own, so the paths returned
    are the ones without ``halved`` for the same rng, and the difference of the two runs measures
    the step's bias with a small variance (see dt_bias).

    feedback(k, X (S, n)) -> the samples' controls (S, m) on interval k from their states at
    t_k (a feedback law, e.g. core.feedback.FeedbackLaw.controls); None: u for every sample.

    Each interval [t_k, t_k+1) is split into ceil(h/dt) equal steps of the stepper's scheme (Stepper, heun by default), so dt is an upper bound
    and the grid nodes are hit exactly; the noise of an interval is drawn NOISE_CHUNK steps at a
    time (S, chunk, k). Returns states on t_grid, shape (S, N+1, n); with ``fine`` also (t_fine
    (K,), states at every step (S, K, n)). ``cancelled()`` is asked before every block of
    samples of every chunk; when it returns True, Cancelled is raised.
    """
    rng = rng if rng is not None else np.random.default_rng()
    S, n = x0.shape
    N = u.shape[0]
    stepper = stepper if stepper is not None and stepper.system is system else Stepper(system)
    X = np.array(x0, dtype=float)
    out = np.empty((S, N + 1, n))
    out[:, 0] = x0
    fine_t, fine_x = [np.array([float(t_grid[0])])], [X[:, None, :].copy()]
    if halved is not None:
        if fine:
            raise InvalidProblem("simulate: halved and fine are exclusive")
        eta_rng = np.random.default_rng(rng.bit_generator.seed_seq.spawn(1)[0])
        Xh = X.copy()
        out_h = np.empty((S, N + 1, n))
        out_h[:, 0] = x0
    for kk in range(N):
        h = t_grid[kk + 1] - t_grid[kk]
        steps = steps_per_interval(h, dt)
        d = h / steps
        uk = u[kk] if feedback is None else np.asarray(feedback(kk, X), float).reshape(S, system.m)
        if halved is not None:
            uh = u[kk] if feedback is None else np.asarray(feedback(kk, Xh), float).reshape(S, system.m)
        for j0 in range(0, steps, NOISE_CHUNK):
            c = min(NOISE_CHUNK, steps - j0)
            Xi = rng.standard_normal((S, c, system.k))
            X, X_all = stepper.interval(X, uk, float(t_grid[kk]) + j0 * d, d, Xi, fine, cancelled)
            if halved is not None:
                eta = eta_rng.standard_normal(Xi.shape)
                Xi_h = np.empty((S, 2 * c, system.k))
                Xi_h[:, 0::2], Xi_h[:, 1::2] = (Xi + eta) / np.sqrt(2.0), (Xi - eta) / np.sqrt(2.0)
                Xh, _ = stepper.interval(Xh, uh, float(t_grid[kk]) + j0 * d, d / 2, Xi_h, False, cancelled)
            if fine:
                fine_x.append(X_all)
        if halved is not None:
            out_h[:, kk + 1] = Xh
        if fine:
            fine_t.append(t_grid[kk] + d * np.arange(1, steps + 1))
        out[:, kk + 1] = X
        if progress is not None:
            progress(kk + 1, N)
    if halved is not None:
        halved.append(out_h)
    if fine:
        ft = np.concatenate(fine_t)
        ft[-1] = float(t_grid[-1])
        return out, ft, np.concatenate(fine_x, axis=1)
    return out


def dt_bias(paths: np.ndarray, halved: np.ndarray, order: int = 1) -> dict:
    """The time step's bias of a Monte Carlo run at T, from the same samples on half the step
    (simulate's halved): for a scheme of weak order p the run's bias is about 1 / (1 - 2**-p) times
    the difference of the two (Richardson: twice it for Euler-Maruyama, 4/3 for Heun). mean (n,), its standard error mean_se (the
    paired samples'), std (n,) (the std's bias), and mean_in_se: |mean bias| over the run's own
    standard error of the mean, per state (Monte Carlo converged to its SE when below 1)."""
    a, b = paths[:, -1], halved[:, -1]
    S = a.shape[0]
    factor = 1.0 / (1.0 - 2.0 ** -order)
    diff = factor * (a - b)
    bias = diff.mean(axis=0)
    se = diff.std(axis=0, ddof=1) / np.sqrt(S)
    own = a.std(axis=0, ddof=1) / np.sqrt(S)
    with np.errstate(divide="ignore", invalid="ignore"):
        in_se = np.where(own > 0, np.abs(bias) / own, 0.0)
    return {"mean": bias.tolist(), "mean_se": se.tolist(),
            "std": (factor * (a.std(axis=0, ddof=1) - b.std(axis=0, ddof=1))).tolist(),
            "mean_in_se": in_se.tolist(), "max_mean_in_se": float(np.max(in_se)) if in_se.size else 0.0}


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
                fine: bool = False, stepper: Optional[Stepper] = None,
                cancelled: Optional[Callable[[], bool]] = None,
                feedback: Optional[Callable[[int, np.ndarray], np.ndarray]] = None,
                predicted_cov: Optional[np.ndarray] = None, measure_dt_bias: bool = False,
                scheme: str = "heun") -> MonteCarloResult:
    """Run the SDE under plan.u from x0 ~ N(plan.mean[0], plan.cov[0]) (or the given x0 (S, n)).

    ``fine`` keeps the states at every step too (fine_t, fine_paths); a
    ``stepper`` built for the system is reused (its compiled kernels); see simulate for
    ``cancelled`` and ``feedback`` (a feedback law instead of plan.u); the errors are against
    ``predicted_cov`` where given (a closed loop's), else plan.cov. measure_dt_bias: the same
    samples also on half the step (the same Brownian paths; about 3x the work), and the run's
    dt bias at T in ``dt_bias`` (see dt_bias); the paths are those of dt either way. scheme: the
    integrator's (Stepper) where no ``stepper`` is given, else the stepper's own."""
    if samples < 2:
        raise InvalidProblem(f"samples must be >= 2, got {samples}")
    if not (dt > 0 and np.isfinite(dt)):
        raise InvalidProblem(f"dt must be finite and > 0, got {dt}")
    rng = np.random.default_rng(seed)
    if stepper is None or stepper.system is not system:
        stepper = Stepper(system, scheme=scheme)
    if x0 is None:
        x0 = draw_initial_states(plan.mean[0], plan.cov[0], samples, rng)
    fine_t = fine_paths = None
    halved = [] if measure_dt_bias else None
    kw = dict(stepper=stepper, cancelled=cancelled, feedback=feedback, halved=halved)
    if fine and measure_dt_bias:
        raise InvalidProblem("monte_carlo: fine and measure_dt_bias are exclusive")
    if fine:
        paths, fine_t, fine_paths = simulate(system, plan.t, plan.u, x0, dt, rng, progress, fine=True, **kw)
    else:
        paths = simulate(system, plan.t, plan.u, x0, dt, rng, progress, **kw)
    mean, cov = sample_statistics(paths)
    me, rel, final = compare(plan.mean, plan.cov if predicted_cov is None else predicted_cov, mean, cov)
    return MonteCarloResult(t=plan.t, paths=paths, mean=mean, cov=cov, mean_error=me,
                            cov_rel_error=rel, final_cov_rel_error=final, samples=samples,
                            dt=dt, seed=seed, fine_t=fine_t, fine_paths=fine_paths,
                            dt_bias=dt_bias(paths, halved[0], stepper.order) if halved else None)


def draw_initial_states(m0: np.ndarray, P0: np.ndarray, samples: int,
                        rng: np.random.Generator) -> np.ndarray:
    """S draws of N(m0, P0), shape (S, n); P0 may be singular (uses an eigen-factor)."""
    w, V = np.linalg.eigh(0.5 * (P0 + P0.T))
    L = V * np.sqrt(np.clip(w, 0.0, None))
    return m0 + rng.standard_normal((samples, m0.shape[0])) @ L.T
