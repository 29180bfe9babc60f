"""offered_qos_profiles metadata (the YAML list rosbag2 writes) <-> rclpy QoSProfile."""
from __future__ import annotations

import yaml

_HISTORY = {1: "keep_last", 2: "keep_all", 0: "system_default"}
_RELIABILITY = {1: "reliable", 2: "best_effort", 0: "system_default"}
_DURABILITY = {1: "transient_local", 2: "volatile", 0: "system_default"}
_LIVELINESS = {1: "automatic", 3: "manual_by_topic", 0: "system_default"}
_INFINITE = {"sec": 2147483647, "nsec": 4294967295}


def _duration(d) -> dict:
    ns = getattr(d, "nanoseconds", None)
    if ns is None or ns == 0 or ns >= 9223372036854775807:
        return dict(_INFINITE) if ns not in (0,) else {"sec": 0, "nsec": 0}
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


def profile_dict(qos) -> dict:
    """One rosbag2 QoS entry from an rclpy QoSProfile."""
    return {
        "history": _HISTORY.get(int(qos.history), "keep_last"),
        "depth": int(qos.depth),
        "reliability": _RELIABILITY.get(int(qos.reliability), "reliable"),
        "durability": _DURABILITY.get(int(qos.durability), "volatile"),
        "deadline": _duration(qos.deadline),
        "lifespan": _duration(qos.lifespan),
        "liveliness": _LIVELINESS.get(int(qos.liveliness), "automatic"),
        "liveliness_lease_duration": _duration(qos.liveliness_lease_duration),
        "avoid_ros_namespace_conventions": bool(qos.avoid_ros_namespace_conventions),
    }


def offered_qos_yaml(profiles) -> str:
    return yaml.safe_dump([profile_dict(q) for q in profiles], sort_keys=False)


def parse_offered_qos(text: str) -> list[dict]:
    try:
        data = yaml.safe_load(text) if text else []
    except yaml.YAMLError:
        return []
    return data if isinstance(data, list) else []


def replay_profile(text: str, default_depth: int = 10):
    """An rclpy QoSProfile for republishing: durability and reliability of the recorded publishers
    (transient_local if any publisher offered it, reliable unless all were best effort)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    entries = parse_offered_qos(text)
    durable = any(e.get("durability") == "transient_local" for e in entries)
    best_effort = bool(entries) and all(e.get("reliability") == "best_effort" for e in entries)
    depth = max([int(e.get("depth", 0) or 0) for e in entries] + [default_depth if not durable else 1])
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.BEST_EFFORT if best_effort else ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE)
