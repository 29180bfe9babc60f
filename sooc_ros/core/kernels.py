"""The compiled code of a problem structure: one interval, the terminal node, their derivatives and
the Riccati stage step, as functions of every number a user may change.

Every kernel takes the interval's start time t, its length h and the parameter vector p (the
problem's parameters, then the system's: weights, noise magnitudes, targets) as inputs, so the
generated C depends on the model's structure only: the dynamics, the dispersion, the propagation,
the functional form of the costs and constraints, and the RK4 substeps. N, T, weights, noise,
bounds, m0 and P0 are run-time values; core.structured assembles the NLP over N intervals from
these kernels in milliseconds, without a compiler. The code-generation cache is keyed by a hash of
the generated source, hence by the structure: a second structure compiles its own kernels once.

Kernel signatures (nz = n + n(n+1)/2, nh path constraints per node, nT terminal constraints):

- stage (z, u, t, h, p) -> (z_next, l, h_path): RK4 of the moment ODE with the running-cost
  quadrature; l the interval's running cost (scalar);
- stage_terms (z, u, t, h, p) -> each running-cost term's integral over the interval;
- stage_jac -> (d z_next / d(z, u), d h_path / d(z, u)); stage_grad -> dl/d(z, u);
  stage_hess (.., lam, mu, sigma) -> upper triangle of the stage Lagrangian's Hessian
  sigma l - lam' z_next + mu' h_path in (z, u);
- terminal (z_N, p) -> (phi, c_T), terminal_terms, term_jac, term_hess likewise;
- riccati_bwd, riccati_fwd, newton_node, newton_stage: the per-stage pieces of the Newton step
  (core.riccati). Above RICCATI_GENERATED_MAX_NZ mean and covariance states riccati_bwd is not
  generated code but dense numeric blocks (core.riccati_dense): generated, it grows as nz^2.65.
"""
from __future__ import annotations

import dataclasses
import hashlib
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import casadi as ca
import numpy as np

from .errors import InvalidProblem
from . import validation as V
from .codegen import usable
from .covariance import mean_diagonal, n_vech, unvech, vech
from .composed import composable, composed_kernels, model_function
from .integrate import rk4, rk4_congruent, rk4_midpoint
from .moments import moment_rhs, moment_terms
from .params import call_with_params, layout, split
from .problem import Problem

KERNELS = ("stage", "stage_terms", "stage_jac", "stage_grad", "stage_hess", "terminal",
           "terminal_terms", "term_jac", "term_hess", "riccati_bwd", "riccati_fwd",
           "newton_node", "newton_stage")
# the largest stage (nz) whose Riccati backward step is generated code; above it the step runs on
# numeric dense blocks (core.riccati_dense). Where the two cross is measured by `sooc bench`'s
# state_scaling section.
RICCATI_GENERATED_MAX_NZ = 20
RICCATI_CHOICES = ("auto", "generated", "numeric")
# how the step's Jacobian and Hessian are made: 'expanded' (one SX graph, core.kernels) or
# 'composed' (an MX graph of the model's small functions, core.composed); 'auto' composes where
# core.composed.composable allows it and the model's function (f, df/dx, G G^T) has more than
# COMPOSED_MIN_MODEL_OPS SX operations
DERIVATIVE_CHOICES = ("auto", "expanded", "composed")
COMPOSED_MIN_MODEL_OPS = 5_000


def terminal_constraints(problem: Problem, zN, pd) -> list:
    """[(expr, lb, ub, name)] of the terminal constraints on z_N = (m_T, vech P_T), in g order.
    The expressions are structure, the bounds run-time numbers."""
    pb, n = problem, problem.system.n
    mT, PT = zN[:n], unvech(zN[n:], n)
    out = []
    if pb.terminal_mean is not None:
        idx = [i for i in range(n) if not np.isnan(pb.terminal_mean[i])]
        if idx:
            out.append((ca.vertcat(*[mT[i] for i in idx]), pb.terminal_mean[idx],
                        pb.terminal_mean[idx], "terminal_mean"))
    if pb.terminal_mean_lb is not None or pb.terminal_mean_ub is not None:
        lb = pb.terminal_mean_lb if pb.terminal_mean_lb is not None else np.full(n, -np.inf)
        ub = pb.terminal_mean_ub if pb.terminal_mean_ub is not None else np.full(n, np.inf)
        out.append((mT, lb, ub, "terminal_mean_bounds"))
    for c in pb.terminal_constraints:
        out.append((call_with_params(c.fn, (mT, PT), pd), c.lb, c.ub, c.name))
    for W, c in pb.terminal_cov_trace:
        out.append((ca.trace(ca.mtimes(ca.DM(np.asarray(W, float)), PT)), -np.inf, float(c),
                    "terminal_cov_trace"))
    for i, j, lb, ub in pb.terminal_cov_bounds:
        out.append((PT[int(i), int(j)], lb, ub, f"terminal_cov[{int(i)},{int(j)}]"))
    return out


def fingerprint(problem: Problem) -> str:
    """A hash of the model's expressions with every parameter symbolic: the moment ODE, each cost
    term and each constraint. Two problems with the same fingerprint compile to the same kernels
    (about 10 ms for the arm)."""
    pb, s = problem, problem.system
    n, nz = s.n, s.n + n_vech(s.n)
    lay = layout(pb.all_parameters)
    z, u, t = ca.SX.sym("z", nz), ca.SX.sym("u", s.m), ca.SX.sym("t")
    p = ca.SX.sym("p", sum(sz for _, sz in lay.values()))
    pd = split(p, lay)
    m, P = z[:n], unvech(z[n:], n)
    n_user = sum(v.size for v in pb.parameters.values())
    out = [moment_rhs(s, pb.propagation)(z, u, t, p[n_user:])]
    out += [ca.SX(call_with_params(fn, (m, P, u, t), pd)) for fn in pb.cost_terms("running").values()]
    out += [ca.SX(call_with_params(fn, (m, P), pd)) for fn in pb.cost_terms("terminal").values()]
    out += [ca.vec(ca.SX(e)) for e, *_ in terminal_constraints(pb, z, pd)]
    out += [ca.vec(ca.SX(call_with_params(c.fn, (m, u, t), pd))) for c in pb.path_constraints]
    f = ca.Function("fingerprint", [z, u, t, p], out)
    return hashlib.sha256(f.serialize().encode()).hexdigest()[:20]


def structure_signature(problem: Problem, substeps: int) -> tuple:
    """What kernels built for ``problem`` must share with another problem to serve it: sizes,
    parameter layout, term and constraint names, and the expressions' fingerprint."""
    pb, s = problem, problem.system
    fixed = None if pb.terminal_mean is None else tuple(np.isnan(pb.terminal_mean).tolist())
    return (fingerprint(pb), s.name, s.n, s.m, s.k, pb.propagation, pb.covariance_step, int(substeps),
            tuple((k, v.size) for k, v in pb.all_parameters.items()),
            tuple(pb.cost_terms("running")), tuple(pb.cost_terms("terminal")), fixed,
            pb.terminal_mean_lb is not None or pb.terminal_mean_ub is not None,
            tuple(c.name for c in pb.terminal_constraints), len(pb.terminal_cov_trace),
            tuple((int(e[0]), int(e[1])) for e in pb.terminal_cov_bounds),
            tuple(c.name for c in pb.path_constraints))


@dataclass
class StageKernels:
    """The kernels of one problem structure (see the module docstring), compiled or as CasADi SX."""

    functions: dict
    nz: int
    m: int
    nh: int
    nT: int
    npar: int
    param_layout: dict
    running_terms: tuple
    terminal_terms: tuple
    signature: tuple
    sparsity: dict  # Jz, Jh, Hs, JcT, HT
    compiled: bool = False
    compiled_now: bool = False
    compile_time: float = 0.0
    build_time: float = 0.0
    libraries: list = field(default_factory=list)
    # a tiered build's kernels are the fast (-O0) libraries; these are the paths of the optimised
    # ones that a background compile is making (KERNELS order), None once optimised
    pending: Optional[tuple] = None
    riccati: str = "generated"  # how riccati_bwd runs: generated code, or numeric dense blocks
    derivatives: str = "expanded"  # how stage, stage_jac and stage_hess were made (DERIVATIVE_CHOICES)
    source_bytes: int = 0  # the C generated for them by this build (0: built from the cache)

    @property
    def compiled_names(self) -> list:
        """The kernels that are generated code (KERNELS order): all but a numeric riccati_bwd."""
        return [n for n in KERNELS if not (n == "riccati_bwd" and self.riccati == "numeric")]

    def __getitem__(self, name: str) -> ca.Function:
        return self.functions[name]

    def upgraded(self) -> Optional["StageKernels"]:
        """The same kernels loaded from the optimised libraries once the background compile has
        made them all (milliseconds, no compile), else None (also when they are optimised)."""
        if self.pending is None or not all(usable(Path(p)) for p in self.pending):
            return None
        from .codegen import load

        names = self.compiled_names
        exts = load(names, self.pending)
        return dataclasses.replace(self, functions={**self.functions, **dict(zip(names, exts))}, compiled_now=False,
                                   compile_time=0.0, pending=None)

    def serves(self, problem: Problem, substeps: int) -> Optional[str]:
        """None when these kernels serve ``problem``, else why not."""
        sig = structure_signature(problem, substeps)
        if sig == self.signature:
            return None
        names = ("model expressions", "system", "n", "m", "k", "propagation", "substeps", "parameters", "running terms",
                 "terminal terms", "fixed terminal mean", "terminal mean bounds",
                 "terminal constraints", "terminal covariance traces", "terminal covariance bounds",
                 "path constraints")
        diff = [f"{n} {a!r} -> {b!r}" for n, a, b in zip(names, self.signature, sig) if a != b]
        return "kernels built for another structure: " + ", ".join(diff)


def interval_rk4(problem: Problem, substeps: int) -> ca.Function:
    """(z, u, t, h, p) -> (z after one interval of length h, each running-cost term's integral over
    it): RK4 with ``substeps`` steps on the moment ODE and the running-cost quadrature, u held."""
    pb, s = problem, problem.system
    n = s.n
    nz = n + n_vech(n)
    lay = layout(pb.all_parameters)
    npar = sum(sz for _, sz in lay.values())
    n_user = sum(v.size for v in pb.parameters.values())
    running = pb.cost_terms("running")
    z, u, t, h = ca.SX.sym("z", nz), ca.SX.sym("u", s.m), ca.SX.sym("t"), ca.SX.sym("h")
    p = ca.SX.sym("p", npar)
    pd = split(p, lay)
    ps = p[n_user:]  # the system's parameters come last
    nl = len(running)

    def integrands_mP(mm, PP, tt):
        terms = [ca.SX(call_with_params(fn, (mm, PP, u, tt), pd)) for fn in running.values()]
        return ca.vertcat(*terms) if terms else ca.SX(0, 1)

    if pb.covariance_step in ("congruent", "midpoint"):
        mt = moment_terms(s, pb.propagation)
        step = rk4_congruent if pb.covariance_step == "congruent" else rk4_midpoint
        mn, Pn, q = step(lambda mm, PP, tt: mt(mm, PP, u, tt, ps),
                                  integrands_mP if nl else None, z[:n], unvech(z[n:], n), t, h, substeps)
        return ca.Function("interval", [z, u, t, h, p], [ca.vertcat(mn, vech(Pn)), q if nl else ca.SX(0, 1)])
    rhs = moment_rhs(s, pb.propagation)

    def integrands(zz, tt):
        return integrands_mP(zz[:n], unvech(zz[n:], n), tt)

    def ode(zz, tt):
        return ca.vertcat(rhs(zz, u, tt, ps), integrands(zz, tt))

    y = rk4(ode, ca.vertcat(z, ca.SX.zeros(nl)), t, h, substeps, nz)
    return ca.Function("interval", [z, u, t, h, p], [y[:nz], y[nz:] if nl else ca.SX(0, 1)])


_GENERATOR_SOURCES = ("kernels.py", "composed.py", "integrate.py", "riccati.py", "codegen.py", "moments.py", "covariance.py",
                      "params.py")
_GENERATOR_HASH: Optional[str] = None


def kernel_key(signature: tuple, riccati: str, derivatives: str = "expanded") -> str:
    """What the kernels' C is generated from: the structure signature (the model's expressions
    with every parameter symbolic, sizes, names), the Riccati choice and this package's
    generating code; core.codegen caches the libraries under it, so a structure met before loads
    its libraries without building or generating anything."""
    global _GENERATOR_HASH
    if _GENERATOR_HASH is None:
        h = hashlib.sha256()
        for name in _GENERATOR_SOURCES:
            h.update((Path(__file__).parent / name).read_bytes())
        _GENERATOR_HASH = h.hexdigest()
    return hashlib.sha256(f"{signature!r}|{riccati}|{derivatives}|{_GENERATOR_HASH}".encode()).hexdigest()[:32]


def _from_libraries(problem: Problem, substeps: int, how: str, signature: tuple, names: list,
                    libs: list) -> StageKernels:
    """StageKernels from cached libraries: sizes and sparsities read off the loaded functions."""
    from .codegen import load
    from .riccati_dense import stage_function

    pb, s = problem, problem.system
    n, m = s.n, s.m
    nz = n + n_vech(n)
    lay = layout(pb.all_parameters)
    F = dict(zip(names, load(names, libs)))
    sp = {"Jz": F["stage_jac"].sparsity_out(0), "Jh": F["stage_jac"].sparsity_out(1),
          "Hs": F["stage_hess"].sparsity_out(0), "JcT": F["term_jac"].sparsity_out(1),
          "HT": F["term_hess"].sparsity_out(0)}
    nT = F["terminal"].size1_out(1)
    if "riccati_bwd" not in F:
        F["riccati_bwd"] = stage_function(nz, m, nT, sp["Jz"], sp["Hs"])
    return StageKernels(functions=F, nz=nz, m=m, nh=F["stage"].size1_out(2), nT=nT,
                        npar=sum(sz for _, sz in lay.values()), param_layout=lay,
                        running_terms=tuple(pb.cost_terms("running")),
                        terminal_terms=tuple(pb.cost_terms("terminal")), signature=signature,
                        sparsity=sp, compiled=True, riccati=how)


def riccati_choice(nz: int, riccati: str = "auto") -> str:
    """'generated' or 'numeric': how a stage of nz states runs its Riccati backward step."""
    if riccati not in RICCATI_CHOICES:
        raise InvalidProblem(f"riccati must be one of {RICCATI_CHOICES}, got {riccati!r}")
    if riccati == "auto":
        return "generated" if nz <= RICCATI_GENERATED_MAX_NZ else "numeric"
    return riccati


def _operations(functions) -> int:
    """The elementary operations of the (SX) functions, those that have a count."""
    total = 0
    for f in functions:
        try:
            total += int(f.n_instructions()) if f.is_a("SXFunction") else 0
        except RuntimeError:
            pass
    return total


def derivative_choice(problem: Problem, derivatives: str = "auto") -> str:
    """'expanded' or 'composed': how the step's derivatives are made (DERIVATIVE_CHOICES)."""
    if derivatives not in DERIVATIVE_CHOICES:
        raise InvalidProblem(f"derivatives must be one of {DERIVATIVE_CHOICES}, got {derivatives!r}")
    if derivatives == "expanded":
        return derivatives
    why = composable(problem)
    if derivatives == "composed":
        if why is not None:
            raise InvalidProblem(f"derivatives 'composed' do not serve this problem: {why}")
        return derivatives
    if why is None and model_function(problem).n_instructions() > COMPOSED_MIN_MODEL_OPS:
        return "composed"
    return "expanded"


def build_kernels(problem: Problem, substeps: int = 1, codegen: bool = False,
                  tag: Optional[str] = None, tiered: bool = False, riccati: str = "auto",
                  progress: Optional[Callable[[str], None]] = None,
                  derivatives: str = "auto") -> StageKernels:
    """The kernels of ``problem``'s structure; codegen: compiled to C (cached on disk by source).
    tiered: a structure not in the cache is compiled at -O0 first (seconds) and served so, while
    the optimised libraries compile in the background; :meth:`StageKernels.upgraded` then loads them.
    riccati: the backward Riccati step as generated code or numeric blocks ('auto': by nz).
    derivatives: the step's derivatives expanded or composed (DERIVATIVE_CHOICES, derivative_choice).
    progress(text): told at each phase of a build that is not a cache hit (symbolic kernels, their
    derivatives, code generation and compile) with the time spent so far."""
    from .riccati import stage_kernels

    t_start = time.perf_counter()
    substeps = V.positive_int(substeps, "substeps")
    pb, s = problem, problem.system
    n, m = s.n, s.m
    nz = n + n_vech(n)
    how = riccati_choice(nz, riccati)
    deriv = derivative_choice(pb, derivatives)
    signature = structure_signature(pb, substeps)
    key = kernel_key(signature, how, deriv)
    tag = tag or f"sooc_{s.name}"
    knames = [kn for kn in KERNELS if not (kn == "riccati_bwd" and how == "numeric")]
    if codegen:  # a structure compiled before: its libraries, nothing built or generated
        from .codegen import cached_libraries

        libs = cached_libraries(knames, key, tag)
        if libs is not None:
            k = _from_libraries(pb, substeps, how, signature, knames, libs)
            k.derivatives = deriv
            k.build_time = time.perf_counter() - t_start
            return k
    def say(text: str) -> None:
        if progress is not None:
            progress(f"{tag}: {text} ({time.perf_counter() - t_start:.1f} s)")

    say(f"building its kernels symbolically (n = {n}, n_z = {nz}, m = {m}): the interval step")
    params = pb.all_parameters
    lay = layout(params)
    npar = sum(sz for _, sz in lay.values())
    running, terminal = pb.cost_terms("running"), pb.cost_terms("terminal")
    z, u, t, h = ca.SX.sym("z", nz), ca.SX.sym("u", m), ca.SX.sym("t"), ca.SX.sym("h")
    p = ca.SX.sym("p", npar)
    pd = split(p, lay)
    zn, lterms = interval_rk4(pb, substeps)(z, u, t, h, p)
    nl = len(running)
    l_s = ca.sum1(lterms) if nl else ca.SX(0)
    hp = [ca.vec(ca.SX(call_with_params(c.fn, (z[:n], u, t), pd))) for c in pb.path_constraints]
    h_s = ca.vertcat(*hp) if hp else ca.SX(0, 1)
    nh = h_s.shape[0]
    ins = [z, u, t, h, p]
    names = ["z", "u", "t", "h", "p"]
    F = {}
    cse = {"cse": True}  # common subexpressions: the arm's stage Hessian 71k -> 59k operations
    F["stage_terms"] = ca.Function("stage_terms", ins, [lterms if nl else ca.SX(0, 1)], cse)
    zu = ca.vertcat(z, u)
    F["stage_grad"] = ca.Function("stage_grad", ins, [ca.gradient(l_s, zu)], cse)
    if deriv == "composed":
        say("the step's derivatives, composed of the model's function")
        path_fn = ca.Function("h_path", ins[:3] + [p], [h_s])
        parts, sp = composed_kernels(pb, substeps, path_fn)
        F.update(parts)
    else:
        F["stage"] = ca.Function("stage", ins, [zn, l_s, h_s], names, ["z_next", "l", "h_path"], cse)
        # differentiate the common-subexpression-eliminated stage: on the arm the Hessian shrinks
        # from 59k to 43k operations and gcc -O1 compiles it in half the time (10 s instead of 21 s)
        zn, l_s, h_s = F["stage"](*ins)
        say("the step's Jacobian")
        Jz, Jh = ca.jacobian(zn, zu), ca.jacobian(h_s, zu)
        F["stage_jac"] = ca.Function("stage_jac", ins, [Jz, Jh], cse)
        say("the step's Hessian")
        lam, mu, sig = ca.SX.sym("lam", nz), ca.SX.sym("mu", nh), ca.SX.sym("sigma")
        lag = sig * l_s - ca.dot(lam, zn) + (ca.dot(mu, h_s) if nh else 0)
        Hs = ca.triu(ca.hessian(lag, zu)[0])  # z_k precedes u_k in w: triu stays triu
        Hs = ca.project(Hs, Hs.sparsity() + mean_diagonal(n, nz + m))
        F["stage_hess"] = ca.Function("stage_hess", ins + [lam, mu, sig], [Hs], cse)
        sp = {"Jz": Jz.sparsity(), "Jh": Jh.sparsity(), "Hs": Hs.sparsity()}

    zN = ca.SX.sym("zN", nz)
    pdN = pd
    mT, PT = zN[:n], unvech(zN[n:], n)
    tterms = [ca.SX(call_with_params(fn, (mT, PT), pdN)) for fn in terminal.values()]
    phi = ca.sum1(ca.vertcat(*tterms)) if tterms else ca.SX(0)
    cons = [ca.vec(ca.SX(e)) for e, *_ in terminal_constraints(pb, zN, pdN)]
    cT = ca.vertcat(*cons) if cons else ca.SX(0, 1)
    nT = cT.shape[0]
    F["terminal"] = ca.Function("terminal", [zN, p], [phi, cT], ["zN", "p"], ["phi", "c_T"], cse)
    phi, cT = F["terminal"](zN, p)
    F["terminal_terms"] = ca.Function("terminal_terms", [zN, p],
                                      [ca.vertcat(*tterms) if tterms else ca.SX(0, 1)], cse)
    JcT = ca.jacobian(cT, zN)
    F["term_jac"] = ca.Function("term_jac", [zN, p], [ca.gradient(phi, zN), JcT], cse)
    lamT, sigT = ca.SX.sym("lamT", nT), ca.SX.sym("sigma")
    HT = ca.triu(ca.hessian(sigT * phi + (ca.dot(lamT, cT) if nT else 0), zN)[0])
    HT = ca.project(HT, HT.sparsity() + mean_diagonal(n, nz))
    F["term_hess"] = ca.Function("term_hess", [zN, p, lamT, sigT], [HT], cse)
    sp.update(JcT=JcT.sparsity(), HT=HT.sparsity())
    F.update(stage_kernels(nz, m, nT, sp["Jz"], sp["Hs"], numeric=how == "numeric"))
    k = StageKernels(functions=F, nz=nz, m=m, nh=nh, nT=nT, npar=npar, param_layout=lay,
                     running_terms=tuple(running), terminal_terms=tuple(terminal),
                     signature=signature, sparsity=sp, riccati=how, derivatives=deriv)
    if codegen:
        from .codegen import compile_functions

        say(f"generating and compiling {len(knames)} kernels ({_operations(F[kn] for kn in knames):,} operations)")
        exts, k.compiled_now, k.compile_time, pending, k.source_bytes = compile_functions(
            [F[kn] for kn in knames], tag, tiered=tiered, key=key)
        k.pending = tuple(str(p) for p in pending) if pending else None
        k.functions = {**F, **dict(zip(knames, exts))}
        k.compiled = True
    k.build_time = time.perf_counter() - t_start
    say("kernels ready")
    return k
