"""The ROS-free topic contract (sooc_ros/contract.py): one place for names, QoS and the stamp
format, used by the nodes and readers; the recorder does not load the solver."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, strategies as st

from sooc_ros import contract as T

PKG = Path(T.__file__).resolve().parent


def test_recorder_and_contract_do_not_import_the_solver():
    code = ("import sys, sooc_ros.contract, sooc_ros.nodes.recorder, sooc_ros.analysis.bagdata; "
            "print(sorted(m for m in ('casadi', 'sooc_ros.core', 'sooc_ros.planning') if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
    r = subprocess.run([sys.executable, "-c", "import sys, sooc_ros.contract; print(len(sys.modules))"],
                       capture_output=True, text=True, timeout=60)
    assert int(r.stdout) < 120  # the standard library only


@given(st.integers(0, 2 ** 31 - 1), st.integers(0, 999_999_999))
def test_stamp_round_trip(sec, nsec):
    assert T.parse_stamp(T.stamp_str((sec, nsec))) == (sec, nsec)
    assert T.parse_stamp_label(T.stamp_label((sec, nsec))) == (sec, nsec)


@pytest.mark.parametrize("bad", ["12.5", "12", "x.000000001", "12.0000000001", ""])
def test_bad_stamps_name_the_field(bad):
    with pytest.raises(ValueError, match="request_stamp"):
        T.parse_stamp(bad, "request_stamp")
    assert T.parse_stamp_label("time") is None


def test_qos_profiles_follow_the_contract():
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from sooc_ros.nodes.qos import topic_qos

    for name, (_, q) in T.TOPICS.items():
        prof = topic_qos(name)
        assert prof.depth == q.depth
        assert (prof.reliability == ReliabilityPolicy.RELIABLE) == q.reliable
        assert (prof.durability == DurabilityPolicy.TRANSIENT_LOCAL) == q.transient_local
    assert T.TOPICS[T.PLAN_STATUS][1] == T.QoS(True, True, 10)


def test_topic_names_are_spelled_only_in_the_contract():
    names = [T.MUSCLE_COMMANDS, T.PREDICTED_MEAN, T.PREDICTED_COVARIANCE, T.PREDICTED_STIFFNESS,
             T.PREDICTED_HAND_STIFFNESS, T.PLAN_MARKERS, T.PLAN_STATUS, T.SIM_JOINT_STATES, T.SIM_HAND,
             T.SIM_TRIAL, T.SIM_SUMMARY, T.SIM_MARKERS, T.RECORDER_STATUS]
    offenders = []
    for path in PKG.rglob("*.py"):
        if path.name == "contract.py":
            continue
        text = path.read_text()
        for name in names:
            if re.search(r'["\']' + re.escape(name) + r'["\']', text):
                offenders.append(f"{path.relative_to(PKG)}: {name}")
    assert not offenders, offenders


def test_error_codes_are_one_table_in_the_contract_and_the_message():
    """contract.ERROR_CODES, the constants of PlanStatus.msg (parsed from the file) and those of
    the generated Python class are the same integers; every error-code name the package uses is
    in the table (a misspelt one would raise where the status is published)."""
    msg = Path(__file__).resolve().parents[1] / "interfaces" / "sooc_interfaces" / "msg" / "PlanStatus.msg"
    declared = {m.group(1): int(m.group(2))
                for m in re.finditer(r"^uint16 ([A-Z_]+) = (\d+)", msg.read_text(), re.M)}
    assert declared == T.ERROR_CODES
    assert len(set(T.ERROR_CODES.values())) == len(T.ERROR_CODES) and T.ERROR_CODES["NONE"] == 0
    from sooc_interfaces.msg import PlanStatus

    assert {k: getattr(PlanStatus, k) for k in T.ERROR_CODES} == T.ERROR_CODES
    used = set()
    for path in PKG.rglob("*.py"):
        text = path.read_text()
        used |= set(re.findall(r'"error_code": "([A-Z_]+)"', text))
        used |= set(re.findall(r'PlanOutcome\([^()]*?"(?:OK|WARN|ERROR)", "([A-Z_]+)"', text))
        used |= set(re.findall(r'(?:refused_as|RequestError)\("([A-Z_]+)"', text))
        used |= set(re.findall(r'error="([A-Z_]+)"', text))
    assert {"INVALID_STATE", "INVALID_COVARIANCE", "INVALID_TARGET", "PREEMPTED", "SUPERSEDED",
            "SOLVER_FAILED", "REPLAN_DEADLINE"} <= used, used
    assert used <= set(T.ERROR_CODES), used - set(T.ERROR_CODES)
    with pytest.raises(KeyError, match="'SOLVER_FAILURE' is not an error code"):
        T.error_code("SOLVER_FAILURE")
