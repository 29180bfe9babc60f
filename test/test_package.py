"""The installed package is found the way `ros2 run` finds it."""
import os
import subprocess
import sys
from pathlib import Path

from conftest import EXECUTABLES


def _ros2run_lookup(package: str, executable: str) -> Path:
    """What ros2run does: the package prefix from the ament index, then lib/<pkg>/<exe>."""
    from ament_index_python.packages import get_package_prefix

    prefix = Path(get_package_prefix(package))
    candidates = [p for p in (prefix / "lib" / package).iterdir()
                  if p.name == executable and p.is_file() and os.access(p, os.X_OK)]
    assert candidates, f"{executable} not found in {prefix / 'lib' / package}"
    return candidates[0]


def test_every_executable_found_and_runs_help():
    env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix)
    os.environ["AMENT_PREFIX_PATH"] = sys.prefix
    for exe in EXECUTABLES:
        path = _ros2run_lookup("sooc_ros", exe)
        assert path.read_text().startswith("#!/bin/sh")
        r = subprocess.run([str(path), "--help"], capture_output=True, text=True, env=env, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "usage:" in r.stdout


def test_share_files_installed():
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory("sooc_ros"))
    assert (share / "package.xml").is_file()
    for name in ("arm6.yaml", "arm_reaching.yaml", "planner.yaml", "spider.yaml", "stiffness1d.yaml"):
        assert (share / "config" / name).is_file(), name


def test_installed_package_is_not_the_source_tree(repo_root):
    import sooc_ros

    assert Path(sooc_ros.__file__).resolve().parents[1] != repo_root


def test_core_does_not_import_rclpy(repo_root):
    code = ("import sys, sooc_ros.core, sooc_ros.models.arm6, sooc_ros.models.tasks; "
            "assert 'rclpy' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_sooc_cli_plan_spider(tmp_path):
    sooc = Path(sys.prefix) / "bin" / "sooc"
    r = subprocess.run([str(sooc), "plan", "spider.yaml", "--json", "--out", str(tmp_path / "p.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import json

    out = json.loads(r.stdout)
    assert out["chosen"] == "left" and out["left"]["success"]
    assert (tmp_path / "p_left.npz").is_file()


def test_sooc_cli_reports_bad_task_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: arm6\ntask: {N: -3}\n")
    sooc = Path(sys.prefix) / "bin" / "sooc"
    r = subprocess.run([str(sooc), "plan", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "N" in r.stderr and "Traceback" not in r.stderr


def test_cli_missing_files_are_clear_errors(tmp_path):
    sooc = str(Path(sys.prefix) / "bin" / "sooc")
    for args in (["replay", str(tmp_path / "none.mcap")], ["analyze", str(tmp_path / "none.mcap"), "--out", str(tmp_path)],
                 ["bag", "info", str(tmp_path / "none.mcap")], ["bag", "repair", str(tmp_path / "none.mcap"), str(tmp_path / "o.mcap")]):
        r = subprocess.run([sooc, *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "none.mcap" in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "o.mcap").exists()
