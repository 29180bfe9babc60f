"""A solved SOOC plan: open-loop controls and the predicted mean and covariance."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np


ARRAYS = ("t", "u", "mean", "cov", "w", "lam_x", "lam_g", "gains", "closed_loop_cov")  # saved as arrays


@dataclass
class Plan:
    """Result of a solve on the grid t_0..t_N.

    t (N+1,) s; u (N, m), u[k] held on [t_k, t_k+1); mean (N+1, n); cov (N+1, n, n), symmetric.
    cost_terms maps each running / terminal term name to its value; solve_time in s (wall).
    gains (N, m, n), where computed (core.feedback): the feedback law u = u_k + K_k (x(t_k) -
    mean_k) held on [t_k, t_k+1), and closed_loop_cov (N+1, n, n) its predicted covariance.
    """

    t: np.ndarray
    u: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    cost: float
    cost_terms: dict
    success: bool
    status: str
    iterations: int
    solve_time: float
    propagation: str = "taylor1"
    state_names: tuple = ()
    control_names: tuple = ()
    meta: dict = field(default_factory=dict)
    gains: Optional[np.ndarray] = field(default=None, repr=False)
    closed_loop_cov: Optional[np.ndarray] = field(default=None, repr=False)
    # NLP primal/dual vectors, kept for warm starts of the same problem structure.
    w: Optional[np.ndarray] = field(default=None, repr=False)
    lam_x: Optional[np.ndarray] = field(default=None, repr=False)
    lam_g: Optional[np.ndarray] = field(default=None, repr=False)

    @property
    def N(self) -> int:
        return self.u.shape[0]

    @property
    def T(self) -> float:
        return float(self.t[-1])

    def summary(self) -> dict:
        std_T = np.sqrt(np.clip(np.diag(self.cov[-1]), 0, None))
        return {
            "success": self.success, "status": self.status, "iterations": self.iterations,
            "solve_time_s": self.solve_time, "cost": self.cost, "cost_terms": self.cost_terms,
            "final_mean": self.mean[-1].tolist(), "final_std": std_T.tolist(), **self.meta,
        }

    def save(self, path: str | Path) -> Path:
        """Write an .npz (arrays) with the scalar fields as JSON inside."""
        path = Path(path)
        info = {k: v for k, v in asdict(self).items() if k not in ARRAYS}
        arrays = {k: getattr(self, k) for k in ARRAYS if getattr(self, k) is not None}
        np.savez(path, info=np.array(json.dumps(info, default=_jsonable)), **arrays)
        return path if path.suffix == ".npz" else path.with_suffix(path.suffix + ".npz")

    @classmethod
    def load(cls, path: str | Path) -> "Plan":
        with np.load(path, allow_pickle=False) as data:
            info = json.loads(str(data["info"]))
            arrays = {k: data[k] for k in data.files if k != "info"}
        info["state_names"] = tuple(info.get("state_names", ()))
        info["control_names"] = tuple(info.get("control_names", ()))
        return cls(**arrays, **info)


def _jsonable(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")
