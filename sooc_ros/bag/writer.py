"""Chunked, zstd-compressed mcap writer with a crash guarantee.

Every completed chunk goes straight to the operating system (no user-space buffer), so after a
SIGKILL every message of every completed chunk is on disk; `flush()` (the recorder calls it every
`flush_interval` s) completes the chunk in progress. `repair()` rebuilds a file's summary.
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Optional

from mcap.writer import CompressionType, IndexType, Writer

from .schema import message_definition


class _Unbuffered(io.RawIOBase):
    """File wrapper that mcap does not re-buffer: each write reaches the OS at once."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "wb", buffering=0)  # noqa: SIM115 - closed in close()

    def write(self, b) -> int:
        view = memoryview(b)
        while view:
            n = self._f.write(view)
            view = view[n:]
        return len(b)

    def tell(self) -> int:
        return self._f.tell()

    def flush(self) -> None:
        pass

    def writable(self) -> bool:
        return True

    def fsync(self) -> None:
        os.fsync(self._f.fileno())

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()
        super().close()


class _Stream:
    # mcap wraps RawIOBase instances in a BufferedWriter; this plain object is used as is.
    def __init__(self, raw: _Unbuffered) -> None:
        self.raw = raw
        self.write, self.tell, self.flush, self.close = raw.write, raw.tell, raw.flush, raw.close


ROS_DISTRO = "jazzy"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class BagWriter:
    """Write ROS 2 messages (CDR bytes) to one .mcap as rosbag2 does."""

    def __init__(self, path: str | Path, chunk_size: int = 256 * 1024, compression: str = "zstd") -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {list(COMPRESSIONS)}, got {compression!r}")
        if chunk_size < 1024:
            raise ValueError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
        self.path = Path(path)
        if self.path.parent and not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._raw = _Unbuffered(self.path)
        # no attachment index: with none written, its summary offset would point at an empty
        # group (`mcap doctor`: SUMMARY_OFFSET_WITHOUT_GROUP)
        self._writer = Writer(_Stream(self._raw), chunk_size=chunk_size,
                              compression=COMPRESSIONS[compression],
                              index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA)
        self._writer.start(profile="ros2", library="sooc_ros")
        self._writer.add_metadata("rosbag2", {"ROS_DISTRO": ROS_DISTRO})  # as rosbag2's mcap storage
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self.count = 0
        self.bytes = 0
        self._dirty = False
        self.closed = False

    def add_topic(self, topic: str, type_name: str, offered_qos: str = "",
                  definition: Optional[str] = None) -> int:
        if topic in self._channels:
            return self._channels[topic]
        if type_name not in self._schemas:
            text = definition if definition is not None else message_definition(type_name)
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=text.encode())
        cid = self._writer.register_channel(topic=topic, message_encoding="cdr",
                                            schema_id=self._schemas[type_name],
                                            metadata={"offered_qos_profiles": offered_qos})
        self._channels[topic] = cid
        self._seq[cid] = 0
        return cid

    def has_topic(self, topic: str) -> bool:
        return topic in self._channels

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: Optional[int] = None) -> None:
        cid = self._channels[topic]
        self._writer.add_message(channel_id=cid, log_time=int(log_time_ns), data=data,
                                 publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                                 sequence=self._seq[cid])
        self._seq[cid] += 1
        self.count += 1
        self.bytes += len(data)
        self._dirty = True

    def write_message(self, topic: str, msg, log_time_ns: int, publish_time_ns: Optional[int] = None) -> None:
        """Serialize an rclpy message (serialize_message, trimmed to its exact CDR length) and write it."""
        from .cdr import serialize

        self.write(topic, serialize(msg), log_time_ns, publish_time_ns)

    def flush(self) -> None:
        """Complete the chunk in progress so it is on disk."""
        if self._dirty and not self.closed:
            self._writer.flush()
            self._dirty = False

    def close(self) -> None:
        if self.closed:
            return
        self._writer.finish()
        self._raw.close()
        self.closed = True
