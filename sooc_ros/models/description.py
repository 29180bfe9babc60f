"""A model's robot description: its ``urdf`` hook for its task file, checked (models.urdf), for
`sooc urdf` and robot_state_publisher (the launch file's robot:=true): its movable joints are
JointState position names, so the predicted mean's joint states (plan_player_node) move it."""
from __future__ import annotations

from typing import Optional

from .base import Model, ModelError, call_hook
from .io import StateIO
from .tasks import model_task_file, task_spec
from .urdf import movable_joints

__all__ = ["describe"]


def describe(model: Model, task_file: str = "", files: Optional[dict] = None, task: Optional[dict] = None) -> str:
    """The model's URDF for its task file (default the model's own), file keys and task fields.
    ValueError if the model has none; ModelError if its hook fails, returns no URDF, or one
    whose movable joints are not distinct JointState position names of the model (a state
    carried as a position but not a joint, such as the chain's velocities, is left out)."""
    if model.urdf is None:
        raise ValueError(f"model {model.name!r} has no robot description (no urdf hook)")
    cfg, path = model_task_file(model, task_file)
    spec = task_spec(model, {**cfg, **(files or {})}, path, task or {})
    text = call_hook(model.name, "urdf", model.urdf, spec.task, spec.context)
    if not isinstance(text, str):
        raise ModelError(f"model {model.name!r}: its urdf returned {type(text).__name__}, not a URDF string")
    try:
        joints = movable_joints(text)
    except ValueError as exc:
        raise ModelError(f"model {model.name!r}: its urdf: {exc}") from None
    want = list(StateIO.of(model, spec.problem.system).position_names)
    if not joints or not set(joints) <= set(want) or len(set(joints)) != len(joints):
        raise ModelError(f"model {model.name!r}: its urdf's movable joints {joints} must be distinct "
                         f"and among its JointState positions {want}")
    return text
