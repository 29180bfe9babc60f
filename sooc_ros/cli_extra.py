"""Subcommands added by later features register here (kept apart to keep cli.py short)."""
from __future__ import annotations


def register(sub) -> None:
    return None
