"""`sooc bag markers BAG OUT.png`: the last plan_markers and simulated/markers of a bag, drawn as
RViz / Foxglove's 3D panel show them from above (x-y plane of the `shoulder` frame)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .. import contract as T
from . import figures as F

LINE_STRIP, LINE_LIST, POINTS = 4, 5, 8  # visualization_msgs/Marker types drawn here


def last_marker_arrays(bag: str | Path) -> dict:
    """{topic: the last MarkerArray recorded on it} for the *plan_markers / *simulated/markers topics."""
    from mcap.reader import make_reader

    from ..bag.errors import bag_file, read_summary, reading
    from .bagdata import Decoders

    bag = bag_file(bag)  # a rosbag2 folder's .mcap, or the file
    summary = read_summary(bag)
    topics = [ch.topic for ch in summary.channels.values()
              if ch.topic.endswith(T.PLAN_MARKERS) or ch.topic.endswith(T.SIM_MARKERS)]
    last = {}
    with reading(bag, "reading markers"), open(bag, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            last[channel.topic] = (schema, channel, message)
    decoders = Decoders()  # only the last array of each topic is decoded
    return {t: decoders.decode(*rec) for t, rec in last.items()}


def draw(bag: str | Path, out: str | Path) -> Path:
    arrays = last_marker_arrays(bag)
    if not arrays:
        raise ValueError(f"{bag}: no plan_markers or simulated/markers messages")
    plt = F.pyplot()
    fig, ax = plt.subplots(figsize=(7, 6))
    for topic, arr in sorted(arrays.items()):
        for m in arr.markers:
            if m.action != 0 or not m.points:
                continue
            xy = np.array([[p.x, p.y] for p in m.points])
            color = (m.color.r, m.color.g, m.color.b, max(m.color.a, 0.3))
            label = m.ns if m.id == 0 else None
            if m.type == POINTS:
                ax.scatter(xy[:, 0], xy[:, 1], s=6, color=color, label=label, zorder=3)
            elif m.type == LINE_LIST:
                for a, b in zip(xy[0::2], xy[1::2]):
                    ax.plot([a[0], b[0]], [a[1], b[1]], color=color, lw=2)
            else:
                lw = 3.0 if m.ns.startswith("plan/arm") else (0.6 if m.ns == "batch/paths" else 1.2)
                ax.plot(xy[:, 0], xy[:, 1], color=color, lw=lw, label=label,
                        marker="o" if m.ns.startswith("plan/arm") else None, ms=4)
    ax.set(xlabel="x (m, frame shoulder)", ylabel="y (m, frame shoulder)",
           title=f"markers of {Path(bag).name}: " + ", ".join(sorted(arrays)))
    ax.axis("equal")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
