"""Rebuild an mcap whose end is missing (a recorder killed mid-write): keep every readable record."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from .writer import BagWriter


def repair(src: str | Path, dst: str | Path, chunk_size: int = 1024 * 1024) -> dict:
    """Copy every schema, channel and message that can be read from src (a .mcap or a rosbag2
    folder) into a complete dst (a .mcap, or a folder: BagWriter's layout).

    Returns {"messages": n, "channels": c, "truncated": bool, "error": str}.
    """
    from .errors import check_file

    src, dst = check_file(src), Path(dst)
    if src.resolve() == dst.resolve() or (dst.exists() and os.path.samefile(src, dst)):
        # samefile: the same device and inode, so hard links to the input are refused too
        raise ValueError(f"repair: output {str(dst)!r} is the input file itself")
    if dst.exists():
        raise ValueError(f"repair: output {str(dst)!r} exists; remove it or choose another name")
    # dst: a .mcap file, or a rosbag2 folder (BagWriter's layout, named after dst), written under
    # a hidden partial name and renamed
    folder = dst.suffix != ".mcap"
    partial = dst.with_name(f".{dst.name}.partial")
    try:
        out = BagWriter(partial / dst.name if folder else partial.with_suffix(".partial.mcap"),
                        chunk_size=chunk_size)
        result = _copy(src, out)
        out.close()
        os.replace(out.folder if folder else out.path, dst)  # the output appears complete, or not at all
    finally:
        shutil.rmtree(partial, ignore_errors=True)
        partial.with_suffix(".partial.mcap").unlink(missing_ok=True)
    return result


def _copy(src: Path, out: BagWriter) -> dict:
    """Every readable message of src into out, up to the first damaged record."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    count, truncated, error = 0, False, ""
    with open(src, "rb") as f:
        reader = StreamReader(f, validate_crcs=True)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    if not out.has_topic(ch.topic):
                        sc = schemas[ch.schema_id]
                        out.add_topic(ch.topic, sc.name, ch.metadata.get("offered_qos_profiles", ""),
                                      definition=sc.data.decode())
                    out.write(ch.topic, rec.data, rec.log_time, rec.publish_time)
                    count += 1
        except OSError:  # writing the output failed (e.g. a full disk): not a damaged input
            raise
        except (McapError, EOFError, ValueError, Exception) as exc:  # noqa: BLE001 - the tail is damaged
            truncated, error = True, f"{type(exc).__name__}: {exc}"
    return {"messages": count, "channels": len(out._channels), "truncated": truncated, "error": error}
