"""An out-of-tree model (examples/sooc_antagonist) registered through the entry-point group
sooc_ros.models: found by name and by 'package.module:attribute', planned by `sooc plan` and
`sooc sweep`, its prediction checked by Monte Carlo (its SDE is linear in the state, so the
predicted moments are exact up to the integrators' error)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from sooc_ros.core import Solver, monte_carlo
from sooc_ros.models.base import get_model
from sooc_ros.models.tasks import load_task

from procutil import EXAMPLE, install_example
TASK = EXAMPLE / "sooc_antagonist" / "antagonist.yaml"


@pytest.fixture(scope="module", autouse=True)
def installed():
    """pip install the example into this venv (as a user would), once."""
    install_example()


def test_found_by_entry_point_and_by_reference():
    a, b = get_model("antagonist"), get_model("sooc_antagonist:MODEL")
    assert a is b and a.name == "antagonist" and a.positions == (0,) and a.velocities == (1,)
    with pytest.raises(ValueError, match="installed .*'antagonist'"):
        get_model("no_such_model")
    with pytest.raises(ValueError, match="has no attribute"):
        get_model("sooc_antagonist:NOPE")


def test_plan_matches_monte_carlo():
    spec = load_task(TASK, {"N": 40})
    plan = Solver(spec.problem).solve()
    assert plan.success and spec.problem.propagation == "linear"
    n = 4000
    # stiff: Euler-Maruyama's bias of the mean was 5 SE at dt 5e-4; stochastic Heun's is 0.01 SE
    mc = monte_carlo(spec.problem.system, plan, samples=n, dt=5e-4, seed=1)
    var_pred, var_mc = plan.cov[-1][0, 0], mc.cov[-1][0, 0]
    se = var_pred * np.sqrt(2.0 / (n - 1))  # standard error of a sample variance
    assert abs(var_mc - var_pred) < 4 * se
    assert abs(mc.mean[-1][0] - 0.5) < 4 * np.sqrt(var_pred / n)


def test_sooc_plan_and_sweep_run_the_plugin(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "plan", str(TASK), "--N", "40", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)["reach"]
    assert out["success"] and out["final_angle_std_pred_rad"] > 0 and "grid_error" in out
    sweep = tmp_path / "s.yaml"
    sweep.write_text(f"task: {TASK}\ngrid:\n  N: [30]\n  q_var: [10.0, 1000.0]\nmontecarlo: {{samples: 50}}\n")
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "sweep", str(sweep), "--out", str(tmp_path / "o"),
                        "--quiet", "--workers", "1"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    assert res["points"] == 2 and res["failed"] == 0


def test_a_plugins_urdf_is_described_and_checked(tmp_path):
    """The plug-in's urdf hook through `sooc urdf --model antagonist`: its one joint is its
    JointState position q, and urdfdom's check_urdf parses it."""
    from procutil import sooc_exe, tool

    from sooc_ros.models.urdf import movable_joints

    r = subprocess.run([sooc_exe(), "urdf", "--model", "antagonist", "--out", str(tmp_path / "a.urdf")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert movable_joints((tmp_path / "a.urdf").read_text()) == ["q"]
    out = subprocess.run([tool("check_urdf"), str(tmp_path / "a.urdf")], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "root Link: base has 1 child(ren)" in out.stdout, out.stdout + out.stderr
