"""Independent closed forms without scipy: matrix exponential by scaling and squaring + Taylor."""
import numpy as np


def expm(M: np.ndarray) -> np.ndarray:
    norm = max(np.linalg.norm(M, 1), 1e-16)
    s = max(0, int(np.ceil(np.log2(norm))) + 1)
    A = M / 2 ** s
    E, term = np.eye(M.shape[0]), np.eye(M.shape[0])
    for k in range(1, 25):
        term = term @ A / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def van_loan(A: np.ndarray, Qc: np.ndarray, h: float) -> np.ndarray:
    """Discrete noise covariance int_0^h e^{As} Qc e^{A^T s} ds (Van Loan 1978)."""
    n = A.shape[0]
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n], M[:n, n:], M[n:, n:] = -A, Qc, A.T
    E = expm(M * h)
    Ad = E[n:, n:].T
    return Ad @ E[:n, n:]
