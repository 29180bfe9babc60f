import os
import sys
from pathlib import Path

import pytest

# Tests run against the installed package (make test runs from test/): make sure the repository
# root is not shadowing it, and that ros2run-style lookups see the venv prefix.
os.environ.setdefault("AMENT_PREFIX_PATH", sys.prefix)
os.environ.setdefault("MPLBACKEND", "Agg")
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO
