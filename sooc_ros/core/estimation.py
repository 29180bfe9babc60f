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

from typing import Callable, Optional

import numpy as np

from .errors import InvalidProblem

__all__ = ["KalmanFilter"]

Predict = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple]


class KalmanFilter:
    """x, P: the estimate and its error covariance at node ``k``; innovations: (node, y - x_pred,
    its covariance P_pred + M) of every update."""

    def __init__(self, predict: Predict, measurement_cov, x0, P0, k: int = 0) -> None:
        self._predict = predict
        self.M = np.asarray(measurement_cov, float)
        self.x, self.P = np.array(x0, float), np.array(P0, float)
        n = self.x.shape[0]
        if self.M.shape != (n, n) or self.P.shape != (n, n):
            raise InvalidProblem(f"KalmanFilter: measurement_cov and P0 must be {n}x{n}")
        self.k = int(k)
        self.innovations: list = []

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
