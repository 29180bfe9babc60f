"""Call a compiled CasADi function on numpy arrays without copies (ctypes on the generated C API).

CasADi's Python conversions cost ~90 ns per element, more than the arithmetic of a Monte Carlo
step; the generated C entry point `name(arg, res, iw, w, mem)` takes raw pointers instead.
"""
from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np

from .codegen import generate_and_compile

_real_p = ctypes.POINTER(ctypes.c_double)
_int = ctypes.c_longlong  # casadi_int


class CompiledFunction:
    """fn compiled to C; __call__(inputs, outputs) on contiguous float64 numpy arrays whose memory
    holds each argument's nonzeros in CasADi's column-major order (a C-order (S, n) array is the
    column-major (n, S) matrix)."""

    def __init__(self, fn: ca.Function, flags=("-O2", "-fPIC", "-shared")) -> None:
        self.fn = fn
        self.name = fn.name()
        lib, _, _ = generate_and_compile(lambda c: fn.generate(c), self.name, flags)
        self._lib = ctypes.CDLL(str(lib))
        work = getattr(self._lib, f"{self.name}_work")
        sz = [_int(0) for _ in range(4)]
        work.argtypes = [ctypes.POINTER(_int)] * 4
        if work(*[ctypes.byref(s) for s in sz]) != 0:
            raise RuntimeError(f"{self.name}_work failed")
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        self._arg = (_real_p * max(n_arg, fn.n_in()))()
        self._res = (_real_p * max(n_res, fn.n_out()))()
        self._iw = (_int * max(1, n_iw))()
        self._w = (ctypes.c_double * max(1, n_w))()
        self._f = getattr(self._lib, self.name)
        self._f.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_int]
        self._f.restype = ctypes.c_int
        for f in ("incref", "checkout"):
            g = getattr(self._lib, f"{self.name}_{f}", None)
            if g is not None:
                g()
        self.sizes_in = [fn.nnz_in(i) for i in range(fn.n_in())]
        self.sizes_out = [fn.nnz_out(i) for i in range(fn.n_out())]
        for i in range(fn.n_in()):
            if not fn.sparsity_in(i).is_dense():
                raise ValueError(f"{self.name}: input {i} must be dense")

    def __call__(self, inputs, outputs) -> None:
        for i, a in enumerate(inputs):
            if a.dtype != np.float64 or a.size != self.sizes_in[i] or not a.flags.c_contiguous:
                raise ValueError(f"{self.name}: input {i} must be {self.sizes_in[i]} contiguous float64")
            self._arg[i] = a.ctypes.data_as(_real_p)
        for i, a in enumerate(outputs):
            if a.dtype != np.float64 or a.size != self.sizes_out[i] or not a.flags.c_contiguous:
                raise ValueError(f"{self.name}: output {i} must be {self.sizes_out[i]} float64")
            self._res[i] = a.ctypes.data_as(_real_p)
        if self._f(self._arg, self._res, self._iw, self._w, 0) != 0:
            raise RuntimeError(f"{self.name} failed")
