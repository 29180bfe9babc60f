"""The naive baselines: a problem transcribed by hand as a CasADi ``Opti`` user would write it, RK4
multiple shooting on (m, full n x n P), expanded SX, exact Hessian, solved by Ipopt or by fatrop
(casadi's structure-exploiting interior-point OCP solver); ``storage="vech"`` keeps only P's upper
triangle as variables (n (n + 1) / 2 of them, as our NLP does), the rest of the transcription the
same. Variables are declared in stage order (x0, u0, x1, u1, ..., xN with x = [m; vec P]) and each interval's constraints follow its dynamics
(x0 = m0, P0 after the first block), terminal constraints last: fatrop's structure detection needs
that order; Ipopt does not mind it.

A baseline is reported as what it is (issue 39): its construction (Opti and its solver made), its
first solve (which includes Opti's bake, the SX expansion and every derivative function's
construction) and its steady re-solve (the built problem solved again from the same initial
guess), so that a speedup can be quoted against the steady re-solve.
"""
from __future__ import annotations

import sys
import tempfile
import time
from dataclasses import dataclass
from typing import Optional

import casadi as ca
import numpy as np

from ..core.kernels import terminal_constraints
from ..core.params import call_with_params
from .common import stat

__all__ = ["OptiBaseline", "RemoteBaseline", "SOLVERS", "STORAGES", "section_baselines"]

SOLVERS = ("ipopt", "fatrop")
STORAGES = ("full", "vech")  # the covariance variables: all n x n entries, or the upper triangle
MAX_ITER = 1000  # fatrop's iteration limit
BASELINE_TIMEOUT = 300.0  # s a baseline's solve may take in section baselines before it is stopped
BASELINE_TIMEOUT_TINY = 8.0  # --tiny: fatrop on the arm does not finish at N = 8 (the test checks its status)
SETTLE_S = 0.3  # s of idle before each side's timed solves in a round (see _point)
OURS_PER_ROUND = 3  # our cold plans and warm re-plans per round, back to back


@dataclass
class Solved:
    seconds: float
    iterations: int
    cost: float
    status: str  # Ipopt's return status, or fatrop's return flag ("0": success)
    success: bool


class OptiBaseline:
    """problem (core.Problem) as an Opti NLP for ``solver`` (ipopt or fatrop), at tolerance tol
    (ipopt_options: the task file's Ipopt options, given to Ipopt as to our solver), the covariance
    stored as ``storage`` (STORAGES). construction_s: the time to make it; solve() solves from the
    initial guess (the task's start held, u = 0)."""

    def __init__(self, problem, solver: str = "ipopt", tol: float = 1e-8, ipopt_options=None,
                 storage: str = "full") -> None:
        if solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")
        if storage not in STORAGES:
            raise ValueError(f"storage must be one of {STORAGES}, got {storage!r}")
        t0 = time.perf_counter()
        pb, s = problem, problem.system
        n, nu, N, h = s.n, s.m, pb.N, pb.dt
        self.solver = solver
        opti = ca.Opti()
        pvals = {k: ca.DM(v) for k, v in pb.all_parameters.items()}
        ps = ca.vertcat(*[ca.DM(v) for v in s.parameters.values()]) if s.parameters else ca.DM(0, 1)
        m, P, u, t = ca.MX.sym("m", n), ca.MX.sym("P", n, n), ca.MX.sym("u", nu), ca.MX.sym("t")
        f = s.f_p(m, u, t, ps)
        G = s.G_p(m, u, t, ps)
        A = ca.jacobian(f, m)
        running = pb.cost_terms("running")
        l = sum((call_with_params(fn, (m, P, u, t), pvals) for fn in running.values()), ca.MX(0))
        rhs = ca.Function("rhs", [m, P, u, t], [f, A @ P + P @ A.T + G @ G.T, l])
        upper = [(i, j) for j in range(n) for i in range(j + 1)]  # vech order, as the kernels'
        tri = [i + n * j for i, j in upper]  # their places in vec(P)
        if storage == "full":
            def store(M):
                return ca.vec(M)  # all n x n entries, column-major

            def unstore(v):
                return ca.reshape(v, n, n)
        else:  # one index node each way: the upper triangle of vec(M), and P's entries from it
            full = [upper.index((min(i, j), max(i, j))) for j in range(n) for i in range(n)]

            def store(M):
                return ca.vec(M)[tri]

            def unstore(v):
                return ca.reshape(v[full], n, n)
        X, U = [], []
        for k in range(N + 1):  # stage order: x0, u0, x1, u1, ..., xN
            X.append(opti.variable(n + (n * n if storage == "full" else len(upper))))
            if k < N:
                U.append(opti.variable(nu))
        J = 0
        for k in range(N):
            mk, Pk = X[k][:n], unstore(X[k][n:])
            tk = k * h
            k1 = rhs(mk, Pk, U[k], tk)
            k2 = rhs(mk + h / 2 * k1[0], Pk + h / 2 * k1[1], U[k], tk + h / 2)
            k3 = rhs(mk + h / 2 * k2[0], Pk + h / 2 * k2[1], U[k], tk + h / 2)
            k4 = rhs(mk + h * k3[0], Pk + h * k3[1], U[k], tk + h)
            mn = mk + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            Pn = Pk + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
            opti.subject_to(X[k + 1] == ca.vertcat(mn, store(Pn)))
            if k == 0:
                opti.subject_to(X[0] == ca.vertcat(ca.DM(pb.m0), store(ca.DM(np.asarray(pb.P0, float)))))
            J += h / 6 * (k1[2] + 2 * k2[2] + 2 * k3[2] + k4[2])
            lo, hi = np.asarray(pb.u_min, float), np.asarray(pb.u_max, float)
            if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
                opti.subject_to(opti.bounded(lo, U[k], hi))
        mN, PN = X[N][:n], unstore(X[N][n:])
        J += sum((call_with_params(fn, (mN, PN), pvals) for fn in pb.cost_terms("terminal").values()), 0)
        zN = ca.vertcat(mN, ca.vec(PN)[tri])  # vech, as the kernels'
        for expr, lb, ub, _ in terminal_constraints(pb, zN, pvals):
            lb, ub = np.asarray(lb, float).reshape(-1), np.asarray(ub, float).reshape(-1)
            if np.array_equal(lb, ub):
                opti.subject_to(ca.vec(expr) == lb)
            else:
                opti.subject_to(opti.bounded(lb, ca.vec(expr), ub))
        opti.minimize(J)
        P0 = np.asarray(pb.P0, float)
        x0 = np.concatenate([pb.m0, np.asarray(store(ca.DM(P0))).reshape(-1)])
        self._guess = [(x, x0) for x in X] + [(v, np.zeros(nu)) for v in U]
        if solver == "ipopt":
            opti.solver("ipopt", {"expand": True, "print_time": False},
                        {"print_level": 0, "sb": "yes", "tol": tol, "hessian_approximation": "exact",
                         **dict(ipopt_options or {})})
        else:
            opti.solver("fatrop", {"expand": True, "structure_detection": "auto", "print_time": False,
                                   "fatrop": {"tol": tol, "print_level": 0, "max_iter": MAX_ITER}})
        self.opti, self.J = opti, J
        self.construction_s = time.perf_counter() - t0

    def solve(self) -> Solved:
        for var, value in self._guess:
            self.opti.set_initial(var, value)
        t0 = time.perf_counter()
        try:
            sol = self.opti.solve_limited()
            value = sol.value
        except RuntimeError:  # a status solve_limited does not accept (fatrop's are all '1'): read it
            value = self.opti.debug.value
        took = time.perf_counter() - t0
        st = self.opti.stats()
        if self.solver == "fatrop":  # casadi maps every fatrop flag but success to return_status '1'
            fs = st.get("fatrop", {}) if isinstance(st.get("fatrop"), dict) else {}
            status = str(fs.get("return_flag", st.get("return_status")))
        else:
            status = str(st.get("return_status"))
        return Solved(took, int(st.get("iter_count", -1)), float(value(self.J)), status, bool(st.get("success")))


class RemoteBaseline:
    """An OptiBaseline in a child process of its own (forked: it inherits the problem), so that a
    solve that does not return (fatrop has run for more than 10 minutes on the arm at N = 8) is
    stopped after ``timeout`` s: solve() then returns None and the child is gone."""

    def __init__(self, problem, solver: str, timeout: float, **options) -> None:
        import multiprocessing as mp

        self.timeout, self.alive = float(timeout), True
        self._conn, child = mp.get_context("fork").Pipe()
        self._proc = mp.get_context("fork").Process(target=self._serve, args=(child, problem, solver, options),
                                                    daemon=True)
        self._proc.start()
        got = self._get()
        self.construction_s = got if got is not None else float("nan")

    @staticmethod
    def _serve(conn, problem, solver, options) -> None:
        b = OptiBaseline(problem, solver, **options)
        conn.send(b.construction_s)
        while conn.recv() == "solve":
            conn.send(b.solve())

    def _get(self):
        if self.alive and self._conn.poll(self.timeout):
            return self._conn.recv()
        self.close()
        return None

    def solve(self) -> Optional[Solved]:
        if not self.alive:
            return None
        self._conn.send("solve")
        return self._get()

    def close(self) -> None:
        if self.alive:
            self.alive = False
            self._proc.kill()
            self._proc.join(5)


# ------------------------------------------------------------------ section baselines
def _problems(args):
    """(name, task solver options, problem, warm-start perturbation of m0) of the section: the arm,
    the chain of k = 3 and 5 masses (k = 2 with --tiny) and, without --tiny, the urdf model's planar
    arm (its task file; the UR5's and the Panda's expanded SX Opti problems are too large)."""
    from ..models import chain
    from ..models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"N": args.N, "q_var": 1e4})
    d = np.deg2rad(2.0)
    out = [("arm", spec.solver, spec.problem, np.array([d, -d, 0.0, 0.0]))]
    for k in ((2,) if args.tiny else (3, 5)):
        pb = chain.problem(chain.ChainTask(k=k))
        dm = np.zeros(pb.system.n)
        dm[0] = 1e-3
        out.append((f"chain_k{k}", {"ipopt": {"nlp_scaling_method": "none"}}, pb, dm))
    if not args.tiny:
        robot = load_task("planar2.yaml")
        dm = np.zeros(robot.problem.system.n)
        dm[0] = np.deg2rad(1.0)
        out.append(("planar2", robot.solver, robot.problem, dm))
    return out


def _variants(tiny: bool) -> list[tuple[str, str, str]]:
    """(key, solver, storage) of the baselines at each problem: Ipopt and fatrop on the full P and,
    without --tiny, on its upper triangle (keys ipopt_vech, fatrop_vech)."""
    storages = STORAGES[:1] if tiny else STORAGES
    return [(solver if st == "full" else f"{solver}_{st}", solver, st) for st in storages for solver in SOLVERS]


def _point(name, opts, pb, dm, repeats: int, timeout: float, variants) -> dict:
    """One problem: ours (build from a warm cache, cold solve, warm re-plan) and the Opti
    baselines of variants (construction, first solve, steady re-solve; a baseline's solve that
    takes more than timeout s is stopped and reported), the timed solves interleaved."""
    from ..core import Solver

    Solver(pb, **{**opts, "codegen": True})  # compiles into the cache: not timed
    t0 = time.perf_counter()
    ours = Solver(pb, **{**opts, "codegen": True})
    build = time.perf_counter() - t0
    base = {}
    for key, solver, storage in variants:
        b = RemoteBaseline(pb, solver, timeout, ipopt_options=opts.get("ipopt", {}), storage=storage)
        first = b.solve()
        base[key] = {"obj": b, "construction_s": b.construction_s, "steady": [],
                        "first_solve_s": first.seconds if first else None,
                        "iterations": first.iterations if first else None,
                        "status": first.status if first else f"no answer within {timeout:g} s",
                        "success": bool(first and first.success), "cost": first.cost if first else None}
    cold, warm, plan = [], [], None
    for r in range(max(1, repeats)):  # interleaved rounds: every side sees the same machine
        # each side's steady state: a short settle after the other side's solves (a child that
        # has just answered may still be freeing its memory on the other core), then our solves
        # back to back, as the baseline's re-solves run back to back in its process
        time.sleep(SETTLE_S)
        for i in range(OURS_PER_ROUND):
            plan = ours.solve()
            cold.append(plan.solve_time)
            w = ours.solve(m0=plan.mean[0] + (dm if (r + i) % 2 == 0 else -dm), warm_start=plan)
            warm.append(w.solve_time)
        for key in base:
            time.sleep(SETTLE_S)
            got = base[key]["obj"].solve()
            if got is not None:
                base[key]["steady"].append(got.seconds)
    out = {"n": pb.system.n, "ours_build_from_cache_s": build, "ours_cold_solve_s": stat(cold),
           "ours_warm_replan_s": stat(warm), "ours_method": plan.meta.get("method"),
           "ours_iterations": plan.iterations, "ours_cost": plan.cost}
    for key, b in base.items():
        b["obj"].close()
        if not b["steady"] or b["first_solve_s"] is None:
            out[key] = {"construction_s": b["construction_s"], "status": b["status"], "success": False}
            continue
        steady = stat(b["steady"])
        out[key] = {"construction_s": b["construction_s"], "first_solve_s": b["first_solve_s"],
                       "steady_resolve_s": steady, "iterations": b["iterations"], "status": b["status"],
                       "success": b["success"], "cost_gap": abs(b["cost"] - plan.cost) / abs(plan.cost),
                       "cold_speedup": steady["median"] / out["ours_cold_solve_s"]["median"],
                       "warm_speedup": steady["median"] / out["ours_warm_replan_s"]["median"],
                       # what a user waits for on a fresh start, cache warm on our side
                       "first_plan_speedup": (b["construction_s"] + b["first_solve_s"])
                       / (build + out["ours_cold_solve_s"]["median"])}
    return out


def section_baselines(args) -> dict:
    """The arm, the chain of k = 3 and 5 masses and the planar robot arm (N = 60): our cold plan
    and warm re-plan against the steady re-solve of the same problem written as an Opti user
    would, solved by Ipopt (same options as ours) and by fatrop (same tolerance, 1e-8), with the
    full covariance and with its upper triangle as variables, and our build from a warm cache plus
    cold plan against the baseline's construction plus first solve."""
    import os

    if args.no_baseline:
        return {"skipped": "--no-baseline"}
    cache = tempfile.mkdtemp(prefix="sooc_bench_baselines_")
    old = os.environ.get("SOOC_CACHE_DIR")
    os.environ["SOOC_CACHE_DIR"] = cache
    try:
        out = {}
        for name, opts, pb, dm in _problems(args):
            out[name] = _point(name, opts, pb, dm, args.repeats,
                               BASELINE_TIMEOUT_TINY if args.tiny else BASELINE_TIMEOUT, _variants(args.tiny))
            print(f"[bench] baselines {name}: " + ", ".join(
                f"{k} {v['cold_speedup']:.1f}x" for k, v in out[name].items()
                if isinstance(v, dict) and "cold_speedup" in v), file=sys.stderr, flush=True)
        return out
    finally:
        if old is None:
            os.environ.pop("SOOC_CACHE_DIR")
        else:
            os.environ["SOOC_CACHE_DIR"] = old
