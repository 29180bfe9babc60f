"""How a model's state and controls appear on the ROS topics (ROS-free: names and arrays only).

A state vector is split into *positions* (JointState.position / JointTrajectoryPoint.positions,
named by the model's state names) and *velocities* (JointState.velocity, one per position, or
none). Every state entry is one or the other, so a message carries the whole state; a model that
declares neither carries every entry as a position. The controls travel as the positions of
``muscle_commands``, named by the model's control names. Messages may list names in any order;
the arrays returned here are in the model's order.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from ..contract import MUSCLE_COMMANDS
from ..core import validation as V
from .base import state_split

STATE_LIMIT = 1e6  # |state entry| accepted in a request (beyond it the moments overflow first)


@dataclass(frozen=True)
class StateIO:
    """See the module docstring."""

    model: str
    state_names: tuple
    control_names: tuple
    positions: tuple
    velocities: tuple = ()

    @classmethod
    def of(cls, model, system) -> "StateIO":
        """The mapping of a models.base.Model and its StochasticSystem (ValueError if the model's
        positions/velocities do not split the state as the module docstring says)."""
        n = system.n
        pos, vel = state_split(model, n)
        pos = pos or tuple(range(n))
        where = f"model {model.name!r}"
        bad = [i for i in pos + vel if not 0 <= i < n]
        if bad:
            raise ValueError(f"{where}: state indices {bad} are outside 0..{n - 1}")
        if len(set(pos + vel)) != len(pos + vel):
            raise ValueError(f"{where}: positions {list(pos)} and velocities {list(vel)} overlap")
        if vel and len(vel) != len(pos):
            raise ValueError(f"{where}: {len(vel)} velocities for {len(pos)} positions (one per "
                             "position, or none)")
        left = sorted(set(range(n)) - set(pos + vel))
        if left:
            raise ValueError(f"{where}: state entries {left} ({[system.state_names[i] for i in left]}) "
                             "are neither positions nor velocities; the topics carry the whole state")
        return cls(model.name, tuple(system.state_names), tuple(system.control_names), pos, vel)

    @property
    def n(self) -> int:
        return len(self.state_names)

    @property
    def position_names(self) -> tuple:
        return tuple(self.state_names[i] for i in self.positions)

    def split(self, X: np.ndarray) -> tuple[np.ndarray, Optional[np.ndarray]]:
        """(positions, velocities or None) of states X (..., n)."""
        X = np.asarray(X, float)
        return X[..., list(self.positions)], (X[..., list(self.velocities)] if self.velocities else None)

    def _order(self, names: Sequence[str], field: str) -> list:
        names = list(names or [])
        want = list(self.position_names)
        if len(names) != len(set(names)):
            raise ValueError(f"{field} has duplicates: {V.summary(names)}")
        if sorted(names) != sorted(want):
            raise ValueError(f"{field} must be {want} (any order), got {V.summary(names)}")
        return [names.index(j) for j in want]

    def state(self, names, position, velocity, default: np.ndarray,
              field: str = "initial_state") -> np.ndarray:
        """The state (n,) of a JointState's name/position/velocity; no velocities = the default's
        (for the built-in models: at rest). ValueError naming the field and the bound."""
        order = self._order(names, f"{field}.name")
        k = len(order)
        if len(position) != k:
            raise ValueError(f"{field}.position has {len(position)} entries, expected {k}")
        if not self.velocities and len(velocity):
            raise ValueError(f"{field}.velocity must be empty: model {self.model!r} has no velocity "
                             f"states, got {len(velocity)} entries")
        if len(velocity) not in (0, k):
            raise ValueError(f"{field}.velocity has {len(velocity)} entries, expected {k} (or 0 for "
                             "the task's)")
        x = np.array(default, float).reshape(-1).copy()
        x[list(self.positions)] = V.as_vector(np.asarray(position, float)[order], k, f"{field}.position")
        if len(velocity):
            x[list(self.velocities)] = V.as_vector(np.asarray(velocity, float)[order], k, f"{field}.velocity")
        big = np.flatnonzero(np.abs(x) > STATE_LIMIT)
        if big.size:
            i = int(big[0])
            raise ValueError(f"{field}: {self.state_names[i]} = {x[i]:.4g} exceeds {STATE_LIMIT:g} in magnitude")
        return x

    def trajectory(self, names, q, dq, field: str) -> np.ndarray:
        """States (K, n) of a JointTrajectory's positions (K, k) and velocities (K, k) (with no
        velocity states: dq empty). ValueError naming the field."""
        order = self._order(names, f"{field}.joint_names")
        k = len(order)
        q, dq = np.asarray(q, float), np.asarray(dq, float)
        need_v = bool(self.velocities)
        if q.ndim != 2 or q.shape[0] < 2 or q.shape[1] != k or (need_v and dq.shape != q.shape):
            raise ValueError(f"{field} needs >= 2 points with {k} positions"
                             + (f" and {k} velocities" if need_v else "")
                             + f", got {q.shape} / {dq.shape}")
        X = np.zeros((q.shape[0], self.n))
        X[:, list(self.positions)] = q[:, order]
        if need_v:
            X[:, list(self.velocities)] = dq[:, order]
        if not np.all(np.isfinite(X)):
            raise ValueError(f"{field} contains NaN or inf")
        return X

    def controls(self, names, U, field: str = MUSCLE_COMMANDS) -> np.ndarray:
        """Controls (K, m) in the model's order from a trajectory's joint_names and positions."""
        names, want = list(names or []), list(self.control_names)
        if sorted(names) != sorted(want) or len(set(names)) != len(names):
            unknown = sorted(set(names) - set(want))
            raise ValueError(f"{field}.joint_names must be the model's controls {want}"
                             + (f"; unknown: {V.summary(unknown)}" if unknown else f", got {V.summary(names)}"))
        return np.asarray(U, float)[:, [names.index(c) for c in want]]
