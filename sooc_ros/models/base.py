"""The model interface: what `sooc plan`, `sooc sweep`, `sooc reproduce` and the services need to
know of a plant, and where models come from (built-in, ``package.module:attribute``, or an
installed package's entry point in the group ``sooc_ros.models``).

A model is a :class:`Model`: a task dataclass (its fields are what a task file's ``task:`` may
set, read by ``task.from_dict``), and a factory from a task to the problems to solve (one, or
several alternatives such as the spider's two targets, of which the cheaper is chosen). Optional:
``load`` reads model files named by the task file (the arm's ``model_parameters``), ``report``
derives the numbers a report shows (the arm's hand position, end-point std, co-contraction),
``positions`` / ``velocities`` say which state entries a ROS JointState's position and velocity
fill (models.io.StateIO), ``task_file`` is the task file the nodes read by default. Everything
the optimiser and the simulator need is in the problems' StochasticSystem.

Hooks the planning service and the nodes use where a model has them (a model without one lacks
that output; nothing asks for a model by name): ``check`` refuses requests beyond their sizes
(the arm: a hand target outside its reach), ``outputs`` adds series to a plan (the arm's joint
and hand stiffness, published as ``predicted_<name>``), ``scene`` draws a plan and
``batch_scene`` a simulated batch (the arm's links and hand paths; else the first two positions),
``frame`` names the frame its markers and mean are drawn in. ``endpoint`` maps states to the
point whose spread and hit rate are reported (the arm: the hand, in ``endpoint_unit`` m; else the
positions), ``endpoint_covariance`` predicts that point's covariance from a state's mean and
covariance, and ``controls_report`` gives values of one movement's controls along its states
(the arm: co-contraction and hand stiffness), reported for plans, batches and re-planned trials
(models.endpoints). ``urdf`` describes the plant as a robot (models.urdf: the arm's links, the
chain's masses) for robot_state_publisher and RViz.
"""
from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

ENTRY_POINT_GROUP = "sooc_ros.models"
TASK_FILE_KEYS = ("model", "task", "propagation", "solver", "montecarlo")  # every model's


class ModelError(ValueError):
    """A model's own code (its task class, ``load``, ``problems`` or ``report``) raised or returned
    something unusable; the message names the model and the hook. A ValueError, so every caller
    that refuses bad input (a parameter set, a task file, a request) refuses this too."""


def call_hook(model_name: str, hook: str, fn, *args):
    """fn(*args) for a model's hook, any exception from user code turned into a ModelError
    naming the model, the hook and the exception (a ValueError names its field: it goes on as it is)."""
    try:
        return fn(*args)
    except ValueError:
        raise
    except Exception as exc:  # noqa: BLE001 - a plug-in's fault must not escape as a crash
        text = str(exc).splitlines()[0][:300] if str(exc) else ""
        raise ModelError(f"model {model_name!r}: its {hook} raised {type(exc).__name__}"
                         + (f": {text}" if text else "")) from None
DEFAULT = "arm6"  # the model the nodes and `sooc plan` serve when none is named
BUILTIN = {
    "arm6": "sooc_ros.models.arm6:MODEL",
    "chain": "sooc_ros.models.chain:MODEL",
    "spider": "sooc_ros.models.spider:MODEL",
    "stiffness1d": "sooc_ros.models.stiffness1d:MODEL",
    "urdf": "sooc_ros.models.robot:MODEL",
}


@dataclass(frozen=True)
class Model:
    """See the module docstring.

    problems(task, propagation, context) -> {label: Problem}; propagation None: the model's
    default. load(config, folder, task) -> context (default None): config is the task file's
    mapping, folder the task file's folder. report(task, plan, context) -> dict of derived values.
    """

    name: str
    task: type
    problems: Callable[..., dict]
    default_propagation: str = "taylor1"
    load: Optional[Callable[..., Any]] = None
    report: Optional[Callable[..., dict]] = None
    # the state entries a JointState's position / velocity fill: indices, or a callable of the
    # system's state dimension n (a model whose size comes from its task: the urdf model's joints)
    positions: Any = ()
    velocities: Any = ()
    description: str = ""
    # the task file the nodes read when none is named: a path, or a file in sooc_ros's config/
    task_file: str = ""
    # top-level keys of a task file that this model's load() reads (beyond TASK_FILE_KEYS); the
    # planner and simulator nodes declare each as a string parameter
    file_keys: tuple = ()
    # check(task, context, field, value): a request's initial_state (m0), initial_covariance (P0)
    # or target, refused with a ValueError naming the field and the bound
    check: Optional[Callable[..., None]] = None
    # outputs(task, plan, context) -> {name: (N+1, a, b) series}; output_names lists the names
    outputs: Optional[Callable[..., dict]] = None
    output_names: tuple = ()
    # scene(task, plan, context, target) -> scene.PlanScene; batch_scene(task, paths (S, K, n),
    # context) -> scene.BatchScene
    scene: Optional[Callable[..., Any]] = None
    batch_scene: Optional[Callable[..., Any]] = None
    frame: str = ""  # the frame of its markers and predicted_mean ("": the model's name)
    # endpoint(task, context, X (..., n)) -> (..., d); endpoint_covariance(task, context, m (n,),
    # P (n, n)) -> (d, d); endpoint_unit: appended to the report keys ("m": endpoint_std_mc_m)
    endpoint: Optional[Callable[..., Any]] = None
    endpoint_covariance: Optional[Callable[..., Any]] = None
    endpoint_unit: str = ""
    # controls_report(task, context, mean (N+1, n), u (N, m)) -> {name: number or list}
    controls_report: Optional[Callable[..., dict]] = None
    # what the model's reported values mean, by name (reports print them)
    definitions: dict = field(default_factory=dict)
    # urdf(task, context) -> a URDF (str) whose movable joints are JointState position names
    # (models.urdf: robot_state_publisher and RViz show the predicted mean moving)
    urdf: Optional[Callable[..., str]] = None

    def make_task(self, fields: dict):
        """The task from a mapping of its fields (ValueError naming an unknown or bad field)."""
        if hasattr(self.task, "from_dict"):
            return call_hook(self.name, "task.from_dict", self.task.from_dict, dict(fields))
        from .fields import from_mapping

        return call_hook(self.name, "task class", from_mapping, self.task, dict(fields), f"{self.name} task")


def state_split(model, n: int) -> tuple:
    """(positions, velocities) of a model (anything with ``name``, ``positions`` and
    ``velocities``) as index tuples for a system of n states: Model.positions / velocities are
    indices or callables of n (ModelError if a callable's answer is not state indices)."""
    out = []
    for hook in ("positions", "velocities"):
        v = getattr(model, hook)
        if callable(v):
            v = call_hook(model.name, hook, v, n)
        try:
            out.append(tuple(int(i) for i in v))
        except (TypeError, ValueError):
            raise ModelError(f"model {model.name!r}: its {hook} must be state indices, got {v!r}") from None
    return tuple(out)


def installed_models() -> dict:
    """{name: entry point} of the models installed packages register (group sooc_ros.models)."""
    from importlib.metadata import entry_points

    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def _import(ref: str, what: str):
    module, _, attr = ref.partition(":")
    if not module or not attr:
        raise ValueError(f"{what}: expected 'package.module:attribute', got {ref!r}")
    try:
        obj = importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"{what}: cannot import module {module!r} ({exc})") from None
    except Exception as exc:  # noqa: BLE001 - a module that fails while importing: say which
        raise ValueError(f"{what}: importing module {module!r} raised {type(exc).__name__}: "
                         f"{str(exc).splitlines()[0][:300] if str(exc) else ''}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise ValueError(f"{what}: module {module!r} has no attribute {attr!r}")
        obj = getattr(obj, part)
    return obj


def get_model(name: str) -> Model:
    """A built-in model by name, an installed one by its entry-point name, or any model by a
    ``package.module:attribute`` reference (ValueError naming what was looked for)."""
    if not isinstance(name, str) or not name:
        raise ValueError(f"model must be a name or 'package.module:attribute', got {name!r}")
    if name in BUILTIN:
        model = _import(BUILTIN[name], f"model {name!r}")
    elif ":" in name:
        model = _import(name, f"model {name!r}")
    else:
        eps = installed_models()
        if name not in eps:
            raise ValueError(f"unknown model {name!r}: built-in {sorted(BUILTIN)}, installed "
                             f"{sorted(eps)} (entry-point group {ENTRY_POINT_GROUP!r}), or "
                             "'package.module:attribute'")
        try:
            model = eps[name].load()
        except Exception as exc:  # noqa: BLE001 - a broken plug-in: say which
            raise ValueError(f"model {name!r} ({eps[name].value}) failed to load: {exc}") from None
    if not isinstance(model, Model):
        raise ValueError(f"model {name!r} is a {type(model).__name__}, not a sooc_ros.models.base.Model")
    return model
