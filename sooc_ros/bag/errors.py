"""One exception family for bags that cannot be read, and the checks that raise it.

Every offline tool (`sooc bag info`, `sooc bag repair`, `sooc replay`, `sooc analyze`) opens a bag
through these, so an empty, truncated, random, bit-flipped or non-mcap file is one line naming the
file and the problem (the CLI exits 2 with it), never a traceback from the mcap library.
"""
from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

MAGIC = b"\x89MCAP0\r\n"


class BagError(ValueError):
    """A bag that cannot be read: the message names the file and the problem."""


REPAIR_HINT = "`sooc bag repair {path} OUT` recovers its complete chunks"


def bag_file(path: str | Path) -> Path:
    """The .mcap of a bag: a rosbag2 folder's storage file (metadata.yaml's relative_file_paths,
    else the folder's one .mcap), or the path itself (BagError: a folder without one .mcap)."""
    path = Path(path)
    if not path.is_dir():
        return path
    meta = path / "metadata.yaml"
    names = []
    if meta.is_file():
        import yaml

        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            names = [Path(str(p)).name for p in info["relative_file_paths"]]
            storage = info.get("storage_identifier", "mcap")
        except Exception as exc:  # noqa: BLE001 - YAMLError, KeyError, TypeError: one line
            raise BagError(f"{meta}: not rosbag2 metadata ({type(exc).__name__}: {str(exc)[:120]})") from None
        if storage != "mcap":
            raise BagError(f"{path}: storage {storage!r}; only mcap bags are read")
    else:  # e.g. a recorder killed before its first metadata.yaml
        names = sorted(p.name for p in path.glob("*.mcap"))
    if len(names) != 1:
        raise BagError(f"{path}: a bag folder with {len(names)} storage files ({', '.join(names[:3]) or 'none'}); "
                       "one .mcap is read (split bags are not)")
    return path / names[0]


def check_file(path: str | Path) -> Path:
    """The .mcap of a bag (a file, or a rosbag2 folder's: bag_file) when it exists, is not empty
    and starts with the mcap magic (else BagError)."""
    path = bag_file(path)
    if not path.exists():
        raise BagError(f"{path}: not found")
    if not path.is_file():
        raise BagError(f"{path}: not a file")
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
    if not head:
        raise BagError(f"{path}: empty file")
    if head != MAGIC:
        raise BagError(f"{path}: not an mcap file (it does not start with the mcap magic bytes)")
    return path


@contextmanager
def reading(path: str | Path, what: str = "reading"):
    """Turn any failure of the mcap library inside the block into a one-line BagError."""
    try:
        yield
    except BagError:
        raise
    except Exception as exc:  # noqa: BLE001 - McapError, EndOfFile, struct/zstd/lz4 errors, ...
        raise BagError(f"{path}: damaged or truncated ({what} failed: {type(exc).__name__}: "
                       f"{str(exc)[:200]}); {REPAIR_HINT.format(path=path)}") from None


def read_summary(path: str | Path):
    """The summary of a complete bag (a file or a rosbag2 folder), or BagError (truncated bags are
    told how to repair)."""
    from mcap.reader import make_reader

    path = check_file(path)
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - len(MAGIC)))
        if f.read() != MAGIC or path.stat().st_size < 2 * len(MAGIC):
            raise BagError(f"{path}: truncated (no mcap footer: e.g. a recorder killed mid-write); "
                           + REPAIR_HINT.format(path=path))
    with reading(path, "reading the summary"), open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    if summary is None or summary.statistics is None:
        raise BagError(f"{path}: no summary (truncated, e.g. a recorder killed mid-write); "
                       + REPAIR_HINT.format(path=path))
    return summary
