"""`sooc bag info`: what `ros2 bag info` prints, from the mcap summary."""
from __future__ import annotations

from pathlib import Path


def info(path: str | Path) -> str:
    from .errors import bag_file, read_summary, reading

    path = bag_file(path)  # a rosbag2 folder's .mcap, or the file
    summary = read_summary(path)
    st = summary.statistics
    dur = (st.message_end_time - st.message_start_time) * 1e-9
    lines = [f"file: {path}", f"messages: {st.message_count}", f"chunks: {st.chunk_count}",
             f"duration: {dur:.3f} s", "topics:"]
    with reading(path, "reading the channels"):  # a damaged summary may name a missing schema
        for cid, ch in sorted(summary.channels.items(), key=lambda kv: kv[1].topic):
            sc = summary.schemas[ch.schema_id]
            lines.append(f"  {ch.topic}  {sc.name}  {st.channel_message_counts.get(cid, 0)} msgs  "
                         f"{ch.message_encoding}")
    return "\n".join(lines)
