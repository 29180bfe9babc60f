"""Section robots: robots of the urdf model (models.robot) from their URDF.

Each robot's task file runs in three processes: 'first' on an empty compile cache (the first plan
as `sooc plan` makes it, the kernels compiled optimised at once: symbolic build, code generation
and compile included; the compiler's peak memory; the compiled libraries' size), 'tiered' on
another empty cache (the planner's first plan, PlanningService with its default tiered compile:
the kernels at -O0 first, the optimised ones in a background process, whose wall time from the
start is optimised_ready_s; not with --tiny) and 'warm' on the first one's cache (cold plans by the default methods and by Ipopt alone on
the same NLP, a warm re-plan 1 degree away, and ten random reachable targets: how many the
default method solves without falling back to Ipopt; for ROBOTS also fatrop's steady re-solve of
the problem written in CasADi Opti, bench.baselines, at the same tolerance, against our cold plan).
ROBOTS always; LARGE with --robots-all, each stopped after --robot-timeout s (reported as not
finished).
"""
from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .baselines import RemoteBaseline
from .common import peak_mb, stat

ROBOTS = ("planar2.yaml",)
LARGE = ("ur5.yaml", "panda.yaml")
FATROP_TIMEOUT = 300.0  # s a fatrop solve of a ROBOTS task may take before it is stopped


def _tiered_point(args) -> dict:
    """The planner's first plan for the task file args.robot on this process's (empty) cache, from
    the process's start of planning: PlannerConfig, PlanningService, build, plan of the task's
    start posture at rest."""
    from ..core.codegen import Background
    from ..planning import PlannerConfig, PlanningService, PlanRequest

    t0 = time.perf_counter()
    svc = PlanningService(PlannerConfig(model="urdf", task_file=args.robot))
    q0 = svc.spec.problem.m0[list(svc.io.positions)]
    svc.ensure_built()
    build = time.perf_counter() - t0
    plan = svc.plan(PlanRequest(names=svc.io.position_names, position=q0, velocity=[], covariance=None,
                                target=None)).plan
    out = {"tiered_build_s": build, "tiered_first_plan_s": time.perf_counter() - t0,
           "tiered_first_solve_s": plan.solve_time, "tiered_status": plan.status, "tiered_success": bool(plan.success),
           "tiered_method": plan.meta.get("method")}
    Background.wait()
    out["optimised_ready_s"] = time.perf_counter() - t0
    return out


def _robot_point(args) -> dict:
    from ..core import Solver
    from ..core.codegen import cache_dir
    from ..core.covariance import n_vech
    from ..models.tasks import load_task

    if args.robot_phase == "tiered":
        return _tiered_point(args)
    t0 = time.perf_counter()
    spec = load_task(args.robot)
    pb = spec.problem
    solver = Solver(pb, **{**spec.solver, "codegen": True})
    out = {"robot": args.robot, "n": pb.system.n, "nz": pb.system.n + n_vech(pb.system.n),
           "build_s": time.perf_counter() - t0, "methods": [m.name for m in solver.methods],
           "derivatives": solver.nlp.kernels.derivatives}
    if args.robot_phase == "first":
        plan = solver.solve()
        out.update(first_plan_s=time.perf_counter() - t0, status=plan.status, method=plan.meta.get("method"),
                   peak_mb=peak_mb(), generated_c_mb=solver.nlp.kernels.source_bytes / 1e6,
                   compiler_peak_mb=resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0,
                   libraries_mb=sum(p.stat().st_size for p in Path(cache_dir()).glob("*.so")) / 1e6)
        return out
    ip = Solver(pb, **{**spec.solver, "codegen": True, "methods": ["ipopt"]})
    cold, ipt, plan, ref = [], [], None, None
    for _ in range(max(1, args.repeats)):  # interleaved: both sides see the same machine
        plan = solver.solve()
        ref = ip.solve()
        cold.append(plan.solve_time)
        ipt.append(ref.solve_time)
    m0 = pb.m0.copy()
    m0[0] += np.pi / 180
    warm = []
    for _ in range(max(1, args.repeats)):
        w = solver.solve(m0=m0, warm_start=plan)
        warm.append(w.solve_time)
    dyn, nq = spec.context, spec.context.nq
    rng = np.random.default_rng(0)
    own = 0
    for _ in range(10):  # a reachable target: the end effector at a posture near the start
        q = pb.m0[:nq] + rng.uniform(-0.3, 0.3, nq)
        p = solver.solve(params={"target": dyn.hand(q)})
        own += int(p.success and p.meta.get("method") in ("riccati_ipm", "riccati_ipm_warm", "newton"))
    if args.robot in ROBOTS:  # fatrop on the problem written in Opti (its expanded SX is too large for LARGE)
        fat = RemoteBaseline(pb, "fatrop", FATROP_TIMEOUT)
        first, steady = fat.solve(), []
        for _ in range(max(1, args.repeats)):
            again = fat.solve()
            if again is not None:
                steady.append(again.seconds)
        fat.close()
        out.update(fatrop_status=first.status if first else f"no answer within {FATROP_TIMEOUT:g} s",
                   fatrop_iterations=first.iterations if first else None,
                   fatrop_cost_gap=abs(first.cost - plan.cost) / abs(plan.cost) if first else None,
                   fatrop_s=stat(steady) if steady else None,
                   fatrop_over_cold=float(np.median(steady) / np.median(cold)) if steady else None)
    out.update(cold_solve_s=stat(cold), method=plan.meta.get("method"), iterations=plan.iterations,
               ipopt_cold_s=stat(ipt), ipopt_iterations=ref.iterations,
               ipopt_over_cold=float(np.median(ipt) / np.median(cold)),
               cost_gap=abs(ref.cost - plan.cost) / abs(ref.cost),
               warm_replan_s=stat(warm), warm_method=w.meta.get("method"),
               own_method_targets=f"{own}/10", peak_mb=peak_mb())
    return out


def section_robots(args) -> dict:
    """See the module docstring."""
    robots = ROBOTS + (LARGE if getattr(args, "robots_all", False) else ())
    timeout = float(getattr(args, "robot_timeout", 900.0))
    out = {}
    for robot in robots:
        key = Path(robot).stem
        with tempfile.TemporaryDirectory(prefix="sooc_bench_robot_") as cache, \
                tempfile.TemporaryDirectory(prefix="sooc_bench_robot_tiered_") as cache_tiered:
            point = {}
            for phase in ("first", "warm") if args.tiny else ("first", "tiered", "warm"):
                cmd = [sys.executable, "-m", "sooc_ros.bench", "--section", "_robot_point", "--robot", robot,
                       "--robot-phase", phase, "--repeats", str(args.repeats)]
                proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                        env=dict(os.environ, SOOC_CACHE_DIR=cache_tiered if phase == "tiered" else cache))
                try:
                    stdout, stderr = proc.communicate(timeout=timeout)
                except subprocess.TimeoutExpired:
                    proc.terminate()  # SIGTERM: the compile stops its compilers (core.codegen)
                    try:
                        proc.communicate(timeout=30)
                    except subprocess.TimeoutExpired:
                        proc.kill()
                        proc.communicate()
                    point[f"{phase}_not_finished_after_s"] = timeout
                    if phase == "tiered":
                        continue  # the warm phase needs only the first one's cache
                    break
                if proc.returncode != 0:
                    raise RuntimeError(f"robot {robot} {phase}: {stderr[-2000:]}")
                res = json.loads(stdout.strip().splitlines()[-1])
                if phase == "first":
                    point.update({k: res[k] for k in ("n", "nz", "derivatives", "first_plan_s", "build_s",
                                                      "generated_c_mb", "compiler_peak_mb", "libraries_mb", "peak_mb", "status")})
                    point["first_build_s"] = point.pop("build_s")
                elif phase == "tiered":
                    point.update(res)
                else:
                    point.update({k: v for k, v in res.items() if k not in ("robot", "n", "nz", "build_s")})
        out.update({f"{key}_{k}": v for k, v in point.items()})
        print(f"[bench] robots {key}: {point}", file=sys.stderr, flush=True)
    return out
