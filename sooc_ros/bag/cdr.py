"""Exact length of a classic (XCDR1) little/big-endian CDR message, walked from its .msg definition.

Why: rclpy's serialize_message on rmw_fastrtps (Jazzy) returns the *estimated* serialized size,
so its bytes can end with padding garbage that strict readers (rosbags) reject. Wire bytes (what
the recorder stores) are exact; bags written from serialize_message are trimmed with this.
"""
from __future__ import annotations

import re
from functools import lru_cache

from .schema import _split, msg_file

SIZES = {"bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
         "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8}


@lru_cache(maxsize=None)
def _fields(type_name: str) -> tuple:
    """((base type, array kind, fixed length), ...) with array kind '', 'fixed' or 'seq'."""
    pkg, _, _ = _split(type_name)
    out = []
    for line in msg_file(type_name).read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line or "=" in line.replace("<=", ""):
            continue
        ftype = line.split()[0]
        kind, n = "", 0
        m = re.match(r"^(.*)\[(<=)?(\d*)\]$", ftype)
        if m:
            ftype = m.group(1)
            if m.group(3) and not m.group(2):
                kind, n = "fixed", int(m.group(3))
            else:
                kind = "seq"
        ftype = re.sub(r"<=\d+$", "", ftype)
        if ftype == "Header":
            ftype = "std_msgs/Header"
        if ftype not in SIZES and ftype not in ("string", "wstring") and "/" not in ftype:
            ftype = f"{pkg}/{ftype}"
        out.append((ftype, kind, n))
    return tuple(out)


def cdr_length(data: bytes, type_name: str) -> int:
    """Number of meaningful bytes of data (including the 4-byte encapsulation header)."""
    if len(data) < 4:
        raise ValueError("CDR data shorter than its encapsulation header")
    order = "little" if data[1] & 1 else "big"
    pos = 0  # offset in the payload (alignment is relative to it)
    payload = memoryview(data)[4:]

    def align(p: int, a: int) -> int:
        return (p + a - 1) // a * a

    def u32(p: int) -> int:
        return int.from_bytes(payload[p:p + 4], order)

    def walk(t: str, p: int) -> int:
        if t in SIZES:
            return align(p, SIZES[t]) + SIZES[t]
        if t == "string":
            p = align(p, 4)
            return p + 4 + u32(p)
        if t == "wstring":
            p = align(p, 4)
            return p + 4 + 4 * u32(p)
        for ft, kind, n in _fields(_normal(t)):
            if kind == "":
                p = walk(ft, p)
                continue
            if kind == "seq":
                p = align(p, 4)
                n = u32(p)
                p += 4
            if ft in SIZES and n:
                p = align(p, SIZES[ft]) + SIZES[ft] * n
            else:
                for _ in range(n):
                    p = walk(ft, p)
        return p

    pos = walk(type_name, pos)
    if pos > len(payload):
        raise ValueError(f"CDR data of {type_name} is truncated ({len(payload)} < {pos} bytes)")
    return 4 + pos


def _normal(t: str) -> str:
    parts = t.split("/")
    return t if len(parts) == 3 else f"{parts[0]}/msg/{parts[1]}"


def serialize(msg) -> bytes:
    """serialize_message bytes trimmed to the exact CDR length."""
    from rclpy.serialization import serialize_message

    data = serialize_message(msg)
    type_name = f"{type(msg).__module__.split('.')[0]}/msg/{type(msg).__name__}"
    return data[:cdr_length(data, type_name)]
