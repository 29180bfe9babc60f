"""Subcommands beyond `sooc plan`: demo, reproduce, record, replay, analyze, bag, bench."""
from __future__ import annotations

import argparse


def _demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    return run_demo(args)


def register(sub) -> None:
    p = sub.add_parser("demo", help="the main job: plan the paper's reaching task and check it")
    p.add_argument("--qvar", type=float, default=1e4, help="variance weight q_var (default 1e4)")
    p.add_argument("--trials", type=int, default=100, help="Monte Carlo trials (default 100)")
    p.add_argument("--N", type=int, default=60, help="control intervals (default 60)")
    p.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_demo)
