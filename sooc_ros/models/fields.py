"""Task dataclasses from YAML mappings: unknown keys refused, numbers coerced, errors named."""
from __future__ import annotations

import dataclasses

import numpy as np

from ..text import bounded


def from_mapping(cls, d: dict, what: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"{what}: unknown field(s) {sorted(unknown)}; known: {sorted(fields)}")
    out = {}
    for name, value in d.items():
        default, kind = fields[name].default, fields[name].type
        try:
            if isinstance(default, bool):
                if not isinstance(value, bool):  # bool("false") is True: only true / false
                    raise ValueError
            elif isinstance(default, int):
                if isinstance(value, bool) or float(value) != int(float(value)):
                    raise ValueError
                value = int(float(value))
            elif isinstance(default, float):
                if isinstance(value, (bool, dict)):  # true is not 1.0
                    raise ValueError
                if isinstance(value, (list, tuple)):
                    if kind in (float, "float"):  # a number field (a field typed object may take a list)
                        raise ValueError
                else:
                    value = float(value)
            elif isinstance(default, tuple) and value is not None:
                value = tuple(float(v) for v in np.asarray(value, float).reshape(-1))
        except (TypeError, ValueError, OverflowError):
            raise ValueError(f"{what}: field {name!r} must be like {default!r}, got "
                             f"{bounded(repr(value), 200)}") from None
        if isinstance(value, float) and not np.isfinite(value) and name not in ("u_max", "u_min"):
            raise ValueError(f"{what}: field {name!r} must be finite, got {value}")
        out[name] = value
    return cls(**out)
