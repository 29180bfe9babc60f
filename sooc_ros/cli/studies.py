"""`sooc replan`, `sooc sweep`, `sooc bench`, `sooc reproduce`: studies and measurements (ROS-free)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


MAX_TRIALS = 100_000  # trials of `sooc replan` (each keeps its noise and path: ~2 kB per interval)
MAX_DELAY_S = 10.0    # s, sensory and command delays of `sooc replan --delays`


def _replan(args: argparse.Namespace) -> int:
    from ..studies.replan import run_comparison, run_delay_study

    import math

    stds = args.measurement_std if args.measurement_std is not None else [0.0]
    if args.give_up is not None and not (math.isfinite(args.give_up) and 0 <= args.give_up <= MAX_DELAY_S):
        raise ValueError(f"--give-up must be finite and in [0, {MAX_DELAY_S:g}] s (0: no limit), got {args.give_up}")
    give_up = {} if args.give_up is None else {"give_up": float(args.give_up) or None}
    if not 2 <= args.trials <= MAX_TRIALS or args.every < 1:
        raise ValueError(f"--trials must be in [2, {MAX_TRIALS}] and --every >= 1")
    if not all(math.isfinite(v) and 0 <= v <= 1e3 for v in stds):
        raise ValueError(f"--measurement-std must be finite and in [0, 1000], got {stds[:4]}")
    if args.delays is not None:
        if not all(math.isfinite(d) and 0 <= d <= MAX_DELAY_S for d in list(args.delays) + [args.delay_out]):
            raise ValueError(f"--delays and --delay-out must be finite and in [0, {MAX_DELAY_S:g}] s")
        if args.qvar:
            raise ValueError("--qvar does not apply with --delays (it compares q_var 0 with the task's)")
        if args.seeds is not None and len(set(args.seeds)) != len(args.seeds):
            raise ValueError(f"--seeds must be distinct, got {args.seeds}")
        rep = run_delay_study(args.out, args.task or "", args.delays, stds if args.measurement_std is not None
                              else (0.0, 0.01), args.trials, args.every, args.seed, args.delay_out,
                              filtered=args.filter, seeds=args.seeds, **give_up)
        print(f"report: {args.out}/report.json, figure: {rep['figure']}")
        return 0
    if len(stds) != 1:
        raise ValueError("--measurement-std takes one value unless --delays is given")
    if args.seeds is not None:
        raise ValueError("--seeds applies with --delays (use --seed)")
    rep = run_comparison(args.out, args.task or "", args.qvar, args.trials, args.every, args.seed,
                         stds[0], filtered=args.filter, **give_up)
    print(f"report: {args.out}/report.json, figure: {rep['figure']}")
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from ..studies.sweep import run_sweep
    from ..sweep import Sweep, SweepStopped

    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    try:
        summary = run_sweep(Sweep.load(args.sweep), Path(args.out), backend=args.backend, workers=args.workers,
                      address=args.address, resume=args.resume, progress=not args.quiet,
                      figures=not args.no_figures)
    except SweepStopped as stop:  # SIGINT / SIGTERM: one line, the shell's 128 + signal
        print(f"sooc sweep: {stop}", file=sys.stderr)
        return 128 + stop.signum
    print(json.dumps(summary, indent=1, default=float))
    return 0 if summary["failed"] == 0 else 1


def _bench(args: argparse.Namespace) -> int:
    from ..bench import run

    return run(args)


def _reproduce(args: argparse.Namespace) -> int:
    from ..analysis.reproduce import reproduce

    kw = {"samples": args.samples, "seed": args.seed}
    if args.g:
        kw["gs"] = args.g
    if args.qvar:
        kw["qvars"] = args.qvar
    s = reproduce(args.figure, args.out, **kw)
    for key in ("fig1", "fig2", "fig3"):
        if key in s:
            print(f"{key}: {s[key]['figure']}")
    print(f"summary: {args.out}/summary.json")
    return 0


def register(sub) -> None:
    """Add this area's subcommands to the `sooc` parser."""
    p = sub.add_parser("replan", help="open-loop plans against re-planning from measured states (ROS-free)")
    p.add_argument("--out", default="out/replan")
    p.add_argument("--task", help="the task file (default: the default model's; any model whose task "
                                  "has N and T fields)")
    p.add_argument("--qvar", type=float, nargs="+", help="one run per variance weight q_var (default: "
                                                          "the task's own)")
    p.add_argument("--trials", type=int, default=30)
    p.add_argument("--every", type=int, default=2, help="re-plan every this many intervals (2: 20 ms, 50 Hz)")
    p.add_argument("--measurement-std", type=float, nargs="+",
                   help="std of the measured state's noise (default 0; with --delays one column per value, "
                        "default 0 and 0.01)")
    p.add_argument("--delays", type=float, nargs="+",
                   help="sensory delays (s): the open-loop SOOC plan against re-planning from the delayed, "
                        "noisy state with and without the variance cost, per delay (report.json, delay.png)")
    p.add_argument("--delay-out", type=float, default=0.0, help="with --delays: s from a re-plan to its "
                                                                 "commands taking effect")
    p.add_argument("--filter", action="store_true", help="re-plan from a Kalman filter's estimate and "
                                                          "covariance instead of the raw measurement; with "
                                                          "--delays: also (variants (d), (e)), and apply the "
                                                          "plan's LQG gains to it (f)")
    p.add_argument("--give-up", type=float, metavar="S",
                   help="a re-plan that has not converged after S s of wall time fails (the trial keeps its "
                        "commands); 0: no limit, the results then do not depend on the machine's load "
                        "(default: the planner's replan_give_up default without --delays, no limit with --delays)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seeds", type=int, nargs="+", help="with --delays: --trials trials for each seed, "
                                                         "pooled, with each seed's paired differences and "
                                                         "whether the seeds' conclusions disagree")
    p.set_defaults(func=_replan)

    p = sub.add_parser("sweep", help="plan + Monte Carlo over a grid of task settings (local pool or Ray)")
    p.add_argument("sweep", help="sweep YAML (a path, or a name in config/, e.g. sweeps/qvar.yaml)")
    p.add_argument("--out", required=True, help="output folder (results.csv, results.parquet, figures)")
    p.add_argument("--backend", choices=("local", "ray"), default="local")
    p.add_argument("--address", help="Ray cluster address (default: a local cluster for the run)")
    p.add_argument("--workers", type=int, default=2, help="worker processes / Ray actors")
    p.add_argument("--resume", action="store_true", help="continue a stopped sweep in --out")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_sweep)

    from ..bench import add_arguments

    p = sub.add_parser("bench", help="benchmark planning, Monte Carlo, node, recorder, analysis")
    add_arguments(p)
    p.set_defaults(func=_bench)

    p = sub.add_parser("reproduce", help="reproduce the paper's Figs. 1-3 (PNG + summary.json)")
    p.add_argument("figure", choices=["fig1", "fig2", "fig3", "all"])
    p.add_argument("--out", required=True)
    p.add_argument("--g", type=float, nargs="+", help="fig1 noise levels (default 0 0.25 0.5 0.75 1)")
    p.add_argument("--qvar", type=float, nargs="+", help="fig3 variance weights (default 0 1e4)")
    p.add_argument("--samples", type=int, default=None,
                   help="Monte Carlo size (default: the paper's for each figure)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_reproduce)
