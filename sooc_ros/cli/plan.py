"""`sooc plan`: a task file solved, summarised, checked by Monte Carlo, saved."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..models.base import DEFAULT as DEFAULT_MODEL


def _plan(args: argparse.Namespace) -> int:
    import time

    from ..core import monte_carlo
    from ..core.validity import GROWTH_WARN, open_loop_growth
    from ..core.transcription import KernelCache
    from ..models import endpoints as E
    from ..models.tasks import load_task

    overrides = {}
    if args.qvar is not None:
        overrides["q_var"] = args.qvar
    if args.N is not None:
        overrides["N"] = args.N
    if args.T is not None:
        overrides["T"] = args.T
    spec = load_task(args.task, overrides)
    results, report_keys = {}, []
    cache = KernelCache(codegen=not args.no_codegen)  # the node's compiled kernels and cache
    cache.progress = lambda text: print(f"sooc plan: {text}", file=sys.stderr, flush=True)
    for label, problem in spec.problems.items():
        t0 = time.perf_counter()
        solver = cache.solver(problem, **spec.solver)
        build = time.perf_counter() - t0
        for warning in cache.warnings:
            print(f"warning: {warning.splitlines()[0]}", file=sys.stderr)
        cache.warnings.clear()
        plan = solver.solve()
        if plan.success and not args.no_grid_error:
            # plan.meta["grid_error"]: N vs 2N (and 4N with --richardson) and a 8x finer integration
            solver.grid_error(plan, richardson=args.richardson)
        summary = {"label": label, "build_s": round(build, 3), **plan.summary()}  # meta: grid_error
        derived = spec.report(plan)  # the model's derived values (the arm: hand, std, ...)
        summary.update(derived)
        report_keys.extend(k for k in derived if k not in report_keys)
        growth = open_loop_growth(problem.system, plan)
        summary["open_loop_growth"] = growth
        if "open_loop_growth" not in report_keys:
            report_keys.append("open_loop_growth")
        if growth > GROWTH_WARN:
            print(f"warning: [{label}] the plant is unstable in open loop along the plan: a deviation grows "
                  f"about e^{growth:.3g}-fold over T = {plan.T:g} s{'' if plan.success else ' (along the iterate the solver stopped at)'}; "
                  "an open-loop plan cannot hold its spread without a stabilising actuation (stiffness, "
                  "co-contraction) or a shorter T", file=sys.stderr)
        if plan.success:
            check = E.propagation_check(spec.model_def, spec.task, spec.context, problem.system, plan)
            summary.update(check)
            report_keys.extend(k for k in check if k not in report_keys and k != "propagation_warning")
            if check["propagation_warning"]:
                print(f"warning: [{label}] {check['propagation_warning']}", file=sys.stderr)
        if args.samples:
            dt = float(spec.montecarlo.get("dt", 1e-3))
            mc = monte_carlo(problem.system, plan, samples=args.samples, dt=dt, seed=args.seed,
                             measure_dt_bias=True)
            summary["mc_mean_error"] = mc.mean_error
            summary["mc_final_cov_rel_error"] = mc.final_cov_rel_error
            # the step's bias of the final mean (same samples on dt / 2), in the run's own SE
            summary["mc_dt_bias_final_mean"] = mc.dt_bias["mean"]
            summary["mc_dt_bias_in_se"] = mc.dt_bias["max_mean_in_se"]
            if mc.dt_bias["max_mean_in_se"] > 1.0:
                print(f"warning: [{label}] Monte Carlo's time step biases its final mean by "
                      f"{mc.dt_bias['max_mean_in_se']:.1f} standard errors of {args.samples} trials at dt = "
                      f"{dt:g} s; a comparison with the prediction is off by that (lower montecarlo.dt in the "
                      "task file)", file=sys.stderr)
            m = spec.model_def  # the model's end point (the arm's hand; else its positions)
            summary.update(E.endpoint_stats(m, spec.task, spec.context, mc.paths[:, -1],
                                            E.endpoints(m, spec.task, spec.context, plan.mean[-1]),
                                            float(spec.montecarlo.get("hit_radius", 0.01))))
        results[label] = summary
        if args.out:
            out = Path(args.out)
            out.parent.mkdir(parents=True, exist_ok=True)
            name = out if len(spec.problems) == 1 else out.with_name(f"{out.stem}_{label}{out.suffix}")
            saved = plan.save(name)
            summary["plan_file"] = str(saved)
    if len(spec.problems) > 1:  # alternatives: the cheaper is chosen
        ok = [k for k in spec.problems if results[k]["success"]]
        results["chosen"] = min(ok, key=lambda k: results[k]["cost"]) if ok else None
    if args.json:
        print(json.dumps(results, indent=2, default=float))
    else:
        for label, s in results.items():
            if not isinstance(s, dict):
                print(f"{label}: {s}")
                continue
            print(f"[{spec.model}/{label}] {s['status']} in {s['iterations']} iterations, "
                  f"solve {s['solve_time_s']:.3f} s (build {s['build_s']:.2f} s), cost {s['cost']:.4f}"
                  + (f" ± {s['grid_error']['cost_abs']:.2g} (grid: "
                     + ("N, 2N, 4N)" if "cost_4N" in s["grid_error"] else "N vs 2N)") if "grid_error" in s else ""))
            print("  cost terms: " + ", ".join(f"{k} {v:.4f}" for k, v in s["cost_terms"].items()))
            std = E.key(spec.model_def, "endpoint_std_mc")
            for key in report_keys + [k for k in (std, "hit_rate", "mc_mean_error", "mc_final_cov_rel_error",
                                                  "mc_dt_bias_in_se", "plan_file") if k not in report_keys]:
                if key in s:
                    v = s[key]
                    v = [round(x, 5) for x in v] if isinstance(v, list) else v
                    print(f"  {key}: {v}")
    ok = all(s["success"] for s in results.values() if isinstance(s, dict))
    return 0 if ok else 1


def _models(args: argparse.Namespace) -> int:
    """Every model the nodes and `sooc plan` can serve: built-in and installed (entry points)."""
    from ..models.base import BUILTIN, DEFAULT, get_model, installed_models

    rows = []
    for name in list(BUILTIN) + sorted(set(installed_models()) - set(BUILTIN)):
        try:
            m = get_model(name)
            rows.append({"name": name, "default": name == DEFAULT, "task_file": m.task_file,
                         "description": m.description, "outputs": list(m.output_names),
                         "urdf": m.urdf is not None})
        except ValueError as exc:  # a broken plug-in is listed with its reason
            rows.append({"name": name, "error": str(exc)})
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        for r in rows:
            print(f"{r['name']}{' (default)' if r.get('default') else ''}: "
                  + (r.get("error") or f"{r['description'] or 'no description'}; task file "
                     f"{r['task_file'] or '(none: the task defaults)'}"))
    return 0


def _urdf(args: argparse.Namespace) -> int:
    """A model's robot description (models.urdf), to stdout or --out."""
    from ..models.base import get_model
    from ..models.description import describe

    text = describe(get_model(args.model), args.task or "")
    if args.out:
        Path(args.out).write_text(text)
    else:
        sys.stdout.write(text)
    return 0


def register(sub) -> None:
    """Add this area's subcommands to the `sooc` parser."""
    p = sub.add_parser("models", help="list the models the nodes and `sooc plan` serve")
    p.add_argument("--json", action="store_true", help="print them as JSON")
    p.set_defaults(func=_models)
    p = sub.add_parser("urdf", help="print a model's URDF (robot_state_publisher's robot_description)")
    p.add_argument("--model", default=DEFAULT_MODEL, help="a model name (`sooc models`; default %(default)s)")
    p.add_argument("--task", help="its task file (default the model's own): model files such as the arm's parameters")
    p.add_argument("--out", help="write it to this file instead of stdout")
    p.set_defaults(func=_urdf)
    p = sub.add_parser("plan", help="solve a task file and print a summary / write the plan")
    p.add_argument("task", help="task YAML (a path, or a name in the package's config/)")
    p.add_argument("--out", help="write the plan (.npz)")
    p.add_argument("--qvar", type=float, help="override the task's q_var")
    p.add_argument("--N", type=int, help="override the number of intervals")
    p.add_argument("--T", type=float, help="override the movement duration (s)")
    p.add_argument("--samples", type=int, default=0, help="also run this many Monte Carlo trials")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-codegen", action="store_true",
                   help="interpreted kernels (no C compiler; slower solves)")
    p.add_argument("--richardson", action="store_true",
                   help="the grid error from N, 2N and 4N intervals with the observed order (covers slow "
                        "convergence, which N vs 2N understates; a 4N solve more)")
    p.add_argument("--no-grid-error", action="store_true",
                   help="skip the discretisation-error estimate (a second solve on 2N intervals)")
    p.set_defaults(func=_plan)
