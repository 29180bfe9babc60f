"""Section montecarlo: Monte Carlo sample-steps per second."""
from __future__ import annotations

import time

from .common import stat, peak_mb


def section_montecarlo(args) -> dict:
    from ..core import Solver, monte_carlo
    from ..core.montecarlo import Stepper
    from ..models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"N": 60})
    plan = Solver(spec.problem).solve()
    S = args.samples
    stepper = Stepper(spec.problem.system)  # compiled kernels kept, as the simulator does
    monte_carlo(spec.problem.system, plan, samples=S, dt=1e-3, seed=0, stepper=stepper)  # compile / warm up
    rates, times = [], []
    for r in range(args.repeats):
        t0 = time.perf_counter()
        monte_carlo(spec.problem.system, plan, samples=S, dt=1e-3, seed=r, stepper=stepper)
        dt = time.perf_counter() - t0
        times.append(dt)
        rates.append(S * 600 / dt)
    return {"samples": S, "steps": 600, "sample_steps_per_s": stat(rates), "seconds": stat(times),
            "peak_mb": peak_mb()}
