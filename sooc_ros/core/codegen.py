"""C code generation of CasADi functions with an on-disk cache of the compiled libraries.

The key is a hash of the generated C source, the compiler flags and the CasADi version, so a change
of model, task structure or options gives a new library and a later process with the same problem
reuses the old one without compiling. Cache folder: $SOOC_CACHE_DIR, else ~/.cache/sooc_ros.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Callable, Optional

import casadi as ca

DEFAULT_FLAGS = ("-O1", "-fPIC", "-shared")


def cache_dir() -> Path:
    d = Path(os.environ.get("SOOC_CACHE_DIR", Path.home() / ".cache" / "sooc_ros"))
    d.mkdir(parents=True, exist_ok=True)
    return d


def compiler() -> Optional[str]:
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def compile_c(source: Path, flags=DEFAULT_FLAGS, tag: str = "lib") -> tuple[Path, bool, float]:
    """(library path, compiled now?, seconds spent compiling) for a C file, using the cache."""
    cc = compiler()
    if cc is None:
        raise RuntimeError("code generation needs a C compiler (gcc) on PATH or in $CC")
    h = hashlib.sha256()
    h.update(source.read_bytes())
    h.update(" ".join(flags).encode())
    h.update(ca.__version__.encode())
    lib = cache_dir() / f"{tag}_{h.hexdigest()[:20]}.so"
    if lib.is_file():
        return lib, False, 0.0
    t0 = time.perf_counter()
    tmp = lib.with_suffix(f".{os.getpid()}.tmp")
    r = subprocess.run([cc, *flags, str(source), "-o", str(tmp), "-lm"], capture_output=True, text=True)
    if r.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"compiling {source.name} failed:\n{r.stderr[-2000:]}")
    os.replace(tmp, lib)  # atomic: concurrent processes never load a half-written library
    return lib, True, time.perf_counter() - t0


def generate_and_compile(generate: Callable[[str], None], name: str, flags=DEFAULT_FLAGS) -> tuple[Path, bool, float]:
    """Run generate(c_file_name) in a temporary folder (CasADi writes into the working directory)."""
    with tempfile.TemporaryDirectory(prefix="sooc_cg_") as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            generate(f"{name}.c")
        finally:
            os.chdir(cwd)
        return compile_c(Path(tmp) / f"{name}.c", flags, tag=name)
