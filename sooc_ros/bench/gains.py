"""Section gains: the feedback law of a plan (core.feedback) per plan, for the paper's arm and the
planar two-link arm at N = 60, and one step (predict and update) of re-planning's Kalman filter
(core.estimation) on the arm."""
from __future__ import annotations

import time

from .common import stat

TASKS = (("arm", "arm_reaching.yaml"), ("planar2", "planar2.yaml"))


def section_gains(args) -> dict:
    from ..core import Solver
    from ..core.feedback import FeedbackDesigner
    from ..models.tasks import load_task

    out = {}
    for name, path in TASKS:
        spec = load_task(path, {"N": args.N})
        plan = Solver(spec.problem, **spec.solver, codegen=not args.no_codegen).solve()
        t0 = time.perf_counter()
        designer = FeedbackDesigner(spec.problem, compiled=not args.no_codegen)
        designer.law(plan)  # builds (and compiles, or loads) the mapped linearisation
        first = time.perf_counter() - t0
        times = []
        for _ in range(max(5, 4 * args.repeats)):
            t0 = time.perf_counter()
            law = designer.law(plan)
            times.append(time.perf_counter() - t0)
        out[name] = {"N": plan.N, "first_law_s": first, "law_s": stat(times), "clip_risk": law.clip_risk(),
                     "compiled": designer.compiled}
    out["filter_step_s"] = _filter_step(args)
    return out


def _filter_step(args) -> dict:
    import numpy as np

    from ..core.estimation import KalmanFilter
    from ..core.transcription import KernelCache
    from ..models.tasks import load_task
    from ..replanning import ShrinkingHorizon

    spec = load_task("arm_reaching.yaml", {"N": args.N})
    ctrl = ShrinkingHorizon.of_spec(spec, measurement_cov=1e-4 * np.eye(spec.problem.system.n),
                                    cache=KernelCache(codegen=not args.no_codegen))
    plan = ctrl.plan(spec.problem.m0, P0=spec.problem.P0)
    times = []
    for _ in range(max(2, args.repeats)):
        kf = KalmanFilter(ctrl.predict, ctrl.measurement_cov, plan.mean[0], plan.cov[0])
        for k in range(plan.N):
            t0 = time.perf_counter()
            kf.predict(plan.u[k])
            kf.update(plan.mean[k + 1])
            times.append(time.perf_counter() - t0)
    return stat(times)
