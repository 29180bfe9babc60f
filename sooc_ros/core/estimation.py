"""State estimation for re-planning: an extended Kalman filter on the model's own moment dynamics.

The plant is measured whole with additive Gaussian noise, y_k = x(t_k) + v_k, v_k ~ N(0, M), as
the simulator measures it (``measurement_covariance``). The time update is the planner's moment
propagation over one interval under the applied control, ``predict(x, u, P) -> (x', P')`` (the
mean and covariance of the model's SDE from N(x, P): the process noise from G enters there), and
the measurement update the Kalman gain's, in Joseph form (symmetric and positive semidefinite for
any gain). A measurement delayed by d intervals is filtered at the node it was taken, and the
estimate is then predicted through the d controls applied since (the delay-augmented state's
filter, for a measurement of the lagged state alone).
"""
from __future__ import annotations

import os
import threading
from typing import Callable, Optional

import casadi as ca
import numpy as np

from .errors import CompileError, InvalidProblem

__all__ = ["KalmanFilter"]

Predict = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple]


def _update_function(n: int) -> ca.Function:
    """(x, P, y, M) -> (x+, P+, y - x, S = P + M): the measurement update in Joseph form, as
    KalmanFilter.update's numpy (K = P S^-1 by a QR solve)."""
    x, y, P, M = ca.MX.sym("x", n), ca.MX.sym("y", n), ca.MX.sym("P", n, n), ca.MX.sym("M", n, n)
    S = P + M
    S = (S + S.T) / 2
    K = ca.solve(S, P, "qr").T  # P S^-1 = (S^-1 P)' (both symmetric)
    nu = y - x
    I_K = ca.DM.eye(n) - K
    P1 = ca.mtimes([I_K, P, I_K.T]) + ca.mtimes([K, M, K.T])
    return ca.Function(f"kalman_update_n{n}", [x, P, y, M], [x + ca.mtimes(K, nu), (P1 + P1.T) / 2, nu, S])


_LIBRARIES: dict = {}  # n -> (the update function, its compiled library): each filter its own work area
_LIBRARIES_LOCK = threading.Lock()


def _compiled_update(n: int):
    from .codegen import generate_and_compile
    from .fastcall import CompiledFunction

    with _LIBRARIES_LOCK:
        if n not in _LIBRARIES:
            fn = _update_function(n)
            lib, _, _ = generate_and_compile([fn], fn.name(), ("-O2", "-fPIC", "-shared"))
            _LIBRARIES[n] = (fn, lib)
        fn, lib = _LIBRARIES[n]
    return CompiledFunction(fn, lib=lib)


class KalmanFilter:
    """x, P: the estimate and its error covariance at node ``k``; innovations: (node, y - x_pred,
    its covariance P_pred + M) of every update. compiled: the update as compiled C on fixed
    buffers (core.fastcall; None: where a compiler is there and SOOC_NO_CODEGEN is unset), else
    numpy; where the compiled update is not finite (a singular P + M: an exact measurement of a
    known state) numpy's, with its least squares, serves."""

    def __init__(self, predict: Predict, measurement_cov, x0, P0, k: int = 0,
                 compiled: Optional[bool] = None) -> None:
        self._predict = predict
        self.M = np.asarray(measurement_cov, float)
        self.x, self.P = np.array(x0, float), np.array(P0, float)
        n = self.x.shape[0]
        if self.M.shape != (n, n) or self.P.shape != (n, n):
            raise InvalidProblem(f"KalmanFilter: measurement_cov and P0 must be {n}x{n}")
        self.k = int(k)
        self.innovations: list = []
        self._update = None
        if compiled is None:
            from .codegen import compiler

            compiled = compiler() is not None and os.environ.get("SOOC_NO_CODEGEN", "") == ""
        if compiled:
            try:
                self._ins = [np.zeros(n), np.zeros((n, n)), np.zeros(n), self.M.T.copy()]
                self._outs = [np.zeros(n), np.zeros((n, n)), np.zeros(n), np.zeros((n, n))]
                self._update = _compiled_update(n).bind(self._ins, self._outs)
            except (CompileError, OSError):  # no working compiler: numpy
                self._update = None

    def predict(self, u) -> None:
        """One interval under the control u."""
        x, P = self._predict(self.x, np.asarray(u, float), self.P)
        self.x, self.P = np.asarray(x, float).reshape(-1), 0.5 * (np.asarray(P, float) + np.asarray(P, float).T)
        self.k += 1

    def advance(self, controls) -> None:
        """Predict through the controls (each one interval)."""
        for u in controls:
            self.predict(u)

    def update(self, y) -> None:
        """The measurement y of the state at the current node."""
        y = np.asarray(y, float).reshape(-1)
        if self._update is not None:
            ins, outs = self._ins, self._outs
            ins[0][:], ins[1][:], ins[2][:] = self.x, self.P, y  # P symmetric: its C order is CasADi's
            self._update()
            if np.isfinite(outs[1]).all() and np.isfinite(outs[0]).all():
                self.x, self.P = outs[0].copy(), outs[1].copy()
                self.innovations.append((self.k, outs[2].copy(), outs[3].copy()))
                return
        S = self.P + self.M
        nu = y - self.x
        try:  # P S^-1 = (S^-1 P)' (both symmetric)
            K = np.linalg.solve(S, self.P).T
        except np.linalg.LinAlgError:  # S singular (M = P = 0: an exact measurement of a known state)
            K = np.linalg.lstsq(S, self.P, rcond=None)[0].T
        I_K = np.eye(self.x.shape[0]) - K
        self.x = self.x + K @ nu
        P = I_K @ self.P @ I_K.T + K @ self.M @ K.T
        self.P = 0.5 * (P + P.T)
        self.innovations.append((self.k, nu, S))

    def predicted(self, controls) -> tuple:
        """(mean, covariance) after the controls from the current estimate, the filter unchanged."""
        x, P = self.x, self.P
        for u in controls:
            x, P = self._predict(x, np.asarray(u, float), P)
            x, P = np.asarray(x, float).reshape(-1), np.asarray(P, float)
        return x, 0.5 * (P + P.T)
