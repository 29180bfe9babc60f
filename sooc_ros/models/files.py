"""Where task and model files are found, and how they are read (one line naming the file on error)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import yaml

__all__ = ["config_dir", "resolve_config", "load_yaml"]


def config_dir() -> Path:
    """The package's config folder: the source tree's, else the installed share/sooc_ros/config."""
    here = Path(__file__).resolve().parents[2] / "config"
    if here.is_dir():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("sooc_ros")) / "config"
    except Exception:  # noqa: BLE001 - no ament index: fall back to the prefix layout
        import sys

        return Path(sys.prefix) / "share" / "sooc_ros" / "config"


def resolve_config(name: str | Path, relative_to: Optional[Path] = None) -> Path:
    p = Path(name)
    for cand in ([relative_to / p] if relative_to else []) + [p, config_dir() / p]:
        if cand.is_file():
            return cand
    raise ValueError(f"config file {str(name)!r} not found (looked beside the task file, "
                     f"in the working directory and in {config_dir()})")


MAX_BYTES = 1 << 20      # a task or model file's size
MAX_VALUES = 100_000     # scalars it holds once every YAML alias is expanded
MAX_DEPTH = 64           # nesting of its lists and mappings


def _expanded_size(data) -> int:
    """The number of scalars data holds with every shared (aliased) part counted each time it
    appears, counted iteratively and stopped past MAX_VALUES; ValueError past MAX_DEPTH."""
    count, stack = 0, [(data, 0)]
    while stack:
        item, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise ValueError(f"nested deeper than {MAX_DEPTH} levels")
        if isinstance(item, dict):
            stack.extend((v, depth + 1) for v in item.values())
            count += len(item)
        elif isinstance(item, (list, tuple)):
            stack.extend((v, depth + 1) for v in item)
        else:
            count += 1
        if count > MAX_VALUES:
            break
    return count


def load_yaml(path: Path) -> dict:
    """A YAML file's top-level mapping; one line naming the file for a file that is not one, too
    large (MAX_BYTES), too deep (MAX_DEPTH) or that expands past MAX_VALUES (an alias bomb)."""
    try:
        size = Path(path).stat().st_size
        if size > MAX_BYTES:
            raise ValueError(f"{path}: {size} bytes; a task or model file is at most {MAX_BYTES} bytes")
        with open(path, "rb") as fh:
            text = fh.read(MAX_BYTES + 1).decode("utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: invalid YAML: {str(exc)[:500]}") from None
    except RecursionError:
        raise ValueError(f"{path}: nested deeper than {MAX_DEPTH} levels") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    try:
        if _expanded_size(data) > MAX_VALUES:
            raise ValueError(f"holds more than {MAX_VALUES} values once its aliases are expanded")
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return data
