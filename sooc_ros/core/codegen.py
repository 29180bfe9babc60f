"""C code generation of CasADi functions with an on-disk cache of the compiled libraries.

The key is a hash of the generated C source, the compiler flags and the CasADi version, so a change
of model, task structure or options gives a new library and a later process with the same problem
reuses the old one without compiling. A caller that can name what the source is generated from
(core.kernels: the model's expressions and the generating code) passes that as ``key`` instead, and
a later process finds the libraries without generating the source at all. Cache folder:
$SOOC_CACHE_DIR, else ~/.cache/sooc_ros.
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
import weakref
from pathlib import Path
from typing import Callable, Optional, Sequence

import casadi as ca

from .errors import CompileError

# Straight-line SX code for this CPU (the arm's kernels on an AVX-512 Xeon: Riccati stage 6.7 ->
# 3.7 us, stage Jacobian 5.1 -> 3.3 us against -O1 for the machine in general, the same compile
# time). A source over LARGE_SOURCE bytes (the stage Hessian, 0.9 MB) gets -O1: at -O2 gcc takes
# twice as long (26 s instead of 15 s) for no faster code (12.0 against 11.5 us; 14.6 at -O1
# without -march=native). -march=native code may not run on another CPU: the cache key holds the
# CPU's identity (_cpu_identity).
DEFAULT_FLAGS = ("-O2", "-march=native", "-fPIC", "-shared")
LARGE_FLAGS = ("-O1", "-march=native", "-fPIC", "-shared")
LARGE_SOURCE = 600_000
# tiered compiles: a library at FAST_FLAGS first (the arm's kernels: 1.7 s instead of 10.7 s on 2
# cores; their Hessian runs 1.6x slower), the DEFAULT_FLAGS one in the background
FAST_FLAGS = ("-O0", "-fPIC", "-shared")
# above this much generated C a tiered build compiles optimised at once: -O0 straight-line code
# of large kernels runs so much slower that the first plan comes later than without the tier
TIERED_MAX_SOURCE = 8_000_000


# The compiler runs under this guard, the leader of its own process group: told by the kernel
# (PR_SET_PDEATHSIG) when the thread that started it dies, even by SIGKILL, it stops gcc and its
# children (cc1, as), which would otherwise run on as orphans for minutes and gigabytes; a SIGTERM
# to the group (_stop) reaches it the same way. argv: the parent's pid, then the compiler's.
_GUARD = r'''
import ctypes, os, signal, subprocess, sys
ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
if os.getppid() != int(sys.argv[1]):  # the parent died before that was set
    sys.exit(1)
if os.nice(0) > 0:  # a background compile's: its session's scheduling group too (autogroup)
    try:
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(os.nice(0)))
    except OSError:
        pass
try:
    child = subprocess.Popen(sys.argv[2:])
except OSError as exc:
    sys.stderr.write(f"cannot run the C compiler {sys.argv[2]!r}: {exc.strerror or exc}\n")
    sys.exit(127)
def stop(*_):
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.killpg(0, signal.SIGTERM)  # gcc removes its temporary files
    try:
        child.wait(0.2)
    except subprocess.TimeoutExpired:
        pass
    os.killpg(0, signal.SIGKILL)
signal.signal(signal.SIGTERM, stop)
sys.exit(child.wait())
'''
_GUARDED = os.name == "posix" and os.uname().sysname == "Linux"


def _compiler_command(argv: list) -> list:
    """argv run under _GUARD where the kernel has PR_SET_PDEATHSIG (Linux), else as it is."""
    if not _GUARDED:
        return argv
    import sys

    return [sys.executable, "-I", "-S", "-c", _GUARD, str(os.getpid()), *argv]


def _sweep_dead(folder: Path, pattern: str, pid_of: Callable[[str], str]) -> None:
    """Remove what processes since killed left in folder: the entries matching pattern whose
    name's pid (pid_of(name)) is no process's any more."""
    try:
        entries = list(folder.glob(pattern))
    except OSError:
        return
    for entry in entries:
        if _dead(pid_of(entry.name)):
            if entry.is_dir():
                shutil.rmtree(entry, ignore_errors=True)
            else:
                entry.unlink(missing_ok=True)


def _sweep_partial(folder: Path) -> None:
    """The partial outputs (``*.<pid>.tmp``) of dead processes."""
    _sweep_dead(folder, "*.tmp", lambda name: name.rsplit(".", 2)[-2] if name.count(".") >= 2 else "")


def _sweep_sources(folder: Path) -> None:
    """The generated-source folders (``sooc_cg_<pid>_*``) of dead processes."""
    _sweep_dead(folder, "sooc_cg_*_*", lambda name: name.split("_")[2])


def _dead(pid: str) -> bool:
    """Whether no process has this pid (a digit string) any more."""
    if not pid.isdigit() or int(pid) == os.getpid():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError, OSError):
        pass  # alive (another user's), or not a pid
    return False


# compilers running and temporary source folders in use, for abort_compiles()
_RUNNING: set = set()
_TEMP_DIRS: set = set()
_ABORTED = False


def abort_compiles() -> int:
    """Stop every compiler this process started and remove their partial outputs and sources.

    For a process that is ending while a worker thread compiles: the compilers would otherwise run
    on for tens of seconds as orphans and leave temporary files behind. Compiles requested after
    this fail. Returns how many compilers were stopped."""
    global _ABORTED
    _ABORTED = True
    n = sum(_stop(proc, tmp) for proc, tmp in list(_RUNNING))
    for d in list(_TEMP_DIRS):
        shutil.rmtree(d, ignore_errors=True)
    return n


def _stop(proc: subprocess.Popen, tmp: Path) -> bool:
    """Kill a compiler's process group (gcc's own children, cc1 and as, too); drop its output."""
    killed = False
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)  # gcc then deletes its own temporary files
            killed = True
            try:
                proc.wait(0.5)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    tmp.unlink(missing_ok=True)
    _RUNNING.discard((proc, tmp))
    return killed


def configured_cache_dir() -> Path:
    """$SOOC_CACHE_DIR, else ~/.cache/sooc_ros (which may not be writable: see cache_dir)."""
    return Path(os.environ.get("SOOC_CACHE_DIR", Path.home() / ".cache" / "sooc_ros"))


# what the cache had to say (a damaged library rebuilt, an unwritable folder): KernelCache
# moves these into its warnings, which the nodes log and `sooc plan` prints
WARNINGS: list = []
_WRITABLE: dict = {}  # folder -> None (writable) or the reason it is not
_FALLBACK: Optional[Path] = None  # this process's compile folder when the cache is unwritable


def _unwritable(d: Path) -> Optional[str]:
    """None if libraries can be written into d (created if missing), else the reason."""
    if d not in _WRITABLE:
        try:
            d.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(prefix=".probe_", dir=d)
            os.close(fd)
            os.unlink(probe)
            _WRITABLE[d] = None
        except OSError as exc:
            _WRITABLE[d] = f"{exc.strerror or exc} [Errno {exc.errno}]"
    return _WRITABLE[d]


def cache_dir() -> Path:
    """The folder compiled libraries are written to: the configured cache, or where that cannot be
    written (read-only, no space for a probe, not a folder) a temporary folder of this process,
    said once in WARNINGS (CACHE_UNWRITABLE); libraries already in the configured cache are still
    used (_cached_name)."""
    global _FALLBACK
    d = configured_cache_dir()
    reason = _unwritable(d)
    if reason is None:
        return d
    if _FALLBACK is None:
        _FALLBACK = Path(tempfile.mkdtemp(prefix="sooc_cache_"))
        WARNINGS.append(f"CACHE_UNWRITABLE: the compile cache {d} cannot be written ({reason}); "
                        f"kernels are compiled into {_FALLBACK} for this process only")
    return _FALLBACK


SUM_SUFFIX = ".sha256"
_VERIFIED: dict = {}  # library -> (size, mtime_ns) at which its checksum was verified


def _digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _sum_file(lib: Path) -> Path:
    return lib.with_name(lib.name + SUM_SUFFIX)


def _seal(tmp: Path, lib: Path) -> None:
    """Move a compiled library into place, its size and SHA-256 written beside it first (a reader
    that finds the library finds its checksum)."""
    _write_sum(lib, tmp.stat().st_size, _digest(tmp))
    os.replace(tmp, lib)  # atomic: concurrent processes never load a half-written library


def _write_sum(lib: Path, size: int, digest: str) -> None:
    sums = _sum_file(lib)
    t = sums.with_name(f"{sums.name}.{os.getpid()}.tmp")
    t.write_text(f"{size} {digest}\n")
    os.replace(t, sums)


def _seal_mismatch(lib: Path, size: int) -> Optional[str]:
    """None when lib's checksum file is whole (one line: its size and a 64-digit SHA-256) and
    matches it, else what is wrong. Only _seal writes that file, after a compile succeeded; a
    library without one, or with an empty or garbled one, is never trusted (nor sealed anew)."""
    try:
        text = _sum_file(lib).read_text()
    except OSError:
        return "no checksum beside it"
    parts = text.split()
    if (len(parts) != 2 or not text.endswith("\n") or not parts[0].isdigit()
            or len(parts[1]) != 64 or any(c not in "0123456789abcdef" for c in parts[1])):
        return "its checksum file is not whole"
    if int(parts[0]) != size:
        return f"{size} bytes, {int(parts[0])} when compiled"
    if _digest(lib) != parts[1]:
        return "its checksum differs from the one written when compiled"
    return None


def usable(lib: Path) -> bool:
    """Whether lib exists and matches the size and checksum written when it was compiled. A
    damaged one (truncated, altered, empty, no checksum or a checksum file that is not whole) is
    never loaded: it is removed where the cache can be written, with a warning naming it, and
    compiled again by the caller."""
    lib = Path(lib)
    try:
        st = lib.stat()
    except OSError:
        return False
    if _VERIFIED.get(lib) == (st.st_size, st.st_mtime_ns):
        return True
    reason = _seal_mismatch(lib, st.st_size)
    if reason is None:
        _VERIFIED[lib] = (st.st_size, st.st_mtime_ns)
        return True
    for f in (lib, _sum_file(lib)):
        try:
            f.unlink(missing_ok=True)
        except OSError:
            pass  # a read-only cache: cache_dir() compiles elsewhere
    WARNINGS.append(f"compile cache: {lib} is damaged ({reason}); compiling it again")
    return False


def compiler() -> Optional[str]:
    return os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")


def effective_flags(source: Path, flags) -> tuple:
    """The flags a source is compiled with: DEFAULT_FLAGS become LARGE_FLAGS for a large one."""
    flags = tuple(flags)
    if flags == DEFAULT_FLAGS and source.stat().st_size > LARGE_SOURCE:
        return LARGE_FLAGS
    return flags


_CPU: Optional[str] = None


def _cpu_identity() -> str:
    """This CPU's model and instruction-set flags (Linux /proc/cpuinfo; else the platform's words)."""
    global _CPU
    if _CPU is None:
        import platform

        lines = []
        try:
            with open("/proc/cpuinfo") as f:
                for line in f:
                    key = line.split(":", 1)[0].strip()
                    if key in ("vendor_id", "model name", "flags", "Features", "CPU part") and \
                            key not in [k for k, _ in lines]:
                        lines.append((key, line.strip()))
        except OSError:
            pass
        _CPU = "\n".join(v for _, v in lines) or f"{platform.machine()} {platform.processor()}"
    return _CPU


def _in_cache(name: str) -> Path:
    cached = configured_cache_dir() / name
    return cached if usable(cached) else cache_dir() / name


def _library(content: bytes, flags, tag: str) -> Path:
    """The cache's library for a source of this content (or a key naming it) at these flags."""
    h = hashlib.sha256()
    h.update(content)
    h.update(" ".join(flags).encode())
    h.update(ca.__version__.encode())
    if any("native" in f for f in flags):
        h.update(_cpu_identity().encode())
    return _in_cache(f"{tag}_{h.hexdigest()[:20]}.so")


def _cached_name(source: Path, flags, tag: str) -> Path:
    return _library(source.read_bytes(), effective_flags(source, flags), tag)


def keyed_name(key: str, tag: str, flags=DEFAULT_FLAGS) -> Path:
    """The library of the source that ``key`` names (whatever determines it: see the module
    docstring) compiled at ``flags`` (a large source's LARGE_FLAGS included: the same key, the same
    source, the same choice)."""
    return _library(key.encode(), tuple(flags), tag)


def cached_libraries(names: Sequence[str], key: str, tag: str, flags=DEFAULT_FLAGS) -> Optional[list]:
    """The libraries of compile_functions(..., key=key) for functions ``names`` at ``flags``
    when all of them are in the cache and whole, else None (nothing is generated or compiled)."""
    libs = [keyed_name(f"{key}/{n}", f"{tag}_{n}", flags) for n in names]
    return libs if all(usable(lib) for lib in libs) else None


def compile_many(sources: Sequence[tuple], flags=DEFAULT_FLAGS) -> tuple[list, bool, float]:
    """Compile C files concurrently (one gcc per file), each cached by a hash of its source, or
    at the library path given with it: entries (source, tag) or (source, tag, library).

    Returns (library paths, compiled any now?, wall seconds spent compiling)."""
    libs = [Path(e[2]) if len(e) > 2 and e[2] else _cached_name(e[0], flags, e[1]) for e in sources]
    todo = [(e[0], lib) for e, lib in zip(sources, libs) if not usable(lib)]
    if not todo:
        return libs, False, 0.0
    if _ABORTED:
        raise CompileError("compiling stopped: the process is shutting down")
    cc = compiler()
    if cc is None:
        raise CompileError("code generation needs a C compiler (gcc) on PATH or in $CC")
    if shutil.which(cc) is None:
        raise CompileError(f"cannot run the C compiler {cc!r}: not found, or not executable")
    for folder in {lib.parent for _, lib in todo}:
        _sweep_partial(folder)
    t0 = time.perf_counter()
    # largest first, at most one gcc per core: the big Hessian file sets the wall time and the
    # small ones fit beside it instead of slowing it down
    todo.sort(key=lambda item: item[0].stat().st_size, reverse=True)
    slots = max(1, os.cpu_count() or 1)
    running, errors = [], []

    def finish(entry) -> None:
        src, lib, tmp, proc, log = entry
        proc.wait()
        _RUNNING.discard((proc, tmp))
        log.seek(0)
        err = log.read().decode(errors="replace")
        log.close()
        if _ABORTED or proc.returncode != 0:
            tmp.unlink(missing_ok=True)  # also a library completed just as abort_compiles ran
            errors.append(f"compiling {src.name} stopped: the process is shutting down" if _ABORTED
                          else f"compiling {src.name} failed:\n{err[-2000:]}")
        else:
            _seal(tmp, lib)

    try:
        for src, lib in todo:
            while len(running) >= slots:
                done = next((e for e in running if e[3].poll() is not None), None)
                if done is None:
                    time.sleep(0.02)
                    continue
                finish(done)
                running.remove(done)
            if _ABORTED:  # abort_compiles ran while this waited for a slot: start no more
                errors.append("compiling stopped: the process is shutting down")
                break
            tmp = lib.with_suffix(f".{os.getpid()}.tmp")
            log = tempfile.TemporaryFile()  # not a pipe: a chatty compiler must not block on it
            # its own process group, so that _stop reaches cc1 and as; that also keeps a terminal's
            # Ctrl-C from it, hence the except below
            try:
                proc = subprocess.Popen(_compiler_command([cc, *effective_flags(src, flags), str(src), "-o",
                                                           str(tmp), "-lm"]),
                                        stdout=subprocess.DEVNULL, stderr=log, start_new_session=True)
            except OSError as exc:  # $CC names nothing runnable
                log.close()
                raise CompileError(f"cannot run the C compiler {cc!r}: {exc.strerror or exc}") from None
            _RUNNING.add((proc, tmp))
            running.append((src, lib, tmp, proc, log))
            if _ABORTED:  # abort_compiles ran as it started, and may not have seen it
                _stop(proc, tmp)
        while running:
            finish(running[0])  # still listed while it waits: an interrupt there must stop it
            running.pop(0)
    except BaseException:  # KeyboardInterrupt included: no compiler outlives the call
        for _, _, tmp, proc, log in running:
            _stop(proc, tmp)
            log.close()
        raise
    if errors:
        raise CompileError("\n".join(errors))
    return libs, True, time.perf_counter() - t0


def compile_c(source: Path, flags=DEFAULT_FLAGS, tag: str = "lib") -> tuple[Path, bool, float]:
    """(library path, compiled now?, seconds spent compiling) for a C file, using the cache."""
    libs, now, dt = compile_many([(source, tag)], flags)
    return libs[0], now, dt


def compile_functions(functions: Sequence[ca.Function], tag: str, flags=DEFAULT_FLAGS,
                      tiered: bool = False, key: Optional[str] = None) -> tuple[list, bool, float, Optional[list], int]:
    """Generate one C file per CasADi function, compile them concurrently (cached) and load them.
    key: what determines the functions' code (see the module docstring); the libraries are then
    cached under it (:func:`cached_libraries` finds them without the functions).

    tiered: when a library is not cached at ``flags``, compile all of them at FAST_FLAGS now and
    at ``flags`` in the background (:class:`Background`); the fast ones are returned. Not above
    TIERED_MAX_SOURCE bytes of C: those compile at ``flags`` at once.
    Returns (external functions in the same order, compiled now?, compile seconds, the paths the
    optimised libraries will have when the returned ones are the fast ones, else None, the bytes of
    C generated: 0 when every library was cached); each
    external's library path is in :data:`LIBRARY_OF` (for raw calls through core.fastcall)."""
    pending = None

    def named(fl):
        return [keyed_name(f"{key}/{f.name()}", f"{tag}_{f.name()}", fl) for f in functions] if key \
            else [None] * len(functions)

    if key:
        hit = cached_libraries([f.name() for f in functions], key, tag, flags)
        if hit is not None:
            return load([f.name() for f in functions], hit), False, 0.0, None, 0
    with _source_dir() as tmp:
        srcs = [(_generate(tmp, f"{tag}_{f.name()}", [f]), f"{tag}_{f.name()}") for f in functions]
        source_bytes = sum(src.stat().st_size for src, _ in srcs)
        final = [lib or _cached_name(src, flags, t) for (src, t), lib in zip(srcs, named(flags))]
        if tiered and source_bytes <= TIERED_MAX_SOURCE and not all(usable(lib) for lib in final):
            libs, now, dt = compile_many([(src, t, lib) for (src, t), lib in zip(srcs, named(FAST_FLAGS))],
                                         FAST_FLAGS)
            Background.start([(src, t, lib) for (src, t), lib in zip(srcs, final)], flags)
            pending = final
        else:
            libs, now, dt = compile_many([(src, t, lib) for (src, t), lib in zip(srcs, final)], flags)
    return load([f.name() for f in functions], libs), now, dt, pending, source_bytes


def load(names: Sequence[str], libs: Sequence[Path]) -> list:
    """The external functions `names` of compiled libraries (one library each), in their order."""
    bad = [str(lib) for lib in libs if not usable(lib)]
    if bad:  # removed meanwhile or damaged: never handed to the loader
        raise CompileError(f"compiled libraries missing or damaged: {', '.join(bad)}")
    exts = [ca.external(name, str(lib)) for name, lib in zip(names, libs)]
    for e, lib in zip(exts, libs):
        LIBRARY_OF[e] = Path(lib)
    return exts


class Background:
    """The optimised compiles of tiered builds, in a detached process each (``python -m
    sooc_ros.core.codegen OPTIMISE FOLDER FLAGS...``): it compiles copies of the sources with
    compile_many (one gcc per core, cached atomically), removes them and exits, and it outlives the
    process that started it, so a node stopped early still leaves the optimised libraries for its
    next start. A lock file beside each library (``.lock``, ignored after 10 minutes) keeps two
    processes from compiling the same library."""

    _procs: list = []
    _refused = False
    LOCK_AGE = 600.0  # s after which a lock is stale (its process died)

    @classmethod
    def refuse(cls) -> None:
        """Start no more background compiles in this process (a node that is shutting down: a
        fast compile its worker finishes meanwhile must not leave a detached one running)."""
        cls._refused = True

    @classmethod
    def start(cls, sources: Sequence[tuple[Path, str]], flags) -> None:
        import json
        import sys

        if cls._refused:
            return

        todo = []
        for entry in sources:
            src, tag = entry[0], entry[1]
            lib = Path(entry[2]) if len(entry) > 2 and entry[2] else _cached_name(src, flags, tag)
            lock = lib.with_suffix(".lock")
            if usable(lib):
                continue
            try:
                if lock.is_file() and time.time() - lock.stat().st_mtime > cls.LOCK_AGE:
                    lock.unlink(missing_ok=True)
                fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
                os.close(fd)
            except FileExistsError:
                continue  # another process compiles it
            todo.append((src, tag, lock, lib))
        if not todo:
            return
        folder = Path(tempfile.mkdtemp(prefix="sooc_cg_bg_"))
        manifest = []
        for src, tag, lock, lib in todo:
            shutil.copyfile(src, folder / src.name)
            manifest.append({"source": src.name, "tag": tag, "lock": str(lock), "library": str(lib)})
        (folder / "manifest.json").write_text(json.dumps(manifest))
        try:
            cls._procs.append(subprocess.Popen(
                [sys.executable, "-m", "sooc_ros.core.codegen", "OPTIMISE", str(folder), *flags],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                start_new_session=True, env=dict(os.environ, SOOC_CACHE_DIR=str(cache_dir()))))
        except OSError:  # no process: no optimised libraries this time, and no stale locks
            for _, _, lock, _ in todo:
                lock.unlink(missing_ok=True)
            shutil.rmtree(folder, ignore_errors=True)

    @classmethod
    def wait(cls, timeout: Optional[float] = None) -> bool:
        """Wait for the background compiles this process started; True if none is left running."""
        end = None if timeout is None else time.monotonic() + timeout
        for proc in list(cls._procs):
            try:
                proc.wait(None if end is None else max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        cls._procs = [p for p in cls._procs if p.poll() is None]
        return not cls._procs


BACKGROUND_NICE = 19  # the background compile's niceness: the plans made meanwhile keep the cores


def _optimise(folder: Path, flags: Sequence[str]) -> int:
    """The detached background compile (Background): compile, unlock, remove the sources. It runs
    at the lowest priority: on a machine of few cores the first plans, made with the -O0 kernels
    meanwhile, must not wait for it. Its compilers inherit the niceness, and each one's session
    (_GUARD) gives it to its scheduling group: with Linux's autogroup a niceness acts only within
    a session, and each compiler has one of its own."""
    import json

    try:
        os.nice(BACKGROUND_NICE)
    except OSError:  # not allowed here: compile at the priority given
        pass
    manifest = json.loads((folder / "manifest.json").read_text())
    try:
        compile_many([(folder / m["source"], m["tag"], m.get("library")) for m in manifest], tuple(flags))
        return 0
    except Exception:  # noqa: BLE001 - the fast libraries go on serving; a later start retries
        return 1
    finally:
        for m in manifest:
            Path(m["lock"]).unlink(missing_ok=True)
        shutil.rmtree(folder, ignore_errors=True)


def _generate(folder: str, name: str, functions: Sequence[ca.Function]) -> Path:
    """Write folder/name.c with the functions, without changing the working directory (CasADi's
    Function.generate writes into it: a chdir would move every other thread's relative paths)."""
    gen = ca.CodeGenerator(f"{name}.c", {})
    for f in functions:
        gen.add(f)
    path = Path(gen.generate(str(folder) + os.sep))
    text = path.read_text()
    spilled = spill_large_functions(text)
    if spilled is not text:
        path.write_text(spilled)
    return path


# A straight-line function (CasADi's code for an SX function) of more statements than this keeps
# its values in a stack array and is cut into pieces of SPILL_PIECE statements: gcc's register
# allocation grows much faster than the length of one function with thousands of live values
# (`sooc bench`'s robots section compiles such kernels)
SPILL_MIN_STATEMENTS = 100_000
SPILL_PIECE = 2_000
_SX_FUNCTION = re.compile(r"^static int (casadi_f\d+)\(const casadi_real\*\* arg, casadi_real\*\* res, "
                          r"casadi_int\* iw, casadi_real\* w, int mem\) \{\n", re.M)
_LOCAL = re.compile(r"\ba(\d+)\b")
_CALL = re.compile(r"\bcasadi_f\d+\(")


def spill_large_functions(text: str) -> str:
    """The generated C with each straight-line function of more than SPILL_MIN_STATEMENTS
    statements rewritten as pieces sharing an array of its values (the same statements in the
    same order: the same numbers); ``text`` itself when there is none."""
    out, pos = [], 0
    for mt in _SX_FUNCTION.finditer(text):
        end = text.find("\n}\n", mt.end())
        if end < 0:
            break
        lines = text[mt.end():end].split("\n")
        decls = [ln for ln in lines if ln.lstrip().startswith("casadi_real a")]
        body = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith("casadi_real a")]
        if len(body) < SPILL_MIN_STATEMENTS or body[-1].strip() != "return 0;":
            continue
        body = body[:-1]
        if any("return" in ln or "for (" in ln or "{" in ln or _CALL.search(ln) for ln in body):
            continue  # not straight-line code of scalar statements
        nvars = 1 + max((int(v) for ln in decls for v in _LOCAL.findall(ln)), default=-1)
        name = mt.group(1)
        out.append(text[pos:mt.start()])
        pieces = [body[i:i + SPILL_PIECE] for i in range(0, len(body), SPILL_PIECE)]
        for k, piece in enumerate(pieces):
            out.append(f"static void {name}_piece{k}(const casadi_real** arg, casadi_real** res, casadi_real* a) {{\n")
            out.append("\n".join(_LOCAL.sub(lambda v: f"a[{int(v.group(1))}]", ln) for ln in piece))
            out.append("\n}\n\n")
        out.append(mt.group(0))
        out.append(f"  casadi_real a[{max(nvars, 1)}];\n")
        out.extend(f"  {name}_piece{k}(arg, res, a);\n" for k in range(len(pieces)))
        out.append("  return 0;\n}\n")
        pos = end + 3
    if not out:
        return text
    out.append(text[pos:])
    return "".join(out)


@contextlib.contextmanager
def _source_dir():
    """A temporary folder for generated C files, known to abort_compiles while in use; named
    with this process's pid, so that the folders of processes since killed are removed here."""
    _sweep_sources(Path(tempfile.gettempdir()))
    with tempfile.TemporaryDirectory(prefix=f"sooc_cg_{os.getpid()}_", ignore_cleanup_errors=True) as tmp:
        _TEMP_DIRS.add(tmp)
        try:
            yield tmp
        finally:
            _TEMP_DIRS.discard(tmp)


# external -> its library path (for raw calls through core.fastcall); weak keys: an external that
# is gone takes its entry with it, and no id() can be reused for another function
LIBRARY_OF: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def generate_and_compile(functions: Sequence[ca.Function], name: str, flags=DEFAULT_FLAGS) -> tuple[Path, bool, float]:
    """One C file name.c with the functions, compiled (cached); (library, compiled now?, seconds)."""
    with _source_dir() as tmp:
        lib = compile_c(_generate(tmp, name, functions), flags, tag=name)
    return lib


def nlp_dependencies(solver: ca.Function) -> list:
    """What `solver.generate_dependencies` writes: the NLP oracle and the solver's functions
    (nlp_f, nlp_g, nlp_grad_f, nlp_jac_g, nlp_hess_l, ...), for generate_and_compile."""
    return [solver.oracle()] + [solver.get_function(n) for n in solver.get_function()]


if __name__ == "__main__":  # the detached background compile of a tiered build
    import sys

    if len(sys.argv) >= 3 and sys.argv[1] == "OPTIMISE":
        raise SystemExit(_optimise(Path(sys.argv[2]), sys.argv[3:]))
    raise SystemExit("usage: python -m sooc_ros.core.codegen OPTIMISE FOLDER FLAGS...")
