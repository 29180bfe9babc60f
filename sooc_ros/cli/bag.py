"""`sooc analyze` and `sooc bag markers | repair | info`: offline tools on recorded bags."""
from __future__ import annotations

import argparse
import json
import sys


def _analyze(args: argparse.Namespace) -> int:
    from ..analysis.report import analyze

    report = analyze(args.bag, args.out, args.model_parameters or "", args.hit_radius,
                     figures=not args.no_figures, max_figures=args.max_figures, progress=True)
    for r in report["plans"]:
        print(json.dumps({k: r.get(k) for k in ("plan", "solve_time_s", "trials", "endpoint_std_pred_m",
                                                  "endpoint_std_mc_m", "hit_rate", "error") if k in r}))
    for u in report["reused_stamps"]:
        print(f"WARN: stamp {u['stamp']} in {u['namespace']} is used by {u['plans']} plans "
              "(reported as separate plans #1, #2, ...)", file=sys.stderr)
    if report["skipped_messages"]:
        print(f"WARN: {report['skipped_messages']} messages could not be read and were left out "
              "(see report.json 'skipped')", file=sys.stderr)
    print(f"report: {args.out}/report.json, {args.out}/report.md")
    return 0


def _markers(args: argparse.Namespace) -> int:
    from ..analysis.markers_figure import draw

    print(f"markers: {draw(args.bag, args.out)}")
    return 0


def _repair(args: argparse.Namespace) -> int:
    from ..bag.repair import repair

    res = repair(args.input, args.output)
    print(json.dumps(res))
    return 0


def _info(args: argparse.Namespace) -> int:
    from ..bag.info import info

    print(info(args.bag))
    return 0


def register(sub) -> None:
    """Add this area's subcommands to the `sooc` parser."""
    p = sub.add_parser("analyze", help="pair plans with trials in a bag; report and figures")
    p.add_argument("bag")
    p.add_argument("--out", required=True)
    p.add_argument("--model-parameters", help="the arm's model parameter file the bag was planned with "
                                              "(default: the package's)")
    p.add_argument("--hit-radius", type=float, help="m (default: the simulator's, else 0.01)")
    p.add_argument("--no-figures", action="store_true", help="numbers only (report.json / report.md)")
    p.add_argument("--max-figures", type=int, help="draw at most this many plan figures")
    p.set_defaults(func=_analyze)

    p = sub.add_parser("bag", help="bag tools")
    bsub = p.add_subparsers(dest="bag_command", required=True)
    mk = bsub.add_parser("markers", help="draw a bag's last plan_markers / simulated/markers (PNG)")
    mk.add_argument("bag")
    mk.add_argument("out")
    mk.set_defaults(func=_markers)
    r = bsub.add_parser("repair", help="rebuild the summary of a truncated bag (a folder or a .mcap)")
    r.add_argument("input")
    r.add_argument("output")
    r.set_defaults(func=_repair)
    i = bsub.add_parser("info", help="topics, types, counts and duration")
    i.add_argument("bag")
    i.set_defaults(func=_info)
