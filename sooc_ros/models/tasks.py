"""Task files (config/*.yaml) -> a Problem, its solver options and the model objects around it."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from ..core import Problem
from . import arm6, spider, stiffness1d

MODELS = ("arm6", "stiffness1d", "spider")


def config_dir() -> Path:
    """The package's config folder: the source tree's, else the installed share/sooc_ros/config."""
    here = Path(__file__).resolve().parents[2] / "config"
    if here.is_dir():
        return here
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory("sooc_ros")) / "config"
    except Exception:  # noqa: BLE001 - no ament index: fall back to the prefix layout
        import sys

        return Path(sys.prefix) / "share" / "sooc_ros" / "config"


def resolve_config(name: str | Path, relative_to: Optional[Path] = None) -> Path:
    p = Path(name)
    for cand in ([relative_to / p] if relative_to else []) + [p, config_dir() / p]:
        if cand.is_file():
            return cand
    raise ValueError(f"config file {str(name)!r} not found (looked beside the task file, "
                     f"in the working directory and in {config_dir()})")


def load_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(Path(path).read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"{path}: invalid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    return data


@dataclass
class TaskSpec:
    """A loaded task: model name, the problem(s) to solve and solver options."""

    model: str
    problems: dict  # label -> Problem (spider has one per target side)
    solver: dict = field(default_factory=dict)
    montecarlo: dict = field(default_factory=dict)
    arm: Optional[arm6.Arm6] = None
    task: Any = None
    source: Optional[Path] = None

    @property
    def problem(self) -> Problem:
        return next(iter(self.problems.values()))


def load_arm(model_parameters: str | Path = "arm6.yaml", relative_to: Optional[Path] = None,
             sigma=None, noise_level=None) -> arm6.Arm6:
    cfg = load_yaml(resolve_config(model_parameters, relative_to))
    return arm6.Arm6(arm6.Arm6Params.from_dict(cfg, sigma=sigma, noise_level=noise_level))


def load_task(path: str | Path, overrides: Optional[dict] = None) -> TaskSpec:
    """Read a task YAML (see config/arm_reaching.yaml) with optional task-field overrides."""
    path = resolve_config(path)
    cfg = load_yaml(path)
    model = cfg.get("model")
    if model not in MODELS:
        raise ValueError(f"{path}: model must be one of {MODELS}, got {model!r}")
    task_cfg = dict(cfg.get("task", {}))
    task_cfg.update(overrides or {})
    propagation = cfg.get("propagation")
    solver = dict(cfg.get("solver", {}))
    mc = dict(cfg.get("montecarlo", {}))
    if model == "arm6":
        task = arm6.ReachingTask.from_dict(task_cfg)
        arm = load_arm(cfg.get("model_parameters", "arm6.yaml"), path.parent, task.sigma,
                       task.noise_level)
        pb = arm6.reaching_problem(arm, task, propagation or "taylor1")
        return TaskSpec(model, {"reach": pb}, solver, mc, arm=arm, task=task, source=path)
    if model == "stiffness1d":
        task = stiffness1d.StiffnessTask.from_dict(task_cfg)
        pb = stiffness1d.problem(task, propagation or "taylor1")
        return TaskSpec(model, {task.cost: pb}, solver, mc, task=task, source=path)
    task = spider.SpiderTask.from_dict(task_cfg)
    pbs = {side: spider.problem(task, side, propagation or "gaussian") for side in spider.TARGETS}
    return TaskSpec(model, pbs, solver, mc, task=task, source=path)
