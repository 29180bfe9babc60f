"""The QoS profiles of the topic contract (README, "Planner node"), in one place for every node and
reader; importing this loads rclpy only, not the solver."""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def qos_latched(depth: int = 1) -> QoSProfile:
    """Reliable, transient local: plans, statuses and markers that late joiners still get."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def qos_reliable(depth: int = 10) -> QoSProfile:
    """Reliable, volatile: requests and streams."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
