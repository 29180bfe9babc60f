"""The predicted mean played back as joint states (ROS-free core of plan_player_node): positions
and velocities interpolated at a time along the plan, looped with a hold at the end, so
robot_state_publisher and RViz show the model moving along its newest plan."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from .settings import setting

__all__ = ["PlayerConfig", "Playback"]


@dataclass
class PlayerConfig:
    """plan_player_node's parameters (sooc_ros.settings)."""

    publish_rate: float = setting(50.0, "joint states published per second (Hz; set at start)", 0.1, 1000.0,
                                  read_only=True)
    real_time_factor: float = setting(1.0, "plan seconds played per second", 0.01, 100.0)
    loop: bool = setting(True, "play the plan again after the hold (else stay at its end)")
    hold: float = setting(0.5, "s the end pose is held before the plan plays again", 0.0, 60.0)


@dataclass
class Playback:
    """One plan's mean: t (K,) from 0, positions q (K, J), velocities dq (K, J) or None."""

    names: tuple
    t: np.ndarray
    q: np.ndarray
    dq: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.t, self.q = np.asarray(self.t, float), np.asarray(self.q, float).reshape(len(self.t), -1)
        if self.t.size < 2 or np.any(np.diff(self.t) <= 0) or not np.all(np.isfinite(self.q)):
            raise ValueError("a played plan needs >= 2 increasing times and finite positions")
        if self.q.shape[1] != len(self.names):
            raise ValueError(f"{self.q.shape[1]} positions for {len(self.names)} names")
        if self.dq is not None and np.size(self.dq) == 0:
            self.dq = None
        if self.dq is not None:
            self.dq = np.asarray(self.dq, float).reshape(self.q.shape)

    def plan_time(self, elapsed: float, config: PlayerConfig) -> float:
        """The plan's time shown `elapsed` wall seconds after playing began."""
        T = float(self.t[-1] - self.t[0])
        s = max(0.0, float(elapsed)) * config.real_time_factor
        if config.loop:
            s = s % (T + config.hold * config.real_time_factor)
        return float(self.t[0] + min(s, T))

    def at(self, elapsed: float, config: PlayerConfig) -> tuple:
        """(positions (J,), velocities (J,) or None) at plan_time, linearly interpolated; the
        velocities are zero while the end pose is held."""
        tau = self.plan_time(elapsed, config)
        q = np.array([np.interp(tau, self.t, self.q[:, j]) for j in range(self.q.shape[1])])
        if self.dq is None:
            return q, None
        dq = np.array([np.interp(tau, self.t, self.dq[:, j]) for j in range(self.dq.shape[1])])
        return q, (np.zeros_like(dq) if tau >= self.t[-1] else dq)
