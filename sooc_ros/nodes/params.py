"""ROS parameters from the settings tables: descriptors with ranges, declaration, and the checks a
parameter set runs."""
from __future__ import annotations

from typing import Optional

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType


def descriptor(description: str, kind: int, lo=None, hi=None, read_only: bool = False,
               step=None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, type=kind, read_only=read_only)
    if lo is not None and kind == ParameterType.PARAMETER_DOUBLE:
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                     step=float(step or 0.0))]
    if lo is not None and kind == ParameterType.PARAMETER_INTEGER:
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=int(step or 1))]
    return d


_PT = {"bool": ParameterType.PARAMETER_BOOL, "integer": ParameterType.PARAMETER_INTEGER,
       "double": ParameterType.PARAMETER_DOUBLE, "string": ParameterType.PARAMETER_STRING,
       "double_array": ParameterType.PARAMETER_DOUBLE_ARRAY}


def parameter_table(specs) -> dict:
    """{name: (default, type, description, lo, hi)} of sooc_ros.settings.Setting entries (the
    table declare_parameters and check_parameter take)."""
    return {s.name: (s.default, _PT[s.kind], s.description, s.lo, s.hi) for s in specs}


def choices_of(specs) -> dict:
    """{name: allowed values} of the settings that have choices."""
    return {s.name: s.choices for s in specs if s.choices}


MAX_ARRAY = 10_000  # entries of a double-array parameter (a 100 x 100 covariance)


def check_parameter(table: dict, name: str, value, choices: Optional[dict] = None) -> Optional[str]:
    """None if value suits table[name] = (default, type, description, lo, hi), else the reason."""
    if name not in table:
        return None
    default, kind, _, lo, hi = table[name]
    if choices and name in choices and value not in choices[name]:
        from ..text import bounded

        return f"{name} must be one of {list(choices[name])}, got {bounded(repr(value), 200)}"
    values = list(value) if kind == ParameterType.PARAMETER_DOUBLE_ARRAY else [value]
    if kind == ParameterType.PARAMETER_DOUBLE_ARRAY:
        # a one-entry default is the "one number v (v I) or an n x n row-major matrix" form of a
        # covariance (task.P0, replan_measurement_covariance, measurement_covariance): its
        # consumer checks the size against the model's n; a longer default is a fixed-size vector
        if len(default) > 1 and len(values) != len(default):
            return f"{name} must have {len(default)} entries, got {len(values)}"
        if len(values) > MAX_ARRAY:
            return f"{name} must have at most {MAX_ARRAY} entries, got {len(values)}"
    if lo is not None:
        for v in values:
            if v != v or not (lo <= v <= hi):
                return f"{name} must lie in [{lo}, {hi}], got {v}"
    return None


def _as_double(p, kind: int):
    """p with integer values made floats when the parameter is a double (array): `task.T: 1` in a
    params file or `ros2 param set ... task.T 1` means 1.0 (rclpy would refuse the type)."""
    from rclpy.parameter import Parameter

    if kind == ParameterType.PARAMETER_DOUBLE and p.type_ == Parameter.Type.INTEGER:
        return Parameter(p.name, Parameter.Type.DOUBLE, float(p.value))
    if kind == ParameterType.PARAMETER_DOUBLE_ARRAY and p.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(p.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in p.value])
    return p


def declare_parameters(node, table: dict, choices: Optional[dict] = None, read_only=()) -> None:
    """Declare every parameter of the table with its descriptor; refuse bad values from a params
    file. Integers given for double parameters are taken as doubles, at start and when set."""
    overrides = getattr(node, "_parameter_overrides", {})  # rclpy keeps the params-file values here
    for name, (_, kind, _, _, _) in table.items():
        if name in overrides:
            overrides[name] = _as_double(overrides[name], kind)
    # one pre-set callback per node over every table declared (rclpy concatenates what several
    # callbacks return, so a second one would hand each parameter on twice)
    known = getattr(node, "_sooc_parameter_kinds", None)
    if known is None:
        known = node._sooc_parameter_kinds = {}
        node.add_pre_set_parameters_callback(
            lambda params: [_as_double(p, known[p.name]) if p.name in known else p for p in params])
    known.update({name: spec[1] for name, spec in table.items()})
    for name, (default, kind, desc, lo, hi) in table.items():
        node.declare_parameter(name, default, descriptor(desc, kind, lo, hi, read_only=name in read_only))
        reason = check_parameter(table, name, node.get_parameter(name).value, choices)
        if reason:
            raise ValueError(f"parameter {reason}")
