"""The typed plan (sooc_interfaces/msg/Plan) as arrays, ROS-free: it reads any object with the
message's fields (rclpy's message in the nodes, mcap_ros2's decoded one in the bag analysis)."""
from __future__ import annotations

import numpy as np

__all__ = ["plan_arrays"]


def plan_arrays(msg) -> dict:
    """sooc_interfaces/msg/Plan -> {t (K,), controls (N, m), mean (K, n), covariance (K, n, n),
    outputs {name: (K, r, c)}, stamp, and where the plan has them gains (N, m, n) and
    closed_loop_covariance (K, n, n)}
    (ValueError naming a block whose size does not fit the names)."""
    n, m = len(msg.state_names), len(msg.control_names)
    t = np.asarray(msg.t, float)
    K = t.size
    blocks = {"controls": (max(K - 1, 0), m), "mean": (K, n), "covariance": (K, n, n)}
    out = {"t": t}
    for name, shape in blocks.items():
        a = np.asarray(getattr(msg, name), float)
        if a.size != int(np.prod(shape)):
            raise ValueError(f"plan.{name} has {a.size} values, expected {'x'.join(map(str, shape))}")
        out[name] = a.reshape(shape)
    gains = np.asarray(getattr(msg, "gains", ()), float)  # (older plans have no gains)
    if gains.size:
        blocks = {"gains": (max(K - 1, 0), m, n), "closed_loop_covariance": (K, n, n)}
        for name, shape in blocks.items():
            a = np.asarray(getattr(msg, name), float)
            if a.size != int(np.prod(shape)):
                raise ValueError(f"plan.{name} has {a.size} values, expected {'x'.join(map(str, shape))}")
            out[name] = a.reshape(shape)
    elif len(getattr(msg, "closed_loop_covariance", ())):
        raise ValueError("plan.closed_loop_covariance is set without plan.gains")
    data, at, outs = np.asarray(msg.outputs, float), 0, {}
    for k, r, c in zip(msg.output_names, msg.output_rows, msg.output_cols):
        size = K * r * c
        if at + size > data.size:
            raise ValueError(f"plan.outputs is too short for output {k!r} ({K}x{r}x{c})")
        outs[k], at = data[at:at + size].reshape(K, r, c), at + size
    out["outputs"] = outs
    out["stamp"] = (msg.header.stamp.sec, msg.header.stamp.nanosec)
    return out
