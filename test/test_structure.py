"""The package's structure: no import cycle among its modules (imports inside functions counted),
and every engine module imports on its own in a fresh interpreter."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "sooc_ros"


def _modules() -> dict:
    out = {}
    for path in PKG.rglob("*.py"):
        parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _imports(name: str, path: Path, modules: dict) -> set:
    """The sooc_ros modules ``name`` imports anywhere in its file (a name imported from a package
    that is itself a module counts as that module)."""
    is_pkg = path.name == "__init__.py"
    deps = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        targets = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[:len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in modules else mod for a in node.names]
        for t in targets:
            while t not in modules and "." in t:
                t = t.rsplit(".", 1)[0]
            if t in modules and t != name and t.startswith("sooc_ros"):
                deps.add(t)
    return deps


def _cycles(graph: dict) -> list:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle():
    modules = _modules()
    graph = {name: _imports(name, path, modules) for name, path in modules.items()}
    assert graph["sooc_ros.core.transcription"] >= {"sooc_ros.core.kernels", "sooc_ros.core.nlp"}  # the walk sees
    cycles = _cycles(graph)
    detail = [{m: sorted(graph[m] & set(c)) for m in c} for c in cycles]
    assert not cycles, f"import cycles: {detail}"


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_engine_modules_import_alone():
    """`python -c "import sooc_ros.core.<m>"` for every module of core/, each in a fresh process."""
    names = sorted(n for n in _modules() if n.startswith("sooc_ros.core.") and n.count(".") == 2)
    assert "sooc_ros.core.riccati_dense" in names
    procs = {n: subprocess.Popen([sys.executable, "-c", f"import {n}"], stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True) for n in names}
    failed = {}
    for n, p in procs.items():
        out, _ = p.communicate(timeout=120)
        if p.returncode != 0:
            failed[n] = out.strip().splitlines()[-1:]
    assert not failed, failed


@pytest.mark.parametrize("forbidden", ["rclpy", "sooc_ros.nodes", "sooc_ros.models"])
def test_engine_imports_no_ros_and_no_model(forbidden):
    modules = _modules()
    for name, path in modules.items():
        if not name.startswith("sooc_ros.core"):
            continue
        text = path.read_text()
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.Import):
                bad = [a.name for a in node.names if a.name.startswith(forbidden)]
            elif isinstance(node, ast.ImportFrom):
                mod = node.module or ""
                bad = [mod] if mod.startswith(forbidden) or (node.level >= 2 and mod.startswith(forbidden.split(".")[-1])) else []
            else:
                continue
            assert not bad, f"{name} imports {bad}"


def test_one_exception_family():
    """The engine's errors are SoocErrors of a kind, and still the built-in types callers catch."""
    from sooc_ros.core import (CompileError, InvalidProblem, Problem, SolveError, SoocError,
                               StochasticSystem)
    from sooc_ros.core import codegen

    assert issubclass(CompileError, RuntimeError) and issubclass(SolveError, RuntimeError)
    assert issubclass(InvalidProblem, ValueError)
    sysm = StochasticSystem(n=1, m=1, k=1, drift=lambda x, u, t: u, dispersion=lambda x, u, t: 0.1)
    with pytest.raises(InvalidProblem, match="N") as bad:
        Problem(sysm, T=1.0, N=0, m0=[0.0], P0=[[0.0]], running_cost=lambda m, P, u, t: u[0] ** 2)
    assert isinstance(bad.value, SoocError) and bad.value.kind == "invalid"
    import os

    old = os.environ.get("CC")
    os.environ["CC"] = "/nonexistent/cc"
    try:
        with pytest.raises(CompileError) as exc:
            codegen.compile_c(Path(codegen.__file__).with_name("stagemap.c"), ("-O0", "-fPIC", "-shared"),
                              tag="sooc_errors_probe_" + str(os.getpid()))
    finally:
        if old is None:
            os.environ.pop("CC")
        else:
            os.environ["CC"] = old
    assert exc.value.kind == "compile"


def test_the_services_draw_no_figures():
    """The ROS-free services (planning, simulation, replanning, sweep) import nothing of analysis/
    (figures, reports): the studies that draw figures are in studies/ (issue 41 item 7)."""
    modules = _modules()
    for name in ("sooc_ros.planning", "sooc_ros.simulation", "sooc_ros.replanning", "sooc_ros.sweep"):
        got = _imports(name, modules[name], modules)
        assert not [m for m in got if m.startswith("sooc_ros.analysis") or m.startswith("sooc_ros.studies")], (name, got)
