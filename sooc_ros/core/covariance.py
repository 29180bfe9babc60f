"""Covariance storage: the upper triangle (vech) so a covariance is symmetric by construction."""
from __future__ import annotations

import casadi as ca
import numpy as np


def n_vech(n: int) -> int:
    """Length of the upper-triangle vector of an n x n matrix."""
    return n * (n + 1) // 2


def _triu_indices(n: int) -> list[tuple[int, int]]:
    # row-major upper triangle: (0,0),(0,1),...,(0,n-1),(1,1),...
    return [(i, j) for i in range(n) for j in range(i, n)]


def vech(P) -> ca.SX | ca.MX | ca.DM | np.ndarray:
    """Upper triangle of a square matrix as a column (CasADi) or 1-D array (numpy)."""
    n = P.shape[0]
    idx = _triu_indices(n)
    if isinstance(P, np.ndarray):
        return np.array([P[i, j] for i, j in idx])
    return ca.vertcat(*[P[i, j] for i, j in idx])


def unvech(v, n: int):
    """Symmetric n x n matrix from its upper triangle (inverse of :func:`vech`)."""
    idx = _triu_indices(n)
    if isinstance(v, np.ndarray):
        v = np.asarray(v)
        P = np.zeros(v.shape[:-1] + (n, n))
        for k, (i, j) in enumerate(idx):
            P[..., i, j] = v[..., k]
            P[..., j, i] = v[..., k]
        return P
    rows = []
    pos = {ij: k for k, ij in enumerate(idx)}
    for i in range(n):
        rows.append(ca.horzcat(*[v[pos[(min(i, j), max(i, j))]] for j in range(n)]))
    return ca.vertcat(*rows)


def mean_diagonal(n: int, size: int) -> ca.Sparsity:
    """The diagonal entries of the mean's n states in a size x size Hessian (z = (m, vech P) first):
    every stage and terminal Hessian holds them, zero where the Lagrangian is not curved there, so
    that a barrier on a bounded mean state (Problem.mean_lb, mean_ub) has a place on the diagonal."""
    return ca.Sparsity.triplet(size, size, list(range(n)), list(range(n)))
