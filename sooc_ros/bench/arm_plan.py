"""Section arm_plan: the arm's NLP build, cold solve and warm re-plan, against Ipopt on the same NLP
(the naive Opti baselines are section baselines)."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .common import stat, peak_mb


def _cold_and_warm(solver, repeats: int):
    """Cold solves from the default guess, then re-plans warm-started from the previous plan
    after the initial joint angles move by +-2 deg (alternating); the last list names each
    re-plan's method (newton / ipopt)."""
    cold, iters, plan = [], [], None
    for _ in range(repeats):
        plan = solver.solve()
        cold.append(plan.solve_time)
        iters.append(plan.iterations)
    warm, witers, prev = [], [], plan
    d = np.deg2rad(2.0)
    methods = []
    for i in range(2 * repeats):
        sgn = 1 if i % 2 == 0 else -1
        m0 = plan.mean[0] + sgn * np.array([d, -d, 0, 0])
        w = solver.solve(m0=m0, warm_start=prev)
        if not w.success:
            raise RuntimeError(f"warm re-plan failed: {w.status}")
        warm.append(w.solve_time)
        witers.append(w.iterations)
        methods.append(w.meta.get("method", "ipopt"))
        prev = w
    return cold, iters, warm, witers, plan, methods


RUNTIME_CHANGES = ({"N": 20}, {"N": 40}, {"N": 80}, {"N": 120}, {"N": 240}, {"T": 0.5},
                   {"T": 0.8}, {"q_var": 3e3}, {"q_var": 0.0}, {"alpha": 0.5},
                   {"sigma": (0.3, 0.3)}, {"u_max": 0.8})


def _runtime_changes(spec, solver, opts, cache: str) -> dict:
    """Time from a changed number of the task (N, T, weights, noise, bound) to the finished plan,
    around the kernels already built (what the planner node does on `ros2 param set`), and how
    many files the compile cache gained meanwhile (0: no compiler ran)."""
    import dataclasses

    from ..core import Solver
    from ..models.tasks import load_task

    files = len(list(Path(cache).glob("*.so")))
    times, ok = [], 0
    for change in RUNTIME_CHANGES:
        t0 = time.perf_counter()
        pb = load_task(spec.source, {**dataclasses.asdict(spec.task), **change}).problem  # one number changed
        plan = Solver(pb, **{k: v for k, v in opts.items() if k != "codegen"},
                      kernels=solver.kernels).solve()
        times.append(time.perf_counter() - t0)
        ok += bool(plan.success)
    return {"runtime_change_s": stat(times), "runtime_change_solved": ok,
            "runtime_change_count": len(RUNTIME_CHANGES),
            "runtime_change_new_cache_files": len(list(Path(cache).glob("*.so"))) - files}


def _tiered_first_plan(spec) -> dict:
    """The planner's first plan from an empty compile cache (PlanningService, tiered compile:
    -O0 kernels now, the optimised ones (codegen.DEFAULT_FLAGS) in the background): build, first plan, the background compile's wall
    time, and the cold solve with each."""
    from ..core.codegen import Background
    from ..planning import PlannerConfig, PlanningService, PlanRequest

    old = os.environ.get("SOOC_CACHE_DIR")
    os.environ["SOOC_CACHE_DIR"] = tempfile.mkdtemp(prefix="sooc_bench_tiered_")
    try:
        cfg = PlannerConfig(model=spec.model, task={k: getattr(spec.task, k) for k in ("N", "q_var")},
                            threads=1, warm_start=False)
        svc = PlanningService(cfg)
        q0 = svc.spec.problem.m0[list(svc.io.positions)]  # the task's start, at rest
        req = lambda: PlanRequest(names=svc.io.position_names, position=q0, velocity=[], covariance=None,  # noqa: E731
                                  target=None)
        t0 = time.perf_counter()
        svc.ensure_built()
        build = time.perf_counter() - t0
        fast = [svc.plan(req()).plan.solve_time for _ in range(3)]
        first = build + fast[0]
        Background.wait()
        background = time.perf_counter() - t0
        svc.configure(cfg)
        svc.ensure_built()  # the upgrade: the same NLP around the optimised kernels
        optimised = [svc.plan(req()).plan.solve_time for _ in range(3)]
    finally:
        if old is None:
            os.environ.pop("SOOC_CACHE_DIR")
        else:
            os.environ["SOOC_CACHE_DIR"] = old
    return {"build_cold_cache_s": build, "first_plan_cold_cache_s": first,
            "optimised_ready_s": background, "cold_solve_O0_s": stat(fast),
            "cold_solve_optimised_threads1_s": stat(optimised)}


def section_plan(args) -> dict:
    from ..core import Solver
    from ..models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"N": args.N, "q_var": 1e4})
    out = {"N": args.N, "codegen": not args.no_codegen, "solver_options": spec.solver}
    opts = {**spec.solver, "codegen": not args.no_codegen}  # the task file's solver settings
    cache = tempfile.mkdtemp(prefix="sooc_bench_cache_")
    old = os.environ.get("SOOC_CACHE_DIR")
    os.environ["SOOC_CACHE_DIR"] = cache  # first build pays the compile
    t0 = time.perf_counter()
    solver = Solver(spec.problem, **opts)
    first = time.perf_counter() - t0
    builds = [first]
    for _ in range(args.repeats - 1):  # later processes: the compiled library is cached
        t0 = time.perf_counter()
        Solver(spec.problem, **opts)
        builds.append(time.perf_counter() - t0)
    out["build_s"] = stat([first])
    out["build_cold_cache_optimised_s"] = first  # optimised at once (what `sooc plan` does)
    out["build_cached_s"] = stat(builds[1:] or builds)
    out["compile_s"] = solver.compile_time
    out.update(_tiered_first_plan(spec))  # build_cold_cache_s: the planner's first plan
    out.update(_runtime_changes(spec, solver, opts, cache))
    if old is None:
        os.environ.pop("SOOC_CACHE_DIR")
    else:
        os.environ["SOOC_CACHE_DIR"] = old
    cold, iters, warm, witers, plan, methods = _cold_and_warm(solver, args.repeats)
    out["cold_solve_s"] = stat(cold)
    out["iterations_cold"] = stat(iters)
    out["cost"] = plan.cost
    out["warm_solve_s"] = stat(warm)
    out["iterations_warm"] = stat(witers)
    out["warm_method"] = {m: methods.count(m) for m in set(methods)}
    # the same re-plans by warm-started Ipopt alone (Solver(newton=False)), for comparison
    ipopt_only = Solver(spec.problem, **opts, newton=False)
    _, _, warm_ip, witers_ip, _, _ = _cold_and_warm(ipopt_only, args.repeats)
    out["warm_solve_ipopt_s"] = stat(warm_ip)
    out["iterations_warm_ipopt"] = stat(witers_ip)
    # the task file's solver while another process keeps one core busy (a simulator, a recorder)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.2)
        coldb, _, warmb, _, _, _ = _cold_and_warm(solver, args.repeats)
    finally:
        hog.kill()
        hog.wait()
    out["cold_solve_busy_core_s"] = stat(coldb)
    out["warm_solve_busy_core_s"] = stat(warmb)
    # the same NLP evaluated serially (solver.threads = 1)
    t0 = time.perf_counter()
    solver1 = Solver(spec.problem, **{**opts, "threads": 1})
    out["build_threads1_s"] = time.perf_counter() - t0
    cold1, _, warm1, _, plan1, _ = _cold_and_warm(solver1, args.repeats)
    out["cold_solve_threads1_s"] = stat(cold1)
    out["warm_solve_threads1_s"] = stat(warm1)
    out["cost_threads1"] = plan1.cost
    # what the planner's solver.threads: 0 would choose here (cold solves timed)
    from ..core.transcription import fastest_threads

    chosen, timings = fastest_threads(spec.problem, solver.kernels, (1, 2),
                                      **{k: v for k, v in opts.items() if k not in ("codegen", "threads")})
    out["threads_measured_s"] = {str(k): v for k, v in timings.items()}
    out["threads_chosen"] = chosen.threads
    # the cold solve by Ipopt itself (Solver(ipm=False)): what the Riccati IPM replaces
    ipopt_cold = Solver(spec.problem, **opts, ipm=False)
    coldi, itersi, _, _, _, _ = _cold_and_warm(ipopt_cold, args.repeats)
    out["cold_solve_ipopt_s"] = stat(coldi)
    out["iterations_cold_ipopt"] = stat(itersi)
    out["cold_method"] = plan.meta.get("method", "ipopt")
    out["peak_mb"] = peak_mb()
    return out
