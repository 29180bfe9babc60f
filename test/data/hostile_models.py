"""Plug-in models whose own code misbehaves (issue 32): each is stiffness1d's problem behind a
task with a ``q_var`` weight, and a fault at one value of it. Tests reach them as
``hostile_models:<NAME>`` with test/data on PYTHONPATH."""
from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path

from sooc_ros.models import stiffness1d
from sooc_ros.models.base import Model

BAD = 666.0  # the q_var at which each fault shows


@dataclass
class Task:
    q_var: float = 4.0
    T: float = 1.0
    N: int = 20
    sleep_s: float = 0.0  # how long SLOW's factory takes
    kill_once_file: str = ""  # KILLER: kill the process at q_var = BAD only if this file is new


def _problem(task: Task):
    return stiffness1d.problem(stiffness1d.StiffnessTask(q=task.q_var, T=task.T, N=task.N))


def _raises(task, propagation, context):
    if task.q_var == BAD:
        raise RuntimeError("the plug-in's own bug")
    return {"x": _problem(task)}


def _returns_str(task, propagation, context):
    return "not problems" if task.q_var == BAD else {"x": _problem(task)}


def _returns_list(task, propagation, context):
    return [_problem(task)] if task.q_var == BAD else {"x": _problem(task)}


def _slow(task, propagation, context):
    time.sleep(task.sleep_s)
    return {"x": _problem(task)}


def _late_raises(task, propagation, context):
    """At q_var = BAD: 1.5 s (past the planner's 1 s CONFIGURE_WAIT, so the set is accepted
    first), then an exception (issue 42 item 4)."""
    if task.q_var == BAD:
        time.sleep(1.5)
        raise RuntimeError("the plug-in's late bug")
    return {"x": _problem(task)}


def _killer(task, propagation, context):
    """SIGKILL of its own process at q_var = BAD: every time, or (kill_once_file) the first time."""
    if task.q_var == BAD:
        marker = Path(task.kill_once_file) if task.kill_once_file else None
        if marker is None or not marker.exists():
            if marker is not None:
                marker.write_text(str(os.getpid()))
            os.kill(os.getpid(), signal.SIGKILL)
    return {"x": _problem(task)}


def _outputs(task, plan, context):
    """A series per node, as the hook's contract says, except at q_var = BAD: a scalar (issue 42
    item 1: it killed the planner's solver thread), and at q_var = BAD + 1 a NaN."""
    import numpy as np

    if task.q_var == BAD:
        return {"s": 5.0}
    series = np.ones((plan.mean.shape[0], 1, 1))
    return {"s": series * (np.nan if task.q_var == BAD + 1 else 1.0)}


def _model(name, factory, **kw):
    return Model(name=name, task=Task, problems=factory, positions=(0,), **kw)


RAISES = _model("raises", _raises)
RETURNS_STR = _model("returns_str", _returns_str)
RETURNS_LIST = _model("returns_list", _returns_list)
SLOW = _model("slow", _slow)
LATE_RAISES = _model("late_raises", _late_raises)
KILLER = _model("killer", _killer)
BAD_OUTPUTS = _model("bad_outputs", lambda task, propagation, context: {"x": _problem(task)},
                     outputs=_outputs, output_names=("s",))
