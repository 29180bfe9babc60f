"""`sooc demo`: plan the paper's reaching task and check the prediction by Monte Carlo."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def run_demo(args: argparse.Namespace) -> int:
    from .core import Solver, monte_carlo
    from .models import arm6
    from .models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"q_var": args.qvar, "N": args.N})
    print(f"[1/3] building the NLP (N={args.N}, q_var={args.qvar:g}) ...", flush=True)
    solver = Solver(spec.problem, **spec.solver)
    print(f"[2/3] solving (build took {solver.build_time:.2f} s) ...", flush=True)
    plan = solver.solve()
    print(f"[3/3] {args.trials} Monte Carlo trials ...", flush=True)
    mc = monte_carlo(spec.problem.system, plan, samples=args.trials, seed=args.seed)
    arm, target = spec.arm, np.asarray(spec.task.target_hand)
    ends = arm.hand_np(mc.paths[:, -1, :2])
    pred_std = np.sqrt(np.diag(arm.hand_covariance(plan.mean[-1, :2], plan.cov[-1][:2, :2])))
    radius = float(spec.montecarlo.get("hit_radius", 0.01))
    report = {
        "solve_time_s": plan.solve_time, "status": plan.status, "cost": plan.cost,
        "endpoint_std_pred_m": pred_std.tolist(), "endpoint_std_mc_m": ends.std(0, ddof=1).tolist(),
        "hit_rate": float(np.mean(np.linalg.norm(ends - target, axis=1) <= radius)),
        "hit_radius_m": radius, "trials": args.trials,
        "cocontraction_index": arm6.cocontraction_index(plan.u),
    }
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plan.save(out / "plan.npz")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))
    print(f"plan: {out / 'plan.npz'}  report: {out / 'report.json'}")
    return 0 if plan.success else 1
