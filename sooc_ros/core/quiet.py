"""Silencing a file descriptor around a call into a library that writes to it directly (Ipopt's
option listing on stdout, urdf_parser_py's unknown attributes on stderr), below Python's
sys.stdout / sys.stderr."""
from __future__ import annotations

import os
from contextlib import contextmanager

__all__ = ["silenced"]


@contextmanager
def silenced(fd: int):
    """Inside the block, writes to file descriptor fd (1 or 2) go to /dev/null."""
    saved = os.dup(fd)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(null)
