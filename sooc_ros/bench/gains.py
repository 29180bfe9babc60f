"""Section gains: the feedback law of a plan (core.feedback) per plan, for the paper's arm and the
planar two-link arm at N = 60."""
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
    return out
