"""Full ros2msg schema text of a message type, from the .msg files under <prefix>/share/<pkg>/msg/.

The text is the type's .msg, then for each nested type (depth first, each once) a line of 80 '=',
a line 'MSG: pkg/Type' and that type's .msg: what rosbag2 stores and decoders need.
"""
from __future__ import annotations

import os
import re
import sys
from functools import lru_cache
from pathlib import Path

PRIMITIVES = {"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
              "int32", "uint32", "int64", "uint64", "string", "wstring"}
SEPARATOR = "=" * 80


def _prefixes() -> list[Path]:
    paths = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    return paths + [Path(sys.prefix)]


@lru_cache(maxsize=None)
def msg_file(type_name: str) -> Path:
    """Path of pkg/msg/Type.msg (type_name 'pkg/msg/Type' or 'pkg/Type')."""
    pkg, _, name = _split(type_name)
    for prefix in _prefixes():
        path = prefix / "share" / pkg / "msg" / f"{name}.msg"
        if path.is_file():
            return path
    raise ValueError(f"no .msg file for {type_name} under share/{pkg}/msg/ of {[str(p) for p in _prefixes()]}")


def _split(type_name: str) -> tuple[str, str, str]:
    parts = type_name.split("/")
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    if len(parts) == 2:
        return parts[0], "msg", parts[1]
    raise ValueError(f"message type must look like pkg/msg/Type, got {type_name!r}")


def _field_types(text: str, pkg: str) -> list[str]:
    """Nested (non-primitive) field types of a .msg text as pkg/Type."""
    out = []
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if "=" in line.replace("<=", ""):
            continue  # a constant
        ftype = line.split()[0]
        base = re.sub(r"\[.*?\]$", "", ftype)
        base = re.sub(r"<=\d+$", "", base)
        if base in PRIMITIVES:
            continue
        if base == "Header":
            base = "std_msgs/Header"
        if "/" not in base:
            base = f"{pkg}/{base}"
        out.append(base)
    return out


@lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The concatenated definition of type_name ('pkg/msg/Type')."""
    pkg, _, name = _split(type_name)
    top = msg_file(type_name).read_text()
    parts = [top.rstrip("\n")]
    seen = set()
    stack = list(reversed(_field_types(top, pkg)))
    order = []

    def visit(t: str) -> None:
        if t in seen:
            return
        seen.add(t)
        order.append(t)
        p, _, _ = _split(t)
        for sub in _field_types(msg_file(t).read_text(), p):
            visit(sub)

    for t in reversed(stack):
        visit(t)
    for t in order:
        parts.append(f"{SEPARATOR}\nMSG: {t}\n{msg_file(t).read_text().rstrip(chr(10))}")
    return "\n".join(parts) + "\n"
