"""`sooc sweep`: a grid of task settings, each point planned and checked by Monte Carlo (ROS-free).

A sweep file names a task file (any model), the grid (task fields, each a list or a range) and the
validation::

    task: arm_reaching.yaml
    grid:
      q_var: {log: [1.0, 1.0e5, 11], prepend: [0.0]}   # or a list, {linspace: [lo, hi, n]},
      T: [0.5, 0.6]                                       # {range: [lo, hi, step]}
    montecarlo: {samples: 200, seed: 0}

Points are the grid's cartesian product in the file's field order, numbered from 0. Each worker
process keeps the model's compiled kernels and Monte Carlo steppers for the whole sweep (one
compile per model structure, none per point). By default every plan is a cold solve from the
default guess and the Monte Carlo seed of point i is seed + i, so a point's numbers do not depend
on which worker ran it or in which order; ``warm_start: true`` starts each plan from the
worker's previous plan on the same NLP (a neighbouring point: the same optimum to the solver's
tolerance, not bit for bit, and the Monte Carlo follows that plan). A point that fails is a row
with its status, never a crashed sweep; a worker process that dies is replaced and its point run
again, and a point that kills its worker twice is a ``WORKER_DIED`` row. Rows are appended to
``results.csv`` as points finish, each whole or not at all (a stopped sweep resumes from it, a
torn last row is repaired) and the table, one row per point, is written to ``results.parquet``
at the end. One sweep at a time writes into an output folder (a lock); SIGINT / SIGTERM stop it
at once with the finished rows kept, and its workers end with it.
"""
from __future__ import annotations

import csv
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Optional

import numpy as np

from .models.tasks import load_task, load_yaml, resolve_config

RESULTS_CSV = "results.csv"
RESULTS_PARQUET = "results.parquet"
MAX_POINTS = 10_000_000  # a grid with more points is refused (a sweep that would never finish)


class SweepError(ValueError):
    """A sweep file or output folder that cannot be used (the message names the field)."""


# ---------------------------------------------------------------- the sweep file
def _axis(name: str, spec) -> list:
    """The values of one grid field: a list, or a mapping with log / linspace / range (and an
    optional prepend list, e.g. q_var = 0 before a log grid)."""
    if isinstance(spec, (list, tuple)):
        values = list(spec)
    elif isinstance(spec, dict):
        kinds = [k for k in ("log", "linspace", "range") if k in spec]
        if len(kinds) != 1:
            raise SweepError(f"grid.{name} must have exactly one of log, linspace, range (got {sorted(spec)})")
        args = spec[kinds[0]]
        if not (isinstance(args, (list, tuple)) and len(args) == 3):
            raise SweepError(f"grid.{name}.{kinds[0]} must be [start, stop, {'step' if kinds[0] == 'range' else 'n'}]")
        try:
            lo, hi, n = (float(a) for a in args)
        except (TypeError, ValueError):
            raise SweepError(f"grid.{name}.{kinds[0]} must be three numbers, got {args}") from None
        if not all(math.isfinite(v) for v in (lo, hi, n)):
            raise SweepError(f"grid.{name}.{kinds[0]} must be finite numbers, got {args}")
        count = n if kinds[0] != "range" or n <= 0 else math.floor((hi - lo) / n + 1e-9) + 1
        if count > MAX_POINTS:
            raise SweepError(f"grid.{name}.{kinds[0]} gives {count:,.0f} values, more than the limit of "
                             f"{MAX_POINTS:,} points (sooc_ros.sweep.MAX_POINTS)")
        if kinds[0] == "log":
            if lo <= 0 or hi <= 0 or n < 1 or n != int(n):
                raise SweepError(f"grid.{name}.log needs start, stop > 0 and an integer n >= 1, got {args}")
            values = np.logspace(math.log10(lo), math.log10(hi), int(n)).tolist()
        elif kinds[0] == "linspace":
            if n < 1 or n != int(n):
                raise SweepError(f"grid.{name}.linspace needs an integer n >= 1, got {args}")
            values = np.linspace(lo, hi, int(n)).tolist()
        else:
            if n <= 0:
                raise SweepError(f"grid.{name}.range needs a step > 0, got {args}")
            count = int(math.floor((hi - lo) / n + 1e-9)) + 1
            values = [round(lo + i * n, 12) for i in range(max(count, 0))]
        values = list(spec.get("prepend", [])) + values
    else:
        raise SweepError(f"grid.{name} must be a list or a mapping, got {type(spec).__name__}")
    if not values:
        raise SweepError(f"grid.{name} has no values")
    return [_number(v) for v in values]


def _number(v):
    """YAML 1.1 reads 1.0e4 (no sign in the exponent) as text: numbers written so are numbers."""
    if isinstance(v, str):
        try:
            return float(v)
        except ValueError:
            return v
    return v


@dataclass
class Sweep:
    """A loaded sweep file: the task file, the grid axes and the Monte Carlo check."""

    task: Path
    axes: dict  # field -> list of values
    samples: int = 200
    seed: int = 0
    dt: Optional[float] = None
    warm_start: bool = False
    source: Optional[Path] = None
    dt_bias: bool = False  # montecarlo.dt_bias: each point's Monte Carlo also on dt / 2 (its step's bias)

    @classmethod
    def load(cls, path) -> "Sweep":
        path = Path(path)
        try:
            cfg = load_yaml(resolve_config(path))
        except ValueError as exc:
            raise SweepError(str(exc)) from None
        if "task" not in cfg:
            raise SweepError(f"{path}: missing 'task' (a task file such as arm_reaching.yaml)")
        grid = cfg.get("grid")
        if not isinstance(grid, dict) or not grid:
            raise SweepError(f"{path}: 'grid' must map task fields to values")
        try:
            task = resolve_config(cfg["task"], resolve_config(path).parent)
        except ValueError as exc:
            raise SweepError(str(exc)) from None
        axes = {str(k): _axis(str(k), v) for k, v in grid.items()}
        size = math.prod(len(v) for v in axes.values())
        if size > MAX_POINTS:
            raise SweepError(f"grid: {size:,} points ({' x '.join(str(len(v)) for v in axes.values())}), "
                             f"more than the limit of {MAX_POINTS:,} (sooc_ros.sweep.MAX_POINTS); "
                             "split the sweep")
        mc = dict(cfg.get("montecarlo", {}))
        samples, seed = mc.get("samples", 200), mc.get("seed", 0)
        if not isinstance(samples, int) or samples < 0:
            raise SweepError(f"montecarlo.samples must be an integer >= 0, got {samples!r}")
        if not isinstance(seed, int) or seed < 0:
            raise SweepError(f"montecarlo.seed must be an integer >= 0, got {seed!r}")
        dt_bias = mc.get("dt_bias", False)
        if not isinstance(dt_bias, bool):
            raise SweepError(f"montecarlo.dt_bias must be true or false, got {dt_bias!r}")
        warm = cfg.get("warm_start", False)
        if not isinstance(warm, bool):
            raise SweepError(f"warm_start must be true or false, got {warm!r}")
        sweep = cls(task=task, axes=axes, samples=samples, seed=seed,
                    dt=float(mc["dt"]) if "dt" in mc else None, warm_start=warm, source=path,
                    dt_bias=dt_bias)
        load_task(task, sweep.point(0))  # the first point's fields must be valid task fields
        return sweep

    @property
    def size(self) -> int:
        return math.prod(len(v) for v in self.axes.values())  # Python ints: no overflow

    def point(self, index: int) -> dict:
        """The task overrides of point ``index`` (row-major over the axes in file order)."""
        for values in itertools.islice(itertools.product(*self.axes.values()), index, index + 1):
            return dict(zip(self.axes, values))
        raise IndexError(index)

    def points(self) -> Iterable[tuple]:
        for i, values in enumerate(itertools.product(*self.axes.values())):
            yield i, dict(zip(self.axes, values))

    def to_dict(self) -> dict:
        out = {"task": str(self.task), "axes": self.axes, "samples": self.samples,
               "seed": self.seed, "dt": self.dt, "warm_start": self.warm_start}
        if self.dt_bias:  # (only when on: a folder of an earlier sweep still resumes)
            out["dt_bias"] = True
        return out


# ---------------------------------------------------------------- one point
@dataclass
class Worker:
    """What a worker keeps for the whole sweep: compiled kernels per model structure and Monte
    Carlo steppers per system structure (their parameters are set per point)."""

    kernels: object = None
    steppers: dict = field(default_factory=dict)
    solvers: dict = field(default_factory=dict)  # NLPs by what a built one fixes (N, T, bounds)
    last: dict = field(default_factory=dict)  # id(solver) -> its last good plan (warm_start)

    def solver(self, problem, options: dict):
        """A Solver whose NLP serves ``problem`` (built once per structure, N, T and bounds; the
        weights, noise, m0 and P0 are passed at each solve)."""
        from .core.kernels import structure_signature

        options = {**options, "threads": 1}  # a worker owns one core: points run in parallel
        key = (structure_signature(problem, options.get("substeps", 1)), problem.N, problem.T,
               tuple(problem.u_min), tuple(problem.u_max),
               None if problem.terminal_mean is None else tuple(np.nan_to_num(problem.terminal_mean, nan=1e300)),
               tuple((tuple(np.ravel(c.lb)), tuple(np.ravel(c.ub))) for c in problem.terminal_constraints),
               json.dumps(options, sort_keys=True, default=str))
        if key not in self.solvers:
            if len(self.solvers) > 64:  # a sweep over N or T: keep the memory bounded
                self.last.pop(id(self.solvers.pop(next(iter(self.solvers)))), None)
            self.solvers[key] = self.kernels.solver(problem, **options)
        return self.solvers[key]

    def __post_init__(self) -> None:
        from .core.transcription import KernelCache

        self.kernels = self.kernels or KernelCache()

    def stepper(self, system):
        from .core.montecarlo import Stepper

        key = (system.name, system.n, system.m, system.k, system.f_p.serialize(),
               system.G_p.serialize())
        if key not in self.steppers:
            self.steppers[key] = Stepper(system)
        st = self.steppers[key]
        st.set_parameters(system.default_parameter_vector())
        return st

    def evaluate(self, sweep_dict: dict, index: int, point: dict) -> list:
        """The rows of one point (one per problem of the task: a model with alternatives has a row
        each, and ``chosen`` names the cheaper). Exceptions become a row with status ERROR."""
        from .core import monte_carlo
        from .models import endpoints as E

        base = {"point": index, **{k: _scalar(v) for k, v in point.items()}}
        try:
            spec = load_task(sweep_dict["task"], point)
        except (ValueError, TypeError) as exc:
            return [{**base, "label": "", "status": "INVALID_POINT", "success": False,
                     "message": str(exc).splitlines()[0]}]
        rows = []
        for label, problem in spec.problems.items():
            row = {**base, "label": label}
            try:
                t0 = time.perf_counter()
                solver = self.solver(problem, spec.solver)
                row["build_s"] = time.perf_counter() - t0
                warm = self.last.get(id(solver)) if sweep_dict.get("warm_start") else None
                plan = solver.solve(m0=problem.m0, P0=problem.P0, params=problem.all_parameters,
                                    warm_start=warm)
                if plan.success:
                    self.last[id(solver)] = plan  # the next point on this NLP starts from it
                row.update(status=plan.status, success=bool(plan.success),
                           method=plan.meta.get("method", ""), iterations=plan.iterations,
                           solve_time_s=plan.solve_time, cost=plan.cost,
                           effort=float(np.sum(plan.u ** 2) * problem.dt),
                           **{f"cost.{k}": v for k, v in plan.cost_terms.items()})
                model, task, ctx = spec.model_def, spec.task, spec.context
                names = E.axes(model, task, ctx, problem.system)
                std = E.predicted_std(model, task, ctx, plan.mean[-1], plan.cov[-1])
                row.update({E.key(model, f"endpoint_std_pred_{a}"): float(v) for a, v in zip(names, std)})
                row["final_var_pred"] = float(np.trace(plan.cov[-1]))
                row.update({k: v for k, v in {**spec.report(plan), **E.controls_values(model, task, ctx, plan.mean, plan.u)}.items()
                            if isinstance(v, (int, float, bool, str))})  # the model's own values
                if plan.success and sweep_dict["samples"] > 0:
                    dt = sweep_dict["dt"] or float(spec.montecarlo.get("dt", min(1e-3, problem.dt / 4)))
                    system = problem.system
                    stepper = self.stepper(system)
                    mc = monte_carlo(stepper.system, plan, samples=sweep_dict["samples"], dt=dt,
                                     seed=sweep_dict["seed"] + index, stepper=stepper,
                                     measure_dt_bias=bool(sweep_dict.get("dt_bias", False)))
                    row.update(mc_mean_error=mc.mean_error, mc_final_cov_rel_error=mc.final_cov_rel_error)
                    if mc.dt_bias is not None:  # the step's bias of the final mean, in the run's SE
                        row["mc_dt_bias_in_se"] = mc.dt_bias["max_mean_in_se"]
                    stats = E.endpoint_stats(model, task, ctx, mc.paths[:, -1], E.endpoints(model, task, ctx, plan.mean[-1]),
                                             float(spec.montecarlo.get("hit_radius", 0.01)))
                    row.update({E.key(model, f"endpoint_std_mc_{a}"): v
                                for a, v in zip(names, stats[E.key(model, "endpoint_std_mc")])})
                    row.update(hit_rate=stats["hit_rate"],
                               **{E.key(model, "endpoint_mean_error"): stats[E.key(model, "endpoint_mean_error")]})
                    row["final_var_mc"] = float(np.trace(mc.cov[-1]))
            except Exception as exc:  # noqa: BLE001 - a failed point is a row, not a crashed sweep
                row.update(status="ERROR", success=False, message=str(exc).splitlines()[0][:300])
            rows.append(row)
        if len(rows) > 1:
            ok = [r for r in rows if r.get("success")]
            chosen = min(ok, key=lambda r: r["cost"])["label"] if ok else ""
            for r in rows:
                r["chosen"] = r["label"] == chosen
        return rows


def _scalar(v):
    return json.dumps(v) if isinstance(v, (list, tuple, dict)) else v


# ---------------------------------------------------------------- backends
WORKER_DIED = "WORKER_DIED"
STRIKES = 2  # a point that ends its worker this many times is a failed row


def _died_rows(index: int, point: dict, why: str) -> list:
    return [{"point": index, **{k: _scalar(v) for k, v in point.items()}, "label": "",
             "status": WORKER_DIED, "success": False,
             "message": f"the worker running this point died {STRIKES} times ({why})"}]


def _exit_text(code) -> str:
    if code is not None and code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit status {code}"


def _die_with_parent(parent: int) -> None:
    """Linux: this process gets SIGKILL when its parent ends (PR_SET_PDEATHSIG), so a killed
    sweep leaves no worker behind; elsewhere the worker ends at its pipe's EOF."""
    import ctypes

    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        pass
    if os.getppid() != parent:  # the parent ended before the call
        os._exit(0)


def _worker_main(conn, parent: int) -> None:
    """A pool process: (job, index, point) in, (index, rows) out, until None or EOF."""
    _die_with_parent(parent)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the group: the parent stops us
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    worker = Worker()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        job, index, point = msg
        conn.send((index, worker.evaluate(job, index, point)))


class _Pool:
    """``workers`` spawned processes, one point each at a time (so a dead process names its
    point); a dead one is replaced and its point re-run, and a point that ended its worker
    STRIKES times becomes a failed row. Points are taken from the iterator as workers free up."""

    def __init__(self, workers: int) -> None:
        import multiprocessing as mp

        self.ctx = mp.get_context("spawn")  # no forked CasADi / thread state
        self.procs: list = []
        self.n = workers

    def _start(self):
        parent, child = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker_main, args=(child, os.getpid()), daemon=True,
                                name="sooc-sweep-worker")
        proc.start()
        child.close()
        entry = [proc, parent, None]  # process, its end of the pipe, (index, point) it runs
        self.procs.append(entry)
        return entry

    def run(self, job: dict, todo, on_rows) -> None:
        from multiprocessing.connection import wait

        todo = iter(todo)
        retry: list = []  # points whose worker died once, run again first
        strikes: dict = {}

        def take():
            return retry.pop(0) if retry else next(todo, None)

        def give(entry, item) -> None:
            entry[2] = item
            entry[1].send((job, item[0], item[1]))

        for _ in range(self.n):
            item = take()
            if item is None:
                break
            give(self._start(), item)
        while True:
            busy = [e for e in self.procs if e[2] is not None]
            if not busy:
                break
            ready = set(wait([e[1] for e in busy] + [e[0].sentinel for e in busy], timeout=0.5))
            for entry in busy:
                proc, conn, (index, point) = entry
                if conn not in ready and proc.sentinel not in ready:
                    continue
                try:
                    result = conn.recv() if conn.poll() else None
                except (EOFError, OSError):
                    result = None
                if result is not None:  # a point done: the next one for this worker
                    entry[2] = None
                    on_rows(result[1])
                    item = take()
                    if item is not None:
                        give(entry, item)
                    continue
                if proc.is_alive() and proc.sentinel not in ready:
                    continue
                proc.join(1.0)  # the worker died running this point: a fresh one takes over
                self.procs.remove(entry)
                conn.close()
                strikes[index] = strikes.get(index, 0) + 1
                if strikes[index] >= STRIKES:
                    on_rows(_died_rows(index, point, _exit_text(proc.exitcode)))
                else:
                    retry.insert(0, (index, point))
                item = take()
                if item is not None:
                    give(self._start(), item)

    def close(self, force: bool = False) -> None:
        for proc, conn, _ in self.procs:
            try:
                if force:
                    proc.kill()
                else:
                    conn.send(None)
            except (OSError, ValueError):
                pass
        for proc, conn, _ in self.procs:
            proc.join(0.2 if force else 5.0)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
            conn.close()
        self.procs = []


def run_local(sweep: Sweep, todo, workers: int, on_rows) -> None:
    """Points on a process pool of this machine (``workers`` processes; 1: in this process).
    ``todo`` may be lazy: points are taken as workers free up."""
    job = sweep.to_dict()
    if workers <= 1:
        w = Worker()
        for i, p in todo:
            on_rows(w.evaluate(job, i, p))
        return
    pool = _Pool(workers)
    try:
        pool.run(job, todo, on_rows)
    finally:
        pool.close(force=True)


def run_ray(sweep: Sweep, todo, workers: int, address: Optional[str], on_rows) -> None:
    """Points on a Ray cluster (``address``, or a local one started for the run) by ``workers``
    actors, each keeping its compiled kernels for the whole sweep. A dead actor is restarted
    by Ray and its point retried once; a point whose actor died twice is a failed row."""
    try:
        import ray
        from ray.exceptions import RayActorError
    except ImportError:
        raise SweepError("--backend ray needs Ray: pip install 'ray>=2'") from None
    started = not ray.is_initialized()
    guard = None
    if started:
        main = threading.current_thread() is threading.main_thread()
        ours = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
        ray.init(address=address, num_cpus=None if address else max(1, workers),
                 include_dashboard=False, log_to_driver=False)
        for sig, handler in ours.items():  # Ray's core worker replaces them (a stack dump, exit 15)
            signal.signal(sig, handler)
        if address is None:
            guard = _reaper()
    try:
        Actor = ray.remote(num_cpus=1, max_restarts=-1, max_task_retries=STRIKES - 1)(_RayWorker)
        actors = [Actor.remote() for _ in range(max(1, workers))]
        job = sweep.to_dict()
        pending = {}
        queue = iter(todo)
        for a in actors:
            item = next(queue, None)
            if item is not None:
                pending[a.evaluate.remote(job, *item)] = (a, item)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            a, (i, p) = pending.pop(done[0])
            try:
                rows = ray.get(done[0])
            except RayActorError as exc:
                rows = _died_rows(i, p, f"Ray: {type(exc).__name__}")
            on_rows(rows)
            item = next(queue, None)
            if item is not None:
                pending[a.evaluate.remote(job, *item)] = (a, item)
    finally:
        if started:
            ray.shutdown()
        if guard is not None:
            guard.kill()  # nothing left to reap
            guard.wait()


# The local Ray instance's reaper: it notes this process's descendants (gcs_server, raylet, their
# agents and the workers) every REAP_PERIOD seconds and, told by the kernel that this process
# died (PR_SET_PDEATHSIG, SIGKILL included), kills those still running (the same start time:
# not a reused pid). Ray stops its server and raylet then, but its agents ran on for minutes.
REAP_PERIOD = 0.5
_REAPER = r'''
import ctypes, os, signal, sys, time
parent = int(sys.argv[1])
ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
if os.getppid() != parent:
    sys.exit(0)
def table():
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    st = fh.read()
            except OSError:
                continue
            rest = st[st.rindex(")") + 2:].split()
            out[int(d)] = (int(rest[1]), rest[19])  # parent, start time
    return out
seen = {}
def note():
    t, todo = table(), [parent]
    while todo:
        p = todo.pop()
        for c, (pp, start) in t.items():
            if pp == p and c != os.getpid():  # the whole tree each time: workers come later
                seen[c] = start
                todo.append(c)
def reap(*_):
    t = table()
    for pid, start in seen.items():
        if pid in t and t[pid][1] == start:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
    os._exit(0)
signal.signal(signal.SIGTERM, reap)
while True:
    note()
    time.sleep(float(sys.argv[2]))
'''


def _reaper() -> Optional[subprocess.Popen]:
    """The reaper of this process's local Ray instance (Linux), None elsewhere."""
    if not Path("/proc/self/stat").is_file():
        return None
    return subprocess.Popen([sys.executable, "-I", "-S", "-c", _REAPER, str(os.getpid()), str(REAP_PERIOD)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


class _RayWorker:
    def __init__(self) -> None:
        os.environ.setdefault("OMP_NUM_THREADS", "1")
        self.worker = Worker()

    def evaluate(self, job, index, point):
        return self.worker.evaluate(job, index, point)


# ---------------------------------------------------------------- output
def read_rows(path: Path) -> tuple[list, list, bool]:
    """(columns, rows, clean) of a results.csv: a torn last line (a write cut short by a full
    disk or a kill) is left out, as is any row whose field count is not the header's, and a
    point's later row replaces its earlier one; ``clean`` is False when something was left out."""
    raw = path.read_bytes()
    clean = not raw or raw.endswith(b"\n")
    if not clean:
        raw = raw[:raw.rfind(b"\n") + 1]
    text = raw.decode("utf-8", errors="replace")
    reader = csv.DictReader(text.splitlines(keepends=True))
    columns = list(reader.fieldnames or [])
    rows: dict = {}
    for r in reader:
        if None in r or None in r.values() or not str(r.get("point", "")).isdigit():
            clean = False  # too many or too few fields: a row written onto a torn one
            continue
        key = (int(r["point"]), r.get("label", ""))
        clean = clean and key not in rows
        rows[key] = dict(r)
    return columns, list(rows.values()), clean


def done_points(out: Path) -> set:
    """Point numbers already in out/results.csv (a resumed sweep skips them)."""
    path = out / RESULTS_CSV
    if not path.is_file():
        return set()
    return {int(r["point"]) for r in read_rows(path)[1]}


class RowWriter:
    """Appends rows to results.csv as they come, each batch whole or not at all (one write,
    fsync'd; a write cut short is truncated away); the header is the union of the keys seen (a
    new column rewrites the file once, through a temporary file). An existing file's torn tail
    or malformed rows are repaired at the start (``repaired``)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.rows: list = []
        self.columns: list = []
        self.repaired = False
        if path.is_file():
            self.columns, self.rows, clean = read_rows(path)
            if not clean:
                self.repaired = True
                self._rewrite()

    def add(self, rows: list) -> None:
        new = [k for r in rows for k in r if k not in self.columns]
        columns = list(self.columns)
        for k in new:
            if k not in columns:
                columns.append(k)
        if new or not self.path.is_file():
            self._rewrite(columns, self.rows + rows)
        else:
            self._append(rows)
        self.columns = columns
        self.rows.extend(rows)

    def _append(self, rows: list) -> None:
        import io

        buf = io.StringIO()
        w = csv.DictWriter(buf, self.columns)
        for r in rows:
            w.writerow(r)
        data = memoryview(buf.getvalue().encode())
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        try:
            start = os.fstat(fd).st_size
            try:
                while data:
                    data = data[os.write(fd, data):]
                os.fsync(fd)
            except OSError:
                try:
                    os.ftruncate(fd, start)  # not half a row: the next start would find it
                except OSError:
                    pass  # read_rows leaves the torn tail out
                raise
        finally:
            os.close(fd)

    def _rewrite(self, columns: Optional[list] = None, rows: Optional[list] = None) -> None:
        columns = self.columns if columns is None else columns
        rows = self.rows if rows is None else rows
        tmp = self.path.with_suffix(".csv.tmp")
        try:
            with tmp.open("w", newline="") as fh:
                w = csv.DictWriter(fh, columns)
                w.writeheader()
                for r in rows:
                    w.writerow(r)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, self.path)
        except OSError:
            tmp.unlink(missing_ok=True)
            raise


def table(out: Path) -> list:
    """The rows of out/results.csv with numbers parsed, one per point and label, sorted so."""
    rows = [{k: _parse(v) for k, v in r.items()} for r in read_rows(out / RESULTS_CSV)[1]]
    return sorted(rows, key=lambda r: (r["point"], str(r.get("label", ""))))


class OutputLock:
    """An exclusive lock on a sweep's --out folder (flock on out/.sweep.lock, released when the
    process ends however it ends): a second sweep into the same folder is refused."""

    def __init__(self, out: Path) -> None:
        import fcntl

        self.path = out / ".sweep.lock"
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(self.fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(self.fd)
            raise SweepError(f"{out} is in use by another sweep (pid {holder}); wait for it to "
                             "finish or choose another --out") from None
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, str(os.getpid()).encode(), 0)

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _parse(v: str):
    if v in ("", None):
        return None
    if v in ("True", "False"):
        return v == "True"
    try:
        f = float(v)
    except ValueError:
        return v
    return int(f) if f.is_integer() and "." not in v and "e" not in v.lower() else f


def write_parquet(rows: list, path: Path) -> Optional[Path]:
    """The table as Parquet (pyarrow); None when pyarrow is not installed."""
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return None
    columns = sorted({k for r in rows for k in r}, key=lambda k: (k != "point", k))
    data = {k: [r.get(k) for r in rows] for k in columns}
    for k, vals in data.items():  # one type per column: mixed numbers and text become text
        kinds = {type(v) for v in vals if v is not None}
        if len(kinds) > 1 and not kinds <= {int, float}:
            data[k] = [None if v is None else str(v) for v in vals]
        elif kinds == {int, float}:
            data[k] = [None if v is None else float(v) for v in vals]
    pq.write_table(pa.table(data), path)
    return path


# ---------------------------------------------------------------- the command
class SweepStopped(BaseException):
    """SIGINT or SIGTERM stopped the sweep (not an Exception: a point's ``except Exception``
    does not turn it into a row); the rows finished so far are in results.csv."""

    def __init__(self, signum: int, done: int, size: int, out: Path) -> None:
        self.signum = signum
        super().__init__(f"stopped by {signal.Signals(signum).name} with {done} of {size} points in "
                         f"{out / RESULTS_CSV}; --resume continues the sweep")


def run(sweep: Sweep, out: Path, backend: str = "local", workers: int = 2,
        address: Optional[str] = None, resume: bool = False, progress: bool = True) -> dict:
    if backend not in ("local", "ray"):
        raise SweepError(f"--backend must be local or ray, got {backend!r}")
    out.mkdir(parents=True, exist_ok=True)
    lock = OutputLock(out)  # one sweep at a time into a folder
    try:
        return _run_locked(sweep, out, backend, workers, address, resume, progress)
    finally:
        lock.release()


def _run_locked(sweep, out, backend, workers, address, resume, progress) -> dict:
    manifest = out / "sweep.json"
    job = sweep.to_dict()
    if manifest.is_file():
        old = json.loads(manifest.read_text())
        if not resume:
            raise SweepError(f"{out} already holds a sweep; pass --resume to continue it or choose "
                             "another --out")
        if old != job:
            raise SweepError(f"{out} holds another sweep (its sweep.json differs); choose another --out")
    elif (out / RESULTS_CSV).exists():
        raise SweepError(f"{out}/{RESULTS_CSV} exists without sweep.json; choose another --out")
    manifest.write_text(json.dumps(job, indent=1))
    writer = RowWriter(out / RESULTS_CSV)  # repairs a torn tail first
    done = {int(r["point"]) for r in writer.rows}
    todo = ((i, p) for i, p in sweep.points() if i not in done)  # lazy: any grid size
    ran: set = set()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=sweep.size, initial=len(done), unit="point", desc="sweep", dynamic_ncols=True)
    t0 = time.perf_counter()

    def on_rows(rows):
        now = time.perf_counter() - t0
        for r in rows:
            r["finished_s"] = now  # since this run started (throughput without the start-up)
        try:
            writer.add(rows)
        except OSError as exc:  # a full disk, the file size limit (ulimit -f): the rows so far are whole
            raise SweepError(
                f"{writer.path}: {exc.strerror or exc} after {len(done) + len(ran)} of {sweep.size} points "
                "(their rows are whole); make room and run it again with --resume") from None
        ran.add(rows[0]["point"])
        if bar is not None:
            bar.update(1)

    def stop(signum, _frame):
        raise SweepStopped(signum, len(done) + len(ran), sweep.size, out)

    main = threading.current_thread() is threading.main_thread()
    previous = {sig: signal.signal(sig, stop) for sig in (signal.SIGINT, signal.SIGTERM)} if main else {}
    try:
        if backend == "local":
            run_local(sweep, todo, workers, on_rows)
        else:
            run_ray(sweep, todo, workers, address, on_rows)
    except KeyboardInterrupt:  # a SIGINT that came before the handler
        raise SweepStopped(signal.SIGINT, len(done) + len(ran), sweep.size, out) from None
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    rows = table(out)
    parquet = write_parquet(rows, out / RESULTS_PARQUET)
    return {"points": sweep.size, "ran": len(ran), "resumed_from": len(done), "wall_s": wall,
            "points_per_s": len(ran) / wall if wall > 0 and ran else None,
            "failed": sum(1 for r in rows if not r.get("success")),
            "csv": str(out / RESULTS_CSV), "parquet": str(parquet) if parquet else None,
            "repaired": writer.repaired}
