"""Chunked, zstd-compressed mcap writer with a crash guarantee, in rosbag2's layout.

An output path without the .mcap suffix is a bag folder as `ros2 bag record -o NAME` writes it:
NAME/NAME_0.mcap and NAME/metadata.yaml (rosbag2's metadata, version 9 as Jazzy writes it:
message counts, start and duration, each topic with its type and offered QoS). A path ending in
.mcap, or one that exists and is not a folder, is that one file, without metadata. Every completed chunk goes straight to the operating
system (no user-space buffer), so after a SIGKILL every message of every completed chunk is on
disk; `flush()` (the recorder calls it every `flush_interval` s) completes the chunk in progress
and rewrites metadata.yaml (atomically) with what is on disk. `repair()` rebuilds a file's summary.
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Optional

from mcap.writer import CompressionType, IndexType, Writer

from .qos import parse_offered_qos
from .schema import message_definition

__all__ = ["BagWriter", "METADATA", "METADATA_VERSION", "storage_paths"]

METADATA = "metadata.yaml"
METADATA_VERSION = 9  # rosbag2's metadata version in Jazzy


def storage_paths(output: str | Path) -> tuple[Optional[Path], Path]:
    """(bag folder or None, the .mcap file) of an output path: NAME.mcap, or a path that exists
    and is not a folder (a file, a device), is one file; any other path is a rosbag2 folder NAME/
    holding NAME_0.mcap and metadata.yaml."""
    out = Path(output)
    if out.suffix == ".mcap" or (out.exists() and not out.is_dir()):
        return None, out
    return out, out / f"{out.name}_0.mcap"


def _writable_folder(folder: Path) -> None:
    """A bag folder to write: new, empty, or a bag of ours (metadata.yaml and .mcap files only,
    replaced as a file output is); anything else is refused, so no user file is overwritten."""
    if folder.is_dir():
        other = [p.name for p in folder.iterdir()
                 if not (p.name in (METADATA, f".{METADATA}.tmp") or p.suffix == ".mcap")]
        if other:
            raise ValueError(f"{folder} holds files that are not a bag's ({', '.join(sorted(other)[:3])}); "
                             "choose another output")
        for p in folder.iterdir():
            p.unlink()
    folder.mkdir(parents=True, exist_ok=True)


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
    """Write ROS 2 messages (CDR bytes) as rosbag2 does: a bag folder (``output`` without the
    .mcap suffix: output/NAME_0.mcap and output/metadata.yaml) or one .mcap file. ``path`` is the
    .mcap written, ``folder`` the bag folder (None for a file output)."""

    def __init__(self, output: str | Path, chunk_size: int = 256 * 1024, compression: str = "zstd") -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {list(COMPRESSIONS)}, got {compression!r}")
        if chunk_size < 1024:
            raise ValueError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
        self.folder, self.path = storage_paths(output)
        if self.folder is not None:
            _writable_folder(self.folder)
        elif self.path.parent and not self.path.parent.exists():
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[int, int] = {}
        self._topics: dict[str, tuple] = {}  # topic -> (type, offered QoS YAML), for metadata.yaml
        self._flushed: dict[str, int] = {}  # topic -> messages on disk at the last flush
        self._span: Optional[list] = None  # [first, last] log time (ns) of the messages on disk
        self._pending_span: Optional[list] = None
        self.count = 0
        self.bytes = 0
        self._dirty = False
        self.closed = False
        self._raw = _Unbuffered(self.path)
        try:
            # no attachment index: with none written, its summary offset would point at an empty
            # group (`mcap doctor`: SUMMARY_OFFSET_WITHOUT_GROUP)
            self._writer = Writer(_Stream(self._raw), chunk_size=chunk_size,
                                  compression=COMPRESSIONS[compression],
                                  index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA)
            self._writer.start(profile="ros2", library="sooc_ros")
            self._writer.add_metadata("rosbag2", {"ROS_DISTRO": ROS_DISTRO})  # as rosbag2's mcap storage
            self._write_metadata()
        except BaseException:  # interrupted (a stop while a node is made): no half-begun bag stays
            self._raw.close()
            if self.path.is_file():  # never a device such as /dev/full
                self.path.unlink(missing_ok=True)
            if self.folder is not None:
                (self.folder / METADATA).unlink(missing_ok=True)
            raise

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
        self._topics[topic] = (type_name, offered_qos)
        return cid

    def has_topic(self, topic: str) -> bool:
        return topic in self._channels

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: Optional[int] = None) -> None:
        cid = self._channels[topic]
        self._writer.add_message(channel_id=cid, log_time=int(log_time_ns), data=data,
                                 publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                                 sequence=self._seq[cid])
        self._seq[cid] += 1
        t = int(log_time_ns)
        span = self._pending_span
        self._pending_span = [t, t] if span is None else [min(span[0], t), max(span[1], t)]
        self.count += 1
        self.bytes += len(data)
        self._dirty = True

    def write_message(self, topic: str, msg, log_time_ns: int, publish_time_ns: Optional[int] = None) -> None:
        """Serialize an rclpy message (serialize_message, trimmed to its exact CDR length) and write it."""
        from .cdr import serialize

        self.write(topic, serialize(msg), log_time_ns, publish_time_ns)

    def flush(self) -> None:
        """Complete the chunk in progress so it is on disk, and say so in metadata.yaml."""
        if self._dirty and not self.closed:
            self._writer.flush()
            self._dirty = False
            self._on_disk()
            self._write_metadata()

    def close(self) -> None:
        if self.closed:
            return
        self._writer.finish()
        self._raw.close()
        self.closed = True
        self._on_disk()
        self._write_metadata()

    def _on_disk(self) -> None:
        self._flushed = {topic: self._seq[cid] for topic, cid in self._channels.items()}
        self._span = self._pending_span

    def metadata(self) -> dict:
        """rosbag2's metadata (version 9) of what is on disk: what metadata.yaml holds."""
        first, last = self._span if self._span is not None else (0, 0)
        count = sum(self._flushed.values())
        name = self.path.name
        return {"rosbag2_bagfile_information": {
            "version": METADATA_VERSION,
            "storage_identifier": "mcap",
            "duration": {"nanoseconds": int(last - first)},
            "starting_time": {"nanoseconds_since_epoch": int(first)},
            "message_count": int(count),
            "topics_with_message_count": [
                {"topic_metadata": {"name": topic, "type": type_name, "serialization_format": "cdr",
                                    "offered_qos_profiles": parse_offered_qos(qos),
                                    "type_description_hash": ""},
                 "message_count": int(self._flushed.get(topic, 0))}
                for topic, (type_name, qos) in self._topics.items()],
            # chunk compression is the mcap storage's own (as rosbag2's storage presets), not
            # rosbag2's file or message compression
            "compression_format": "",
            "compression_mode": "",
            "relative_file_paths": [name],
            "files": [{"path": name, "starting_time": {"nanoseconds_since_epoch": int(first)},
                       "duration": {"nanoseconds": int(last - first)}, "message_count": int(count)}],
            "custom_data": None,
            "ros_distro": ROS_DISTRO,
        }}

    def _write_metadata(self) -> None:
        if self.folder is None:
            return
        import yaml

        tmp = self.folder / f".{METADATA}.tmp"
        tmp.write_text(yaml.safe_dump(self.metadata(), sort_keys=False))
        os.replace(tmp, self.folder / METADATA)  # a reader sees the old file or the new one
