import os
import sys
from pathlib import Path

import pytest

# Tests run against the installed package (make test runs from test/): make sure the repository
# root is not shadowing it, and that ros2run-style lookups see the venv prefix.
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ.setdefault("MPLBACKEND", "Agg")
REPO = Path(__file__).resolve().parents[1]
# `colcon test` runs `python -m pytest` in the source folder, which puts it first on sys.path:
# the tests are of the installed package (install/sooc_ros), as with make test
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != REPO]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO

# DDS traffic stays on this machine and away from other runs.
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
os.environ.setdefault("ROS_DOMAIN_ID", str(20 + os.getpid() % 80))
EXECUTABLES = ("planner_node", "plant_simulator_node", "recorder_node")


@pytest.fixture(scope="session")
def executables():
    return EXECUTABLES
