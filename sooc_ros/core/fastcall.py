"""Call a compiled CasADi function on numpy arrays without copies (ctypes on the generated C API).

CasADi's Python conversions cost ~90 ns per element, more than the arithmetic of a Monte Carlo
step, and a call through ``casadi.Function`` allocates every output and copies every input
(~20-100 us for the NLP's vectors); the generated C entry point `name(arg, res, iw, w, mem)`
takes raw pointers instead. A :class:`CompiledFunction` owns one work area: not thread-safe.
"""
from __future__ import annotations

import ctypes
import weakref
from pathlib import Path
from typing import Callable, Optional, Sequence

import casadi as ca
import numpy as np

from .codegen import LIBRARY_OF, generate_and_compile
from .errors import CompileError, EvaluationError, InvalidProblem

_real_p = ctypes.POINTER(ctypes.c_double)
_int = ctypes.c_longlong  # casadi_int


def open_library(lib, name: str) -> tuple:
    """(the loaded library, its function ``name``'s work sizes (sz_arg, sz_res, sz_iw, sz_w)), the
    function checked out once (incref/checkout, where the generated code has them)."""
    cdll = ctypes.CDLL(str(lib))
    work = getattr(cdll, f"{name}_work")
    sz = [_int(0) for _ in range(4)]
    work.argtypes = [ctypes.POINTER(_int)] * 4
    if work(*[ctypes.byref(s) for s in sz]) != 0:
        raise CompileError(f"{name}_work failed")
    for f in ("incref", "checkout"):
        g = getattr(cdll, f"{name}_{f}", None)
        if g is not None:
            g()
    return cdll, tuple(int(s.value) for s in sz)


class CompiledFunction:
    """fn compiled to C (or loaded from ``lib``, a library generated from fn); __call__(inputs,
    outputs) on contiguous float64 numpy arrays whose memory holds each argument's non-zeros in
    CasADi's column-major order (a C-order (S, n) array is the column-major (n, S) matrix).
    Sparse arguments are passed as their non-zeros (``nnz_in(i)`` / ``nnz_out(i)`` numbers)."""

    def __init__(self, fn: ca.Function, flags=("-O2", "-fPIC", "-shared"), lib: Optional[Path] = None,
                 allow_sparse: bool = False) -> None:
        self.fn = fn
        self.name = fn.name()
        if lib is None:
            lib, _, _ = generate_and_compile([fn], self.name, flags)
        self._lib, (n_arg, n_res, n_iw, n_w) = open_library(lib, self.name)
        self._arg = (_real_p * max(n_arg, fn.n_in()))()
        self._res = (_real_p * max(n_res, fn.n_out()))()
        self._iw = (_int * max(1, n_iw))()
        self._w = (ctypes.c_double * max(1, n_w))()
        self._f = getattr(self._lib, self.name)
        self._f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._f.restype = ctypes.c_int
        self.sizes_in = [fn.nnz_in(i) for i in range(fn.n_in())]
        self.sizes_out = [fn.nnz_out(i) for i in range(fn.n_out())]
        if not allow_sparse:
            for i in range(fn.n_in()):
                if not fn.sparsity_in(i).is_dense():
                    raise InvalidProblem(f"{self.name}: input {i} must be dense")

    def _check(self, arrays, sizes, what):
        for i, a in enumerate(arrays):
            if a.dtype != np.float64 or a.size != sizes[i] or not a.flags.c_contiguous:
                raise InvalidProblem(f"{self.name}: {what} {i} must be {sizes[i]} contiguous float64")

    def __call__(self, inputs, outputs) -> None:
        self._check(inputs, self.sizes_in, "input")
        self._check(outputs, self.sizes_out, "output")
        for i, a in enumerate(inputs):
            self._arg[i] = a.ctypes.data_as(_real_p)
        for i, a in enumerate(outputs):
            self._res[i] = a.ctypes.data_as(_real_p)
        if self._f(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise EvaluationError(f"{self.name} failed")

    def bind(self, inputs: Sequence[np.ndarray], outputs: Sequence[Optional[np.ndarray]]) -> Callable[[], None]:
        """A call of fn on these arrays, checked once: the returned function takes no arguments
        (~1 us per call). The arrays must stay alive and in place (update them with out=).
        An output given as None is not computed."""
        self._check(inputs, self.sizes_in, "input")
        self._check([o for o in outputs if o is not None],
                    [s for s, o in zip(self.sizes_out, outputs) if o is not None], "output")
        arg = (_real_p * len(self._arg))()
        res = (_real_p * len(self._res))()
        for i, a in enumerate(inputs):
            arg[i] = a.ctypes.data_as(_real_p)
        for i, a in enumerate(outputs):
            res[i] = a.ctypes.data_as(_real_p) if a is not None else None
        f, iw, w, name = self._f, self._iw, self._w, self.name
        keep = (list(inputs), list(outputs))  # noqa: F841 -- keeps the buffers alive with the call

        def call() -> None:
            if f(arg, res, iw, w, 0) != 0:
                raise EvaluationError(f"{name} failed")
        call.buffers, call.owner = keep, self  # the buffers and the library stay with the call
        return call


# a structured NLP's MX function -> its stage-wise binder (inputs, outputs) -> call, which bind()
# uses instead of evaluating fn; written by core.stagewise only. Weak keys: a function that is
# gone takes its entry with it
BINDERS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def bind(fn: ca.Function, inputs, outputs):
    """fn on fixed numpy buffers (non-zeros, column-major), as a function of no arguments: a raw
    C call when fn is a compiled external (core.codegen), else CasADi's own zero-copy evaluation
    (``Function.buffer``: no DM conversion, ~0.3 us per call plus the evaluation). An output given
    as None is not wanted (written to a scratch array where CasADi needs one)."""
    stagewise = BINDERS.get(fn)
    call = None if stagewise is None else stagewise(inputs, outputs)
    if call is not None:  # a structured NLP's function, evaluated by compiled loops
        return call
    lib = LIBRARY_OF.get(fn)
    if lib is not None:
        return CompiledFunction(fn, lib=lib, allow_sparse=True).bind(inputs, outputs)
    for i, a in enumerate(inputs):
        if a.dtype != np.float64 or a.size != fn.nnz_in(i) or not a.flags.c_contiguous:
            raise InvalidProblem(f"{fn.name()}: input {i} must be {fn.nnz_in(i)} contiguous float64")
    outs = [np.zeros(fn.nnz_out(i)) if o is None else o for i, o in enumerate(outputs)]
    for i, a in enumerate(outs):
        if a.dtype != np.float64 or a.size != fn.nnz_out(i) or not a.flags.c_contiguous:
            raise InvalidProblem(f"{fn.name()}: output {i} must be {fn.nnz_out(i)} contiguous float64")
    buf, trigger = fn.buffer()
    for i, a in enumerate(inputs):
        buf.set_arg(i, memoryview(a))
    for i, a in enumerate(outs):
        buf.set_res(i, memoryview(a))

    def call() -> None:
        trigger()
    call.buffers, call.owner = (list(inputs), outs, buf), fn  # kept alive with the call
    return call
