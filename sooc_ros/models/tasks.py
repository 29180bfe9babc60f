"""Task files (config/*.yaml) -> a Problem, its solver options and the model objects around it."""
from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from ..core import Problem, Solver
from ..core.methods import ipopt_option_error
from .arm6 import load_arm  # noqa: F401 (re-exported)
from .base import BUILTIN, TASK_FILE_KEYS, ModelError, call_hook, get_model
from .files import config_dir, load_yaml, resolve_config  # noqa: F401 (re-exported)

MODELS = tuple(BUILTIN)
# what a task file's solver: may set (Solver's options; the problem and kernels come from elsewhere)
SOLVER_KEYS = frozenset(inspect.signature(Solver.__init__).parameters) - {"self", "problem", "kernels"}


@dataclass
class TaskSpec:
    """A loaded task: model name, the problem(s) to solve and solver options."""

    model: str
    problems: dict  # label -> Problem (one per alternative, the cheaper is chosen)
    solver: dict = field(default_factory=dict)
    montecarlo: dict = field(default_factory=dict)
    task: Any = None
    source: Optional[Path] = None
    model_def: Any = None  # models.base.Model
    context: Any = None  # what the model's load() returned (the arm: its Arm6)

    def report(self, plan) -> dict:
        """The model's derived values of a plan (models.base.Model.report), {} if it has none."""
        m = self.model_def
        if m is None or not m.report:
            return {}
        values = call_hook(m.name, "report", m.report, self.task, plan, self.context)
        if not isinstance(values, dict):
            raise ModelError(f"model {m.name!r}: its report returned a {type(values).__name__}, expected a dict")
        return dict(values)

    @property
    def problem(self) -> Problem:
        return next(iter(self.problems.values()))


def task_settings(model, cfg: dict) -> list:
    """The node settings (sooc_ros.settings.Setting) a model's task file gives: task.<field> for
    each setting of its task dataclass (defaults: the file's; a task class none of whose fields
    is a setting has every field of a simple type), then each of its file keys (a string: the
    file's value). The planner and the simulator declare both."""
    from ..settings import Setting, settings

    task = model.make_task(dict(cfg.get("task", {}) or {}))
    marked = any("setting" in f.metadata for f in dataclasses.fields(type(task)))
    out = [s if marked else Setting(s.name, s.default, s.kind, f"task field {s.path[-1]!r} of model "
                                    f"{model.name!r} (its task dataclass; units as its task file says)",
                                    path=s.path)
           for s in settings(task, "task.")]
    out += [Setting(k, str(cfg.get(k) or ""), "string", f"model {model.name!r}: the task file's {k!r} "
                    "(a path, or a file in the package's config/; empty: the model's default)",
                    path=("files", k)) for k in model.file_keys]
    return out


def node_config(cls, values: dict, model=None):
    """A node configuration dataclass (fields model, task_file, task, files) from parameter values
    by setting name: task.<field> into ``task``, the model's file keys into ``files``
    (task_settings' names), every setting of cls by its name."""
    from ..settings import from_values

    model = model or get_model(values["model"])
    cfg = from_values(cls, values, base={"model": values.get("model", model.name),
                                         "task_file": values.get("task_file", "")})
    cfg.task = {k[5:]: (list(v) if not isinstance(v, (str, bool, int, float)) else v)
                for k, v in values.items() if k.startswith("task.")}
    cfg.files = {k: str(values[k]) for k in model.file_keys if values.get(k)}
    return cfg


def load_task(path: str | Path, overrides: Optional[dict] = None) -> TaskSpec:
    """Read a task YAML (see config/arm_reaching.yaml) with optional task-field overrides. The
    file's ``model`` is a built-in name, an installed model's name or 'package.module:attribute'
    (models.base.get_model)."""
    path = resolve_config(path)
    cfg = load_yaml(path)
    try:
        model = get_model(cfg.get("model"))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return task_spec(model, cfg, path, overrides)


def model_task_file(model, task_file: str = "") -> tuple[dict, Optional[Path]]:
    """(the task file's mapping, its path) for the nodes: task_file if given, else the model's
    own (Model.task_file), else none ({} and None: the task dataclass's defaults). ValueError if
    the file names another model."""
    name = task_file or model.task_file
    if not name:
        return {"model": model.name}, None
    path = resolve_config(name)
    cfg = load_yaml(path)
    if cfg.get("model") not in (None, model.name) and get_model(cfg.get("model")) is not model:
        raise ValueError(f"task_file {str(path)!r} is for model {cfg.get('model')!r}, not {model.name!r}")
    return cfg, path


MONTECARLO_KEYS = {"samples": int, "dt": float, "hit_radius": float, "seed": int}


def montecarlo_settings(mc: dict, where: str = "") -> dict:
    """A task file's montecarlo: mapping checked: known keys only (samples, dt, hit_radius,
    seed), samples and seed whole numbers >= 0, dt and hit_radius finite and > 0."""
    import math

    unknown = sorted(str(k) for k in mc if k not in MONTECARLO_KEYS)
    if unknown:
        raise ValueError(f"{where}montecarlo: unknown key(s) {unknown}; known: {sorted(MONTECARLO_KEYS)}")
    out = {}
    for key, value in mc.items():
        kind = MONTECARLO_KEYS[key]
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if kind is int:
            ok = ok and float(value).is_integer() and 0 <= value <= 10 ** 9
        else:
            ok = ok and value > 0
        if not ok:
            raise ValueError(f"{where}montecarlo.{key} must be {'a whole number >= 0' if kind is int else 'finite and > 0'}, "
                             f"got {str(value)[:100]!r}")
        out[key] = kind(value)
    return out


def task_spec(model, cfg: dict, path: Optional[Path], overrides: Optional[dict] = None,
              propagation: Optional[str] = None) -> TaskSpec:
    """The TaskSpec of a model and a task file's mapping (path None: no file; model files are
    then looked for in the working directory and config/), with task-field overrides."""
    where = f"{path}: " if path is not None else ""
    known = TASK_FILE_KEYS + tuple(model.file_keys)
    unknown = sorted(str(k) for k in cfg if k not in known)
    if unknown:
        raise ValueError(f"{where}unknown top-level key(s) {unknown}; known for model "
                         f"{model.name!r}: {list(known)}")
    for key in ("task", "solver", "montecarlo"):
        if not isinstance(cfg.get(key) or {}, dict):
            raise ValueError(f"{where}{key!r} must be a mapping, got {type(cfg[key]).__name__}")
    task_cfg = dict(cfg.get("task", {}) or {})
    task_cfg.update(overrides or {})
    propagation = propagation or cfg.get("propagation")
    solver = dict(cfg.get("solver", {}) or {})
    bad = sorted(str(k) for k in solver if k not in SOLVER_KEYS)
    if bad:
        raise ValueError(f"{where}solver: unknown option(s) {bad}; known: {sorted(SOLVER_KEYS)}")
    for key in ("ipopt", "warm_ipopt"):
        if not isinstance(solver.get(key) or {}, dict):
            raise ValueError(f"{where}solver.{key} must be a mapping of Ipopt options")
        why = ipopt_option_error(solver.get(key) or {}, f"solver.{key}")
        if why:
            raise ValueError(f"{where}{why}")
    mc = montecarlo_settings(cfg.get("montecarlo", {}) or {}, where)
    task = model.make_task(task_cfg)
    context = call_hook(model.name, "load", model.load, cfg, path.parent if path is not None else None,
                        task) if model.load else None
    problems = call_hook(model.name, "problems factory", model.problems, task, propagation, context)
    if not isinstance(problems, dict):
        raise ModelError(f"{where}model {model.name!r}: its problems factory returned a "
                         f"{type(problems).__name__}, expected a dict {{label: Problem}}")
    if not problems:
        raise ModelError(f"{where}model {model.name!r}: its problems factory returned no problems")
    bad = {k: type(v).__name__ for k, v in problems.items() if not isinstance(v, Problem)}
    if bad:
        raise ModelError(f"{where}model {model.name!r}: its problems factory returned "
                         f"{', '.join(f'{k!r}: a {t}' for k, t in bad.items())}, expected Problems")
    return TaskSpec(model.name, problems, solver, mc, task=task, source=path, model_def=model,
                    context=context)
