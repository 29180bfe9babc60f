"""One source for every planner setting: the node's declared parameters, config/planner.yaml
and the README's parameter table agree on the names and the defaults (issue 14, item 4)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import yaml

from sooc_ros.nodes.planner import PARAMETERS

REPO = Path(__file__).resolve().parents[1]


def _yaml_defaults() -> dict:
    params = yaml.safe_load((REPO / "config" / "planner.yaml").read_text())["/**/sooc_planner"]["ros__parameters"]
    flat = {}

    def walk(prefix, d):
        for k, v in d.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                flat[prefix + k] = v
    walk("", params)
    return flat


def _readme_defaults() -> dict:
    text = (REPO / "README.md").read_text()
    table = text.split("### Parameters (`config/planner.yaml`)")[1].split("\n\n")[1]
    out = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        names = re.findall(r"`([^`]+)`", cells[0])
        values = re.split(r",\s*(?![^\[]*\])", cells[1]) if len(names) > 1 else [cells[1]]
        out.update(zip(names, (v.strip("` ") for v in values)))
    return out


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)):
        if isinstance(b, str):
            if b.startswith("zeros("):
                return len(a) == int(b[6:-1]) and not any(a)
            b = yaml.safe_load(b)
        return np.allclose(np.asarray(a, float), np.asarray(b, float))
    if isinstance(b, str) and b:  # (an empty string is itself: YAML would read None)
        b = yaml.safe_load(b.replace("1e4", "1.0e+4").replace("1e-8", "1.0e-8"))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b or a == b
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return float(a) == float(b)
    return str(a) == str(b)


def test_node_parameters_yaml_and_readme_agree():
    yml, readme = _yaml_defaults(), _readme_defaults()
    declared = {name: spec[0] for name, spec in PARAMETERS.items()}
    assert sorted(yml) == sorted(declared), set(yml) ^ set(declared)
    missing = sorted(set(declared) - set(readme))
    assert not missing, f"README parameter table lacks {missing}"
    bad = [(n, declared[n], yml[n], readme[n]) for n in declared
           if not (_same(declared[n], yml[n]) and _same(declared[n], readme[n]))]
    assert not bad, bad
