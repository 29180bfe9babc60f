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


@pytest.fixture(scope="module", autouse=True)
def _one_dds_participant_per_module():
    """The test clients (rosutil.Client) of one module share rclpy's default context, one DDS
    participant; at the module's end it is shut down, and the next module's first client makes a
    new one, so that no module inherits the discovery state (every endpoint of the earlier tests'
    nodes, killed ones among them) of those before it. With one participant for the whole
    session, two of four clean full-suite runs failed DDS tests late in the suite (summaries
    never received, trials never acknowledged) that pass when their module runs alone."""
    yield
    rclpy = sys.modules.get("rclpy")
    if rclpy is not None and rclpy.ok():
        rclpy.shutdown()


@pytest.fixture(scope="session")
def executables():
    return EXECUTABLES
