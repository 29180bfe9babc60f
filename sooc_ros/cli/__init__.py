"""`sooc`: the package's command line, one module per area (plan, studies, nodes, bag)."""
from __future__ import annotations

import argparse
import sys

from . import bag, nodes, plan, studies

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sooc", description="Stochastic optimal open-loop control")
    sub = parser.add_subparsers(dest="command", required=True)
    for area in (plan, studies, nodes, bag):
        area.register(sub)
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Exception as exc:  # noqa: BLE001 - bad input, a missing / unwritable file or a plan a
        # study needs that failed (core.errors, imported only here: `sooc --help` needs no casadi)
        from ..core.errors import SoocError

        if not isinstance(exc, (ValueError, OSError, SoocError)):
            raise
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"sooc {args.command}: error: {text[:2000]}", file=sys.stderr)
        return 2
