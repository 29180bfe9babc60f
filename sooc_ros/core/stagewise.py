"""The structured NLP's functions evaluated stage by stage by compiled loops, for the Riccati IPM
and Newton re-planning.

core.structured assembles f, g, their derivatives and (core.riccati) the Newton step as CasADi MX
graphs around the compiled per-interval kernels: N is a run-time number and nothing compiles. CasADi
evaluates such a graph node by node, and the slices, concatenations and calls of a 60-interval
step cost about as much as the arithmetic (a Riccati step 1.2 ms against 0.65 ms in its kernels,
a Hessian 1.3 ms against 1.0 ms). Here the same functions are loops: ``stagemap.c`` calls one
kernel over the N intervals with strided pointers (compiled once per machine; N stays a run-time
number), in order for the recursions and over ``threads`` OpenMP threads for the independent
stages, and the gathers between them are numpy index operations on buffers bound once. The values
are those of the MX functions (``test_stagewise`` compares them); where this path cannot serve
(no compiled kernels, path constraints, no compiler) :func:`core.fastcall.bind` evaluates the MX
functions as before.
"""
from __future__ import annotations

import ctypes
import threading
import weakref
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Optional, Sequence

import casadi as ca
import numpy as np

from .codegen import LIBRARY_OF, compile_c
from .errors import CompileError, EvaluationError, InvalidProblem
from .fastcall import BINDERS, open_library
from .riccati_dense import Backward

DRIVER_FLAGS = ("-O2", "-fPIC", "-shared", "-pthread")
_int = ctypes.c_longlong  # casadi_int
_ptr = ctypes.c_void_p
_driver = None
_driver_lock = threading.Lock()


def driver():
    """stagemap.c's sooc_map, compiled on first use (cached on disk like the kernels)."""
    global _driver
    with _driver_lock:
        if _driver is None:
            lib, _, _ = compile_c(Path(__file__).with_name("stagemap.c"), DRIVER_FLAGS, tag="sooc_stagemap")
            f = ctypes.CDLL(str(lib)).sooc_map
            f.restype = ctypes.c_int
            f.argtypes = [_ptr, _int, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_int, _ptr, _ptr,
                          ctypes.c_int, ctypes.c_int, _ptr, _ptr, _ptr, _int, _ptr, _int]
            _driver = f
        return _driver


class Kernel:
    """A compiled kernel's C entry point and work sizes."""

    def __init__(self, fn: ca.Function) -> None:
        lib = LIBRARY_OF.get(fn)
        if lib is None:
            raise InvalidProblem(f"{fn.name()} is not a compiled kernel")
        self.fn, self.name = fn, fn.name()
        self._lib, sz = open_library(lib, self.name)
        self.sz_arg, self.sz_res, self.sz_iw, self.sz_w = (max(1, v) for v in sz)
        self.sz_arg, self.sz_res = max(self.sz_arg, fn.n_in()), max(self.sz_res, fn.n_out())
        self.address = ctypes.cast(getattr(self._lib, self.name), _ptr).value


Slot = Optional[tuple]  # (array, offset, stride) in float64 elements, or None (zeros / not computed)


_serial = threading.local()


@contextmanager
def serial():
    """Within the block, every StageMap called on this thread evaluates its stages on this thread
    alone (no pool helper): work that must leave the other cores to other processes, such as a
    re-planner's predictions between re-plans. Other threads are not affected."""
    before = getattr(_serial, "on", False)
    _serial.on = True
    try:
        yield
    finally:
        _serial.on = before


class StageMap:
    """kernel at stages k = 0..N-1 (N-1..0 when reverse): argument i at arrays ins[i] = (a, offset,
    stride) + k * stride, in order when threads <= 1, else split over threads. Checked once here;
    the arrays must stay alive and in place (update them with out= or slices)."""

    def __init__(self, kernel: Kernel, N: int, ins: Sequence[Slot], outs: Sequence[Slot],
                 reverse: bool = False, threads: int = 1) -> None:
        fn = kernel.fn
        if len(ins) != fn.n_in() or len(outs) != fn.n_out():
            raise InvalidProblem(f"{kernel.name}: {fn.n_in()} inputs and {fn.n_out()} outputs")
        self.kernel, self.N = kernel, int(N)
        threads = max(1, int(threads)) if not reverse else 1
        keep = []

        def table(slots, sizes, what):
            base, stride = (_ptr * max(1, len(slots)))(), (_int * max(1, len(slots)))()
            for i, s in enumerate(slots):
                if s is None or sizes[i] == 0:
                    continue
                a, off, st = s
                if a.dtype != np.float64 or not a.flags.c_contiguous:
                    raise InvalidProblem(f"{kernel.name}: {what} {i} must be contiguous float64")
                last = off + (self.N - 1) * st + sizes[i] if self.N else 0
                if off < 0 or last > a.size:
                    raise InvalidProblem(f"{kernel.name}: {what} {i} needs {last} elements, has {a.size}")
                base[i] = a.ctypes.data + 8 * off
                stride[i] = st
                keep.append(a)
            return base, stride

        self._in = table(ins, [fn.nnz_in(i) for i in range(fn.n_in())], "input")
        self._out = table(outs, [fn.nnz_out(i) for i in range(fn.n_out())], "output")
        self._iw = (_int * kernel.sz_iw)()  # the calling thread's; pool threads have their own
        self._w = (ctypes.c_double * kernel.sz_w)()
        self._keep = keep
        f = driver()
        args = (kernel.address, self.N, int(reverse), threads, kernel.sz_arg, fn.n_in(),
                ctypes.addressof(self._in[0]), ctypes.addressof(self._in[1]), kernel.sz_res, fn.n_out(),
                ctypes.addressof(self._out[0]), ctypes.addressof(self._out[1]),
                ctypes.addressof(self._iw), kernel.sz_iw, ctypes.addressof(self._w), kernel.sz_w)
        alone = args[:3] + (1,) + args[4:]  # the same stages on the calling thread only
        name = kernel.name

        def call() -> None:
            rc = f(*(alone if getattr(_serial, "on", False) else args))
            if rc:
                raise EvaluationError(f"{name} failed at stage {rc - 1}")
        self.call = call

    def __call__(self) -> None:
        self.call()


def _triplets(sp: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    r, c = sp.get_triplet()
    return np.asarray(r, int), np.asarray(c, int)


class _WeakBinder:
    """A BINDERS value: its StagewiseNLP's bind for one function, the StagewiseNLP held weakly.
    The function (BINDERS' weak key) is reachable from that object, and a value that holds its
    key keeps the entry, with every NLP rebuilt since, for the life of the process (a planner
    whose parameters changed under load grew by about 1 MB per rebuild)."""

    def __init__(self, owner: "StagewiseNLP", name: str) -> None:
        self._owner, self._name = weakref.ref(owner), name

    def __call__(self, inputs, outputs):
        owner = self._owner()
        return None if owner is None else owner.bind(self._name, inputs, outputs)


class StagewiseNLP:
    """Binders for the ``nlp``, ``grad_f``, ``jac_g``, ``hess_lag``, ``step`` and ``terms`` functions of a
    StructuredNLP without path constraints whose kernels are compiled: :meth:`bind` takes the
    arrays of the MX function's inputs and outputs (non-zeros, as core.fastcall.bind) and returns
    a call of no arguments that fills the outputs (None: not wanted)."""

    def __init__(self, st, ng: int, threads: int = 1) -> None:
        if st.nh:
            raise InvalidProblem("stage-wise evaluation needs an NLP without path constraints")
        K = st.kernels
        # a numeric Riccati backward step (core.riccati_dense) runs on the same buffers in C
        self.dense = LIBRARY_OF.get(K["riccati_bwd"]) is None
        self.k = {name: Kernel(K[name]) for name in (
            "stage", "stage_terms", "stage_jac", "stage_grad", "stage_hess", "terminal",
            "terminal_terms", "term_jac", "term_hess", "riccati_bwd", "riccati_fwd", "newton_node",
            "newton_stage") if not (name == "riccati_bwd" and self.dense)}
        self.st, self.ng, self.threads = st, int(ng), max(1, int(threads))
        nz, m, N, nT = st.nz, st.m, st.N, st.nT
        self.nz, self.m, self.N, self.nT = nz, m, N, nT
        self.nZ, self.nw = nz * (N + 1), st.nw
        self.nnzJ, self.nnzH = st.Jz_sparsity.nnz(), st.Hs_sparsity.nnz()
        self.ar = np.arange(N, dtype=float)
        self.cT_rows, self.cT_cols = _triplets(st.JcT_sparsity)
        self.hT_rows, self.hT_cols = _triplets(st.HT_sparsity)

    # ---------------------------------------------------------------- shared pieces
    def _stage_parts(self, x, p, tk):
        """Slots of (z_k, u_k, t_k, h, parameters) for the stage kernels."""
        nz, m, nZ = self.nz, self.m, self.nZ
        return [(x, 0, nz), (x, nZ, m), (tk, 0, 1), (p, nz, 0), (p, nz + 1, 0)]

    def _fg(self, x, p, tk):
        """The maps of f and g at x (t_k into tk): a function fill(f_out, g_out) that fills the
        arrays given (None: not wanted)."""
        nz, N, nT = self.nz, self.N, self.nT
        zn, l = np.zeros(N * nz), np.zeros(N)
        phi, cT = np.zeros(1), np.zeros(max(nT, 1))
        stage = StageMap(self.k["stage"], N, self._stage_parts(x, p, tk),
                         [(zn, 0, nz), (l, 0, 1), None])
        term = StageMap(self.k["terminal"], 1, [(x, N * nz, 0), (p, nz + 1, 0)],
                        [(phi, 0, 0), (cT, 0, 0)])
        h_at = nz

        def fill(f_out, g_out) -> None:
            np.multiply(self.ar, p[h_at], out=tk)
            stage()
            term()
            if f_out is not None:
                f_out[0] = l.sum() + phi[0]
            if g_out is not None:
                np.subtract(x[:nz], p[:nz], out=g_out[:nz])
                np.subtract(x[nz:nz * (N + 1)], zn, out=g_out[nz:nz * (N + 1)])
                g_out[nz * (N + 1):nz * (N + 1) + nT] = cT[:nT]
        return fill

    # ---------------------------------------------------------------- binders
    def serve(self, name: str, fn: ca.Function) -> None:
        """core.fastcall.bind evaluates fn (this NLP's function ``name``) stage by stage from now on."""
        BINDERS[fn] = _WeakBinder(self, name)

    def bind(self, name: str, inputs: Sequence[np.ndarray], outputs: Sequence[Optional[np.ndarray]]
             ) -> Callable[[], None]:
        fn = getattr(self, "_bind_" + name)
        call = fn(list(inputs), list(outputs))
        call.buffers = (list(inputs), list(outputs))
        return call

    def _bind_nlp(self, ins, outs):
        x, p = ins
        fill = self._fg(x, p, np.zeros(self.N))
        return lambda: fill(outs[0], outs[1])

    def _bind_terms(self, ins, outs):
        """Each cost term's value (running terms summed over the intervals, then the terminal
        ones): what a Plan reports, after every solve."""
        x, p = ins
        nz, N = self.nz, self.N
        nl = self.k["stage_terms"].fn.nnz_out(0)
        nt = self.k["terminal_terms"].fn.nnz_out(0)
        tk = np.zeros(N)
        LT, TT = np.zeros((N, max(nl, 1))), np.zeros(max(nt, 1))
        stage = StageMap(self.k["stage_terms"], N, self._stage_parts(x, p, tk), [(LT, 0, max(nl, 1))])
        term = StageMap(self.k["terminal_terms"], 1, [(x, N * nz, 0), (p, nz + 1, 0)], [(TT, 0, 0)])
        out = outs[0]

        def call() -> None:
            np.multiply(self.ar, p[nz], out=tk)
            if nl:
                stage()
                LT[:, :nl].sum(axis=0, out=out[:nl])
            if nt:
                term()
                out[nl:nl + nt] = TT[:nt]
        return call

    def _bind_grad_f(self, ins, outs):
        x, p = ins
        nz, m, N, nZ = self.nz, self.m, self.N, self.nZ
        tk = np.zeros(N)
        fill = self._fg(x, p, tk) if outs[0] is not None else None
        GL = np.zeros((N, nz + m))
        gphi = np.zeros(nz)
        grad = StageMap(self.k["stage_grad"], N, self._stage_parts(x, p, tk), [(GL, 0, nz + m)])
        term = StageMap(self.k["term_jac"], 1, [(x, N * nz, 0), (p, nz + 1, 0)], [(gphi, 0, 0), None])
        out = outs[1] if outs[1] is not None else np.zeros(self.nw)
        gz, gu = out[:nZ].reshape(N + 1, nz), out[nZ:].reshape(N, m)

        def call() -> None:
            if fill is not None:
                fill(outs[0], None)  # also sets tk
            else:
                np.multiply(self.ar, p[nz], out=tk)
            grad()
            term()
            gz[:N] = GL[:, :nz]
            gz[N] = gphi
            gu[:] = GL[:, nz:]
        return call

    def _bind_jac_g(self, ins, outs):
        x, p = ins
        nz, N, st = self.nz, self.N, self.st
        tk = np.zeros(N)
        fill = self._fg(x, p, tk) if outs[0] is not None else None
        JZ = np.zeros(N * self.nnzJ)
        JcT = np.zeros(max(st.jac_terminal_nz.size, 1))
        jac = StageMap(self.k["stage_jac"], N, self._stage_parts(x, p, tk), [(JZ, 0, self.nnzJ), None],
                       threads=self.threads)
        term = StageMap(self.k["term_jac"], 1, [(x, N * nz, 0), (p, nz + 1, 0)], [None, (JcT, 0, 0)])
        J = outs[1]
        ident, snz, tnz = st.jac_identity_nz, st.jac_stage_nz, st.jac_terminal_nz
        nT = tnz.size

        def call() -> None:
            if fill is not None:
                fill(None, outs[0])  # g (and tk)
            else:
                np.multiply(self.ar, p[nz], out=tk)
            if J is None:
                return
            jac()
            term()
            J[ident] = 1.0
            J[snz] = -JZ
            J[tnz] = JcT[:nT]
        return call

    def _bind_hess_lag(self, ins, outs):
        x, p, lam_f, lam_g = ins
        nz, N, st = self.nz, self.N, self.st
        tk = np.zeros(N)
        HS = np.zeros(N * self.nnzH)
        HT = np.zeros(max(st.hess_terminal_nz.size, 1))
        parts = self._stage_parts(x, p, tk) + [(lam_g, nz, nz), None, (lam_f, 0, 0)]
        hess = StageMap(self.k["stage_hess"], N, parts, [(HS, 0, self.nnzH)], threads=self.threads)
        term = StageMap(self.k["term_hess"], 1, [(x, N * nz, 0), (p, nz + 1, 0),
                                                 (lam_g, nz * (N + 1), 0), (lam_f, 0, 0)], [(HT, 0, 0)])
        H = outs[0]
        snz, tnz = st.hess_stage_nz, st.hess_terminal_nz
        nt = tnz.size

        def call() -> None:
            np.multiply(self.ar, p[nz], out=tk)
            hess()
            term()
            if H is not None:
                H[snz] = HS
                H[tnz] = HT[:nt]
        return call

    def _bind_step(self, ins, outs):
        """The Riccati step of core.riccati.step_function, stage by stage."""
        J, H, grad, g, free, sigma, delta, delta_c = ins
        nz, m, N, nT, nZ, st = self.nz, self.m, self.N, self.nT, self.nZ, self.st
        nzu, nJ, nH = nz + m, self.nnzJ, self.nnzH
        dx = outs[0] if outs[0] is not None else np.zeros(self.nw)
        lam_g = outs[1] if outs[1] is not None else np.zeros(self.ng)
        lam_x = outs[2] if outs[2] is not None else np.zeros(self.nw)
        Jst, Hst = np.zeros(N * nJ), np.zeros(N * nH)
        Gst, fst = np.zeros((N, nzu)), np.zeros(N * nz)
        P, pv, G = np.zeros((N + 1, nz * nz)), np.zeros((N + 1, nz)), np.zeros((N + 1, max(nz * nT, 1)))
        Kb, kv, E = np.zeros(N * m * nz), np.zeros(N * m), np.zeros(max(N * m * nT, 1))
        piv, nneg, mabs = np.zeros(N), np.zeros(N), np.zeros(N)
        dz, M = np.zeros((N + 1, nz)), np.zeros((N + 1, max(nz * nT, 1)))
        du0, duM = np.zeros(N * m), np.zeros(max(N * m * nT, 1))
        nu = np.zeros(max(nT, 1))
        Cd, HN = np.zeros((nT, nz)), np.zeros((nz, nz))
        lam_cost = lam_g[:nz * (N + 1)]  # lam_init, then the continuity multipliers: g's order
        sG, sM, sE = nz * nT, nz * nT, m * nT
        k = self.k
        if not self.dense:
            bwd = StageMap(k["riccati_bwd"], N, [
                (P, nz * nz, nz * nz), (pv, nz, nz), (G, sG, sG), (Jst, 0, nJ), (Hst, 0, nH),
                (Gst, 0, nzu), (fst, 0, nz), (free, 0, m), (sigma, 0, m), (delta, 0, 0)], [
                (P, 0, nz * nz), (pv, 0, nz), (G, 0, sG), (Kb, 0, m * nz), (kv, 0, m), (E, 0, sE),
                (piv, 0, 1), (nneg, 0, 1), (mabs, 0, 1)], reverse=True)
        else:
            bwd = Backward(nz, m, nT, st.Jz_sparsity, st.Hs_sparsity, N, P, pv, G, Jst, Hst, Gst,
                           fst, free, sigma, delta, Kb, kv, E, piv, nneg, mabs)
        fwd = StageMap(k["riccati_fwd"], N, [
            (dz, 0, nz), (M, 0, sM), (Kb, 0, m * nz), (kv, 0, m), (E, 0, sE), (Jst, 0, nJ), (fst, 0, nz)], [
            (dz, nz, nz), (M, sM, sM), (du0, 0, m), (duM, 0, sE)])
        node = StageMap(k["newton_node"], N + 1, [
            (dz, 0, nz), (M, 0, sM), (P, 0, nz * nz), (pv, 0, nz), (G, 0, sG), (nu, 0, 0)], [
            (dx, 0, nz), (lam_cost, 0, nz)])
        stage = StageMap(k["newton_stage"], N, [
            (du0, 0, m), (duM, 0, sE), (nu, 0, 0), (dx, 0, nz), (lam_cost, nz, nz), (Jst, 0, nJ),
            (Hst, 0, nH), (Gst, 0, nzu), (free, 0, m)], [(dx, nZ, m), (lam_x, nZ, m)])
        jsnz, jtnz, hsnz, htnz = st.jac_stage_nz, st.jac_terminal_nz, st.hess_stage_nz, st.hess_terminal_nz
        cr, cc, hr, hc = self.cT_rows, self.cT_cols, self.hT_rows, self.hT_cols
        diag = np.arange(nz)
        outs_small = outs[3:]
        gz = grad[:nZ].reshape(N + 1, nz)
        gu = grad[nZ:].reshape(N, m)
        cT_at = nz * (N + 1)

        def call() -> None:
            np.take(J, jsnz, out=Jst)
            np.negative(Jst, out=Jst)
            np.take(H, hsnz, out=Hst)
            Gst[:, :nz] = gz[:N]
            Gst[:, nz:] = gu
            np.negative(g[nz:cT_at], out=fst)
            Cd.fill(0.0)
            Cd[cr, cc] = J[jtnz]
            HN.fill(0.0)
            HN[hr, hc] = H[htnz]
            HN[hc, hr] = H[htnz]  # triu -> full (the diagonal written twice, once)
            HN[diag, diag] += delta[0]
            P[N] = HN.ravel()
            pv[N] = gz[N]
            if nT:
                G[N] = Cd.ravel()  # C' column-major
            bwd()
            dz[0] = -g[:nz]
            M[0] = 0.0
            fwd()
            if nT:
                MN = M[N].reshape(nT, nz).T          # column-major nz x nT
                S = Cd @ MN
                S[np.arange(nT), np.arange(nT)] -= delta_c[0]
                try:
                    nu[:nT] = np.linalg.solve(S, -g[cT_at:cT_at + nT] - Cd @ dz[N])
                except np.linalg.LinAlgError:
                    nu[:nT] = np.nan
            else:
                S = np.zeros((0, 0))
            node()
            if nT:
                lam_g[cT_at:cT_at + nT] = nu[:nT]
            stage()
            lam_x[:nZ] = 0.0
            mp, nn, ma, Sout = outs_small
            if mp is not None:
                mp[0] = piv.min()
            if nn is not None:
                nn[0] = nneg.sum()
            if ma is not None:
                ma[0] = mabs.min()
            if Sout is not None and nT:
                Sout[:] = S.ravel(order="F")
        return call


def register(st, functions: dict, ng: int, threads: int = 1) -> Optional[StagewiseNLP]:
    """Stage-wise binders for ``functions`` (any of nlp, grad_f, jac_g, hess_lag, step, terms) of the
    StructuredNLP st, where it qualifies (compiled kernels, no path constraints, a compiler for
    the driver); None where it does not (core.fastcall.bind then evaluates the MX functions)."""
    try:
        if st.nh or any(LIBRARY_OF.get(st.kernels[n]) is None for n in ("stage", "stage_hess", "riccati_fwd")):
            return None
        sw = StagewiseNLP(st, ng, threads)
        driver()
        if sw.dense:
            from .riccati_dense import driver as dense_driver

            dense_driver()
    except (ValueError, CompileError, OSError):
        return None
    for name, fn in functions.items():
        if name in ("nlp", "grad_f", "jac_g", "hess_lag", "step", "terms"):
            sw.serve(name, fn)
    return sw
