"""Process helpers for tests (no ROS): who is running, stopping one within a time limit."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path


def package_prefix() -> Path:
    """The install prefix of sooc_ros, as `ros2 run` finds it: the venv (make test) or a colcon
    workspace's install/sooc_ros (colcon test), from the ament index."""
    from ament_index_python.packages import get_package_prefix

    return Path(get_package_prefix("sooc_ros"))


def share_dir() -> Path:
    return package_prefix() / "share" / "sooc_ros"


def sooc_exe() -> str:
    """The `sooc` command: the launcher in lib/sooc_ros, where both installs put it."""
    return str(package_prefix() / "lib" / "sooc_ros" / "sooc")


def tool(name: str) -> str:
    """A command of a pip-installed test tool (pymcap-cli, check_urdf): the interpreter's bin/
    first, else PATH."""
    here = Path(sys.executable).parent / name
    found = str(here) if here.is_file() and os.access(here, os.X_OK) else shutil.which(name)
    assert found, f"{name} is not installed (the test extra)"
    return found


def processes_naming(text: str) -> list:
    """PIDs of the processes whose command line contains text."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if text.encode() in (d / "cmdline").read_bytes():
                    found.append(int(d.name))
            except OSError:
                pass
    return found


class Output:
    """A process's output lines, collected on a thread as they come."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list = []
        self._thread = threading.Thread(target=lambda: self.lines.extend(proc.stdout), daemon=True)
        self._thread.start()

    def has(self, text: str) -> bool:
        return any(text in ln for ln in self.lines)

    def wait_for(self, text: str, timeout: float, poll: float = 0.01) -> bool:
        end = time.time() + timeout
        while time.time() < end and not self.has(text):
            time.sleep(poll)
        return self.has(text)

    def text(self) -> str:
        self._thread.join(timeout=2)
        return "".join(self.lines)


def stop_within(proc: subprocess.Popen, sig: int, limit: float) -> float | None:
    """Send sig; seconds until the process ended, or None (and killed) if it outlived limit."""
    proc.send_signal(sig)
    t0 = time.time()
    try:
        proc.wait(timeout=limit)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return None
    return time.time() - t0


class cpu_load:
    """Context manager: `n` processes spinning on the CPU while the block runs (a busy machine,
    where races between DDS delivery and a node's executor show up)."""

    def __init__(self, n: int = 2) -> None:
        self.n, self.procs = n, []

    def __enter__(self) -> "cpu_load":
        import sys

        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(self.n)]
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            p.kill()
            p.wait()


EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "sooc_antagonist"


def install_example() -> None:
    """pip install the example model package (examples/sooc_antagonist) into this venv, as a
    user would, unless it is installed already."""
    import sys

    try:
        import sooc_antagonist  # noqa: F401
        return
    except ImportError:
        pass
    r = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", str(EXAMPLE)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
