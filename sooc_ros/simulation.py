"""ROS-free plant simulation behind the simulator node: command checks, batches, summaries.

The dynamics are the arm model's (the planner's definition, possibly with other parameters) and the
integration is the core's Monte Carlo engine, so a batch equals ``core.monte_carlo`` for the seed.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence

import numpy as np

from .core import Plan, monte_carlo
from .core import validation as V
from .core.montecarlo import EulerMaruyama, MonteCarloResult, steps_per_interval
from .models import arm6
from .models.tasks import load_arm
from .scene import BatchScene, batch_scene


FINE_LIMIT = 2 * 2**30  # bytes of every-step states a streamed batch may hold


@dataclass
class SimulatorConfig:
    """See config/simulator.yaml for meanings and units."""

    model_parameters: str = "arm6.yaml"
    sigma: tuple = (0.5, 0.5)
    noise_level: str = "acceleration"
    dt: float = 1e-3
    trials: int = 100
    seed: int = 0  # < 0: a fresh random seed per batch
    u_min: float = 0.0
    u_max: float = 1.0
    use_plan_initial_state: bool = True
    initial_state: tuple = (0.0625, 2.5347, 0.0, 0.0)
    initial_covariance: tuple = (0.0,) * 16
    hit_radius: float = 0.01

    def validate(self) -> None:
        V.positive(self.dt, "dt")
        if self.dt > 0.1:
            raise ValueError(f"dt must be <= 0.1 s, got {self.dt}")
        V.positive_int(self.trials, "trials")
        if self.trials < 2:
            raise ValueError(f"trials must be >= 2, got {self.trials}")
        if self.u_min > self.u_max:
            raise ValueError(f"u_min ({self.u_min}) exceeds u_max ({self.u_max})")
        V.as_vector(self.initial_state, 4, "initial_state")
        V.as_covariance(np.reshape(np.asarray(self.initial_covariance, float), (4, 4)) if
                        len(self.initial_covariance) == 16 else self.initial_covariance, 4,
                        "initial_covariance")
        V.positive(self.hit_radius, "hit_radius")


@dataclass
class PlanMessageSet:
    """The three plan messages of one request, as arrays; None until received."""

    stamp: tuple
    muscle_names: Optional[Sequence[str]] = None
    t_u: Optional[np.ndarray] = None
    u: Optional[np.ndarray] = None
    joint_names: Optional[Sequence[str]] = None
    t_m: Optional[np.ndarray] = None
    q: Optional[np.ndarray] = None
    dq: Optional[np.ndarray] = None
    cov: Optional[np.ndarray] = None

    def complete(self, need_prediction: bool = True) -> bool:
        return self.u is not None and (not need_prediction or (self.q is not None and self.cov is not None))


@dataclass
class BatchResult:
    stamp: tuple
    plan: Plan
    mc: MonteCarloResult
    summary: dict = field(default_factory=dict)
    scene: Optional[BatchScene] = None  # end points and first paths, for simulated/markers


class PlantSimulator:
    """Checks plan messages and runs batches of trials on the (possibly mismatched) model."""

    def __init__(self, config: SimulatorConfig) -> None:
        config.validate()
        self.config = config
        self.arm = load_arm(config.model_parameters, sigma=config.sigma,
                            noise_level=config.noise_level)
        self.system = self.arm.system()
        self.stepper = EulerMaruyama(self.system)  # its compiled kernels serve every batch

    def check_commands(self, pm: PlanMessageSet) -> tuple[np.ndarray, np.ndarray]:
        """(t (K,), U (K, 6) in the model's muscle order) or ValueError naming the problem."""
        muscles = list(self.arm.p.muscle_names)
        names = list(pm.muscle_names or [])
        if sorted(names) != sorted(muscles) or len(set(names)) != len(names):
            unknown = sorted(set(names) - set(muscles))
            raise ValueError(f"muscle_commands.joint_names must be the model's muscles {muscles}"
                             + (f"; unknown: {V.summary(unknown)}" if unknown else f", got {V.summary(names)}"))
        t, U = np.asarray(pm.t_u, float), np.asarray(pm.u, float)
        if U.ndim != 2 or U.shape[0] < 2:
            raise ValueError(f"muscle_commands needs at least 2 points (got {U.shape[0] if U.ndim else 0})")
        if not np.all(np.isfinite(U)):
            raise ValueError("muscle_commands positions contain NaN or inf")
        if not np.all(np.isfinite(t)) or t[0] < 0:
            raise ValueError(f"muscle_commands time_from_start must be finite and >= 0, first is {t[0]}")
        if abs(t[0]) > 1e-9:
            raise ValueError(f"muscle_commands must start at time_from_start 0, got {t[0]}")
        if np.any(np.diff(t) <= 0):
            k = int(np.flatnonzero(np.diff(t) <= 0)[0])
            raise ValueError(f"muscle_commands time_from_start must increase: point {k + 1} "
                             f"({t[k + 1]:.6f} s) is not after point {k} ({t[k]:.6f} s)")
        U = U[:, [names.index(mu) for mu in muscles]]
        lo, hi = self.config.u_min, self.config.u_max
        bad = np.argwhere((U < lo - 1e-9) | (U > hi + 1e-9))
        if bad.size:
            k, j = bad[0]
            raise ValueError(f"muscle_commands activation {muscles[j]} = {U[k, j]:.4g} at point {k} "
                             f"is outside the model's bounds [{lo}, {hi}]")
        return t, U

    def plan_from_messages(self, pm: PlanMessageSet) -> Plan:
        """A Plan built from the messages, or ValueError naming the problem."""
        t, U = self.check_commands(pm)
        N = U.shape[0] - 1  # the last point marks T
        n = 4
        have_prediction = pm.q is not None and pm.cov is not None
        if self.config.use_plan_initial_state and not have_prediction:
            raise ValueError("use_plan_initial_state is on but predicted_mean/covariance are missing")
        if have_prediction:
            mean, cov = self._prediction(pm, t, N)
        if not self.config.use_plan_initial_state:
            m0 = V.as_vector(self.config.initial_state, n, "initial_state")
            P0 = np.reshape(np.asarray(self.config.initial_covariance, float), (n, n))
            if not have_prediction:  # nothing to compare with: the prediction is the start held
                mean, cov = np.tile(m0, (N + 1, 1)), np.tile(P0, (N + 1, 1, 1))
            mean[0], cov[0] = m0, P0  # trials start from the configured N(m0, P0)
        return Plan(t=t, u=U[:-1], mean=mean, cov=cov, cost=float("nan"), cost_terms={},
                    success=True, status="from messages", iterations=0, solve_time=0.0,
                    state_names=tuple(self.system.state_names),
                    control_names=tuple(self.system.control_names))

    def check_mean(self, joint_names, q, dq) -> np.ndarray:
        """predicted_mean as (K, 4) in the model's joint order, or ValueError naming the problem."""
        joints = list(self.arm.p.joint_names)
        names = list(joint_names or [])
        if sorted(names) != sorted(joints) or len(set(names)) != len(names):
            raise ValueError(f"predicted_mean.joint_names must be {joints}, got {V.summary(names)}")
        q, dq = np.asarray(q, float), np.asarray(dq, float)
        if q.ndim != 2 or q.shape[0] < 2 or q.shape[1:] != (2,) or dq.shape != q.shape:
            raise ValueError(f"predicted_mean needs >= 2 points with 2 positions and 2 velocities, "
                             f"got {q.shape} / {dq.shape}")
        order = [names.index(j) for j in joints]
        mean = np.hstack([q[:, order], dq[:, order]])
        if not np.all(np.isfinite(mean)):
            raise ValueError("predicted_mean contains NaN or inf")
        return mean

    def check_cov(self, cov) -> np.ndarray:
        """predicted_covariance (K, 4, 4): finite, a valid covariance at t = 0."""
        cov = np.asarray(cov, float)
        if cov.ndim != 3 or cov.shape[0] < 2 or cov.shape[1:] != (4, 4):
            raise ValueError(f"predicted_covariance must be Kx4x4 with K >= 2, got {cov.shape}")
        if not np.all(np.isfinite(cov)):
            raise ValueError("predicted_covariance contains NaN or inf")
        V.as_covariance(cov[0], 4, "predicted_covariance[t=0]")
        return cov.copy()

    def _prediction(self, pm: PlanMessageSet, t: np.ndarray, N: int):
        mean, cov = self.check_mean(pm.joint_names, pm.q, pm.dq), self.check_cov(pm.cov)
        if mean.shape[0] != N + 1 or cov.shape[0] != N + 1:
            raise ValueError(f"predicted_mean / predicted_covariance have {mean.shape[0]} / {cov.shape[0]} "
                             f"points, muscle_commands {N + 1}")
        if pm.t_m is not None and (len(pm.t_m) != len(t) or not np.allclose(pm.t_m, t, atol=1e-6)):
            raise ValueError("predicted_mean times differ from muscle_commands times")
        return mean, cov

    def check_stream_size(self, plan: Plan) -> None:
        """ValueError if the every-step stream of this plan would not fit in memory (FINE_LIMIT)."""
        steps = sum(steps_per_interval(h, self.config.dt) for h in np.diff(plan.t))
        size = self.config.trials * (steps + 1) * self.system.n * 8
        if size > FINE_LIMIT:
            raise ValueError(f"publish_stream: {self.config.trials} trials x {steps} steps (dt = "
                             f"{self.config.dt:g} s) would hold {size / 2**30:.1f} GiB of states, "
                             f"more than {FINE_LIMIT / 2**30:.0f} GiB; raise dt or lower trials")

    def run(self, stamp: tuple, plan: Plan, fine: bool = False, progress=None,
            cancelled=None) -> BatchResult:
        """One batch; ``cancelled()`` is asked as it goes (core.montecarlo.Cancelled is raised)."""
        cfg = self.config
        seed = None if cfg.seed < 0 else int(cfg.seed)
        if fine:
            self.check_stream_size(plan)
        mc = monte_carlo(self.system, plan, samples=cfg.trials, dt=cfg.dt, seed=seed,
                         fine=fine, progress=progress, stepper=self.stepper, cancelled=cancelled)
        return BatchResult(stamp, plan, mc, self.summarize(plan, mc, seed), batch_scene(self.arm, mc.paths))

    def summarize(self, plan: Plan, mc: MonteCarloResult, seed) -> dict:
        target = self.arm.hand_np(plan.mean[-1, :2])
        return {
            "trials": mc.samples, "dt": mc.dt, "seed": -1 if seed is None else seed,
            **arm6.endpoint_stats(self.arm, mc.paths[:, -1], target, self.config.hit_radius),
            "endpoint_std_pred_m": arm6.endpoint_std_pred(self.arm, plan.mean[-1], plan.cov[-1]).tolist(),
            "cov_rel_error_final": mc.final_cov_rel_error, "cov_rel_error_max": mc.cov_rel_error,
            "mean_error": mc.mean_error,
            "cocontraction_index": arm6.cocontraction_index(plan.u),
        }
