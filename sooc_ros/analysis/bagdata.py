"""Read the planner / simulator topics of a bag into arrays, paired by stamp (no rclpy)."""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

STAMP_PREFIX = "stamp:"


def _stamp(h) -> tuple:
    return int(h.stamp.sec), int(h.stamp.nanosec)


def _dur(d) -> float:
    return d.sec + d.nanosec * 1e-9


def _traj(msg):
    t = np.array([_dur(p.time_from_start) for p in msg.points])
    pos = np.array([list(p.positions) for p in msg.points], float)
    vel = np.array([list(p.velocities) for p in msg.points], float) if msg.points and \
        all(len(p.velocities) == len(msg.joint_names) for p in msg.points) else None
    return t, pos, vel


def _values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def _num(text: str):
    import yaml

    try:
        return yaml.safe_load(text)
    except Exception:  # noqa: BLE001 - a value that is not YAML stays a string
        return text


@dataclass
class RecordedPlan:
    """One plan and what was recorded about it; arrays in the planner's units."""

    stamp: tuple
    muscle_names: list
    t: np.ndarray
    u: np.ndarray  # (N, 6)
    mean: Optional[np.ndarray] = None  # (N+1, 4)
    cov: Optional[np.ndarray] = None  # (N+1, 4, 4)
    status: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    trials: dict = field(default_factory=dict)  # trial index -> (N+1, 4)

    @property
    def paths(self) -> np.ndarray:
        return np.stack([self.trials[i] for i in sorted(self.trials)]) if self.trials else np.zeros((0,))


def _suffix(topic: str, name: str) -> bool:
    return topic == name or topic.endswith("/" + name)


def read_bag(path: str | Path) -> list[RecordedPlan]:
    """Plans of a bag (planner + simulator topics, any namespace), in stamp order."""
    from mcap_ros2.reader import read_ros2_messages

    commands, means, covs = {}, {}, {}
    statuses, summaries = {}, {}
    trials = defaultdict(dict)
    for m in read_ros2_messages(str(path)):
        topic, msg = m.channel.topic, m.ros_msg
        if _suffix(topic, "muscle_commands"):
            commands[_stamp(msg.header)] = msg
        elif _suffix(topic, "predicted_mean"):
            means[_stamp(msg.header)] = msg
        elif _suffix(topic, "predicted_covariance"):
            stamp = None
            for d in msg.layout.dim:
                if d.label.startswith(STAMP_PREFIX):
                    sec, _, ns = d.label[len(STAMP_PREFIX):].partition(".")
                    stamp = (int(sec), int(ns))
            dims = {d.label: d.size for d in msg.layout.dim}
            if stamp is not None and {"time", "rows", "cols"} <= set(dims):
                covs[stamp] = np.asarray(msg.data, float).reshape(dims["time"], dims["rows"], dims["cols"])
        elif _suffix(topic, "plan_status"):
            v = _values(msg)
            if msg.level == 0 and "request_stamp" in v:
                sec, _, ns = v["request_stamp"].partition(".")
                statuses[(int(sec), int(ns))] = v
        elif _suffix(topic, "simulated/summary"):
            v = _values(msg)
            if msg.level == 0 and "plan_stamp" in v:
                sec, _, ns = v["plan_stamp"].partition(".")
                summaries[(int(sec), int(ns))] = v
        elif _suffix(topic, "simulated/trial"):
            fid = msg.header.frame_id
            if fid.startswith("trial_"):
                _, q, dq = _traj(msg)
                trials[_stamp(msg.header)][int(fid[6:])] = np.hstack([q, dq])
    plans = []
    for stamp in sorted(commands):
        cm = commands[stamp]
        t, U, _ = _traj(cm)
        p = RecordedPlan(stamp, list(cm.joint_names), t, U[:-1],
                         status={k: _num(v) for k, v in statuses.get(stamp, {}).items()},
                         summary={k: _num(v) for k, v in summaries.get(stamp, {}).items()},
                         trials=dict(trials.get(stamp, {})))
        if stamp in means:
            _, q, dq = _traj(means[stamp])
            p.mean = np.hstack([q, dq])
        p.cov = covs.get(stamp)
        plans.append(p)
    return plans
