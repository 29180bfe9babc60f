"""Compile once per model: every number a user sets is a run-time input of the compiled kernels.

References: test/data/solver_reference.json holds the costs and iteration counts of the solver
before the change (commit 945dde0, whose NLP was compiled, or interpreted, per N, T and weights),
for the arm at several (N, T, q_var, alpha, sigma), with Ipopt's default scaling (Ipopt) and with
the planner's options (the Riccati IPM).
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from sooc_ros.core import Solver
from sooc_ros.core import codegen
from sooc_ros.core.kernels import build_kernels
from sooc_ros.models import arm6
from sooc_ros.models.tasks import load_arm
from sooc_ros.planning import PlannerConfig, PlanningService, PlanRequest

REFERENCE = json.loads((Path(__file__).parent / "data" / "solver_reference.json").read_text())


def _problem(task_fields: dict) -> arm6.ReachingTask:
    task = arm6.ReachingTask(**task_fields)
    arm = load_arm("arm6.yaml", sigma=task.sigma)
    return arm6.reaching_problem(arm, task)


@pytest.mark.parametrize("case", REFERENCE, ids=lambda c: f"{c['task']}-{c['method']}")
def test_costs_equal_the_solver_before_the_change(case):
    """Ipopt's cases are Ipopt's (named: the default list now starts with the Riccati IPM under
    its scaling too); the default list reaches their optimum, Ipopt's iterations within one."""
    problem = _problem(case["task"])
    named = {"methods": ["ipopt"]} if case["method"] == "ipopt" else {}
    solver = Solver(problem, **case["solver"], **named)
    plan = solver.solve()
    assert plan.success and plan.meta["method"] == case["method"]
    assert plan.iterations == case["iterations"]
    assert abs(plan.cost - case["cost"]) <= 1e-8 * abs(case["cost"])
    for name, value in case["terms"].items():
        assert abs(plan.cost_terms[name] - value) <= 1e-8 * max(abs(case["cost"]), 1.0), name
    if named:  # both stop at the scaled problem's tolerance: the cost agrees to 1e-6 (as test_ipm)
        default = Solver(problem, **case["solver"], kernels=solver.kernels).solve()
        assert default.meta["method"] == "riccati_ipm" and default.success
        assert abs(default.iterations - case["iterations"]) <= 1
        assert abs(default.cost - case["cost"]) <= 1e-6 * abs(case["cost"])


def test_kernels_refuse_another_structure():
    arm = load_arm("arm6.yaml")
    kernels = build_kernels(arm6.reaching_problem(arm, arm6.ReachingTask(N=10)))
    torque = load_arm("arm6.yaml", noise_level="torque")
    with pytest.raises(ValueError, match="model expressions"):
        Solver(arm6.reaching_problem(torque, arm6.ReachingTask(N=10)), kernels=kernels)
    # the same structure with other numbers is served
    other = arm6.reaching_problem(load_arm("arm6.yaml", sigma=(0.2, 0.9)),
                                  arm6.ReachingTask(N=14, T=0.5, q_var=10.0, u_max=0.9))
    assert Solver(other, kernels=kernels).solve().success


@pytest.fixture()
def no_compiler(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError(f"a compiler was started: {args[0] if args else kwargs}")

    return lambda: monkeypatch.setattr(codegen.subprocess, "Popen", refuse)


def test_planner_applies_every_number_without_a_compile(no_compiler):
    """The planner service with compiled kernels: N (20..240), T, q_var, alpha, sigma and a bound
    change the next plan without a compiler process or a new file in the cache, and each plan is
    the interpreted solver's for the same numbers."""
    cfg = PlannerConfig(task={"N": 30})
    service = PlanningService(cfg)
    builds = []
    service.on_build = lambda reason, kernels: builds.append((reason, kernels))
    req = PlanRequest(names=arm6.JOINTS, position=service.spec.context.inverse_kinematics((0.0, 0.2)),
                      velocity=[0.0, 0.0], covariance=None, target=(0.0, 0.4, 0.0))
    first = service.plan(req)
    assert first.error == "NONE" and builds[-1][1]  # the first build makes the kernels
    codegen.Background.wait()  # a tiered first build's optimised kernels (a cold cache)
    cache = sorted(codegen.cache_dir().glob("*.so"))
    no_compiler()
    for change in ({"N": 20}, {"N": 240}, {"T": 0.5}, {"q_var": 3e3}, {"alpha": 0.5},
                   {"sigma": (0.3, 0.6)}, {"u_max": 0.8}):
        task = dataclasses.replace(arm6.ReachingTask(N=30), **change)
        service.configure(dataclasses.replace(cfg, task={"N": 30, **change}))
        out = service.plan(req)
        assert out.error == "NONE", (change, out.message)
        assert builds[-1][1] is False, change  # the compiled kernels served it
        ref = Solver(_problem(dataclasses.asdict(task)),
                     ipopt={"nlp_scaling_method": "none", "barrier_tol_factor": 100.0}).solve(
            m0=np.concatenate([req.position, [0.0, 0.0]]))
        assert abs(out.plan.cost - ref.cost) <= 1e-8 * abs(ref.cost), change
        assert out.plan.u.shape == (task.N, 6) and np.isclose(out.plan.t[-1], task.T)
    assert sorted(codegen.cache_dir().glob("*.so")) == cache


def test_methods_named_by_the_caller():
    """Callers choose the methods and their order; one the NLP cannot take is an error naming why
    (it used to be skipped in silence, e.g. the IPM under a scaling it does not follow)."""
    from sooc_ros.core import PathConstraint
    from sooc_ros.models import stiffness1d

    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=20))
    with pytest.raises(ValueError, match="not 'equilibration-based'"):
        Solver(pb, methods=["riccati_ipm", "ipopt"], ipopt={"nlp_scaling_method": "equilibration-based"})
    with pytest.raises(ValueError, match="unknown method 'sqp'"):
        Solver(pb, methods=["sqp"])
    unscaled = {"ipopt": {"nlp_scaling_method": "none"}}
    ipopt_only = Solver(pb, methods=["ipopt"], **unscaled)
    ipm_first = Solver(pb, methods=["riccati_ipm", "ipopt"], **unscaled)
    a, b = ipopt_only.solve(), ipm_first.solve()
    assert a.meta["method"] == "ipopt" and b.meta["method"] == "riccati_ipm"
    assert abs(a.cost - b.cost) <= 1e-8 * abs(a.cost) and a.iterations == b.iterations
    # a warm start goes to the first method that takes one: Newton, else Ipopt from the plan
    assert ipm_first.solve(m0=[1.05], warm_start=b).meta["method"] == "ipopt"
    newton = Solver(pb, methods=["newton", "ipopt"], **unscaled)
    assert newton.solve(m0=[1.05], warm_start=b).meta["method"] == "newton"
    assert newton.solve().meta["method"] == "ipopt"  # Newton takes warm starts only
    newton.newton.max_total_iter = 0  # Newton gives up at once: the next method solves, the reason is kept
    fell_back = newton.solve(m0=[1.05], warm_start=b)
    assert fell_back.meta["method"] == "ipopt" and fell_back.success
    assert fell_back.meta["gave_up"] == ["newton: 0 steps without convergence"]
    only_newton = Solver(pb, methods=["newton"], **unscaled)
    with pytest.raises(ValueError, match="no method of \\['newton'\\] takes a cold start"):
        only_newton.solve()
    only_newton.newton.max_total_iter = 0
    with pytest.raises(RuntimeError, match="gave up: newton: 0 steps without convergence"):
        only_newton.solve(m0=[1.05], warm_start=b)
    # the Riccati methods need the multiple-shooting structure without path constraints
    bounded = dataclasses.replace(pb, path_constraints=[
        PathConstraint(fn=lambda m, u, t: m[0], lb=[-5.0], ub=[5.0], name="x_bound")])
    with pytest.raises(ValueError, match="path constraints"):
        Solver(bounded, methods=["newton", "ipopt"])
    assert Solver(bounded).solve().meta["method"] == "ipopt"  # by default: what can take it


def test_simulator_noise_change_compiles_nothing(no_compiler):
    """The Monte Carlo kernels take the system's parameters as inputs: a simulator with another
    sigma starts no compiler, and simulates that sigma (the same paths as CasADi's interpreter
    with the noise written in)."""
    from sooc_ros.core import monte_carlo
    from sooc_ros.core.montecarlo import Stepper
    from sooc_ros.simulation import PlantSimulator, SimulatorConfig

    PlantSimulator(SimulatorConfig(task={"sigma": (0.5, 0.5)})).stepper.prepare()
    cache = sorted(codegen.cache_dir().glob("*.so"))
    no_compiler()
    sim = PlantSimulator(SimulatorConfig(task={"sigma": (0.2, 0.9)}))
    sim.stepper.prepare()
    assert sorted(codegen.cache_dir().glob("*.so")) == cache
    plan = Solver(_problem({"N": 12})).solve()
    a = monte_carlo(sim.system, plan, samples=20, dt=5e-3, seed=4, stepper=sim.stepper)
    interp = Stepper(load_arm("arm6.yaml", sigma=(0.2, 0.9)).system(), compiled=False)
    b = monte_carlo(interp.system, plan, samples=20, dt=5e-3, seed=4, stepper=interp)
    assert np.allclose(a.paths, b.paths, rtol=1e-10, atol=1e-12)


def test_a_request_is_validated_once():
    """The node validates a request when it arrives; the solve trusts those typed values (it does
    not check again) unless the configuration changed in between."""
    svc = PlanningService(PlannerConfig(task={"N": 12}, codegen=False))
    q0 = svc.spec.context.inverse_kinematics((0.0, 0.2))
    req = PlanRequest(names=arm6.JOINTS, position=q0, velocity=[0.0, 0.0], covariance=None, target=(0.0, 0.4, 0.0))
    calls = []
    original = svc._check  # each validation checks the state once (the model's hook)
    svc._check = lambda value, field: (calls.append(field) if field == "initial_state" else None) or original(value, field)
    svc.validate(req)
    assert svc.plan(req).error == "NONE" and len(calls) == 1
    svc.configure(dataclasses.replace(svc.config, task={"N": 12, "target_hand": (0.05, 0.4)}))
    assert svc.plan(req).error == "NONE" and len(calls) == 2  # a new configuration: checked again
    bad = PlanRequest(names=arm6.JOINTS, position=[0.0, 9.0], velocity=[], covariance=None, target=None)
    assert "initial_state.position" in svc.plan(bad).message


def test_every_planner_setting_is_classified():
    """Each planner field either makes the problems (PROBLEM: a change makes them again), builds
    the solvers (SOLVER: a change re-assembles them around the same kernels) or is read per
    request and by the re-planner (PER_REQUEST); a field nobody classified fails here, so a new
    setting can never be ignored by a stale NLP. changes_from names each declared parameter's change."""
    from sooc_ros.models.base import get_model
    from sooc_ros.planning import config_from_values, planner_settings

    groups = (PlannerConfig.PROBLEM, PlannerConfig.SOLVER, PlannerConfig.PER_REQUEST)
    assert sorted(n for g in groups for n in g) == sorted(f.name for f in dataclasses.fields(PlannerConfig))
    model = get_model("arm6")
    specs = planner_settings(model)
    base = config_from_values({s.name: s.default for s in specs}, model)
    for s in specs:
        v = s.default
        new = (not v if isinstance(v, bool) else v * 2 + 1 if isinstance(v, (int, float)) else
               s.choices[-1] if s.choices and s.choices[-1] != v else s.choices[0] if s.choices else
               [2 * x + 1 for x in v] if isinstance(v, list) else v + "_other")
        cfg = config_from_values({**{t.name: t.default for t in specs}, s.name: new}, model)
        assert s.name.split(".")[-1] in cfg.changes_from(base), s.name


def test_tiered_build_plans_at_once_then_upgrades(tmp_path, monkeypatch):
    """An empty compile cache: the planner's first build compiles the kernels at -O0 (seconds)
    and plans with them while a detached process compiles them at -O1; the next request after
    that one finished re-assembles the NLP around the optimised kernels (no compile), with the
    same plan; the background compile leaves only its libraries behind."""
    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", None)  # TMPDIR read again
    cfg = PlannerConfig(task={"N": 20}, threads=1)
    service = PlanningService(cfg)
    builds = []
    service.on_build = lambda reason, kernels: builds.append(reason)
    req = lambda: PlanRequest(names=arm6.JOINTS, position=service.spec.context.inverse_kinematics((0.0, 0.2)),  # noqa: E731
                              velocity=[0.0, 0.0], covariance=None, target=(0.0, 0.4, 0.0))
    first = service.plan(req())
    kernels = lambda: service._solvers["reach"].kernels  # noqa: E731
    assert first.error == "NONE" and kernels().pending is not None
    assert codegen.Background.wait(300)
    optimised = [p for p in kernels().pending]
    assert all(Path(p).is_file() for p in optimised)
    service.configure(dataclasses.replace(cfg, warm_start=False))
    second = service.plan(req())
    assert builds[-1] == "the optimised kernels are ready" and kernels().pending is None
    assert abs(second.plan.cost - first.plan.cost) <= 1e-9 * abs(first.plan.cost)
    np.testing.assert_allclose(second.plan.u, first.plan.u, atol=1e-7)
    cache = tmp_path / "cache"
    assert not list(cache.glob("*.lock")) and not list(cache.glob("*.tmp"))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("sooc_cg")]  # sources removed


def test_a_stopping_process_starts_no_background_compile(tmp_path):
    """Background.refuse() (spin_node calls it when a node stops): a compile the node's worker
    finishes meanwhile starts no detached optimised compile, and leaves no lock."""
    import os
    import subprocess
    import sys

    src = tmp_path / "probe.c"
    src.write_text("double probe(double x) { return 2 * x; }\n")
    code = ("import sys; from pathlib import Path; from sooc_ros.core.codegen import Background, DEFAULT_FLAGS; "
            "Background.refuse(); Background.start([(Path(sys.argv[1]), 'probe')], DEFAULT_FLAGS); "
            "print(len(Background._procs))")
    r = subprocess.run([sys.executable, "-c", code, str(src)], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "SOOC_CACHE_DIR": str(tmp_path / "cache")})
    assert r.returncode == 0 and r.stdout.strip() == "0", r.stdout + r.stderr
    cache = tmp_path / "cache"
    assert not cache.exists() or not any(cache.iterdir())  # no library, no lock


def test_the_background_compile_runs_at_the_lowest_priority(tmp_path, monkeypatch):
    """A tiered build's detached optimised compile (and its compilers) runs at niceness 19, and
    each compiler's session group too where the kernel groups by session (autogroup: a niceness
    alone does not act across sessions), so the plans made meanwhile with the -O0 kernels keep the
    cores; it still compiles its library."""
    import os

    cc = tmp_path / "cc"  # a compiler that writes down its niceness, then compiles
    cc.write_text(f'#!/bin/sh\nnice > "{tmp_path}/niceness"\ncat /proc/self/autogroup > "{tmp_path}/group" 2>/dev/null\n'
                  'exec gcc "$@"\n')
    cc.chmod(0o755)
    src = tmp_path / "probe.c"
    src.write_text("double probe(double x) { return 2 * x; }\n")
    monkeypatch.setenv("CC", str(cc))
    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path / "cache"))
    codegen.Background.start([(src, "probe")], codegen.DEFAULT_FLAGS)
    assert codegen.Background.wait(120)
    nice = min(19, os.nice(0) + codegen.BACKGROUND_NICE)
    assert int((tmp_path / "niceness").read_text()) == nice
    group = tmp_path / "group"  # with autogroup scheduling, the compiler's session group is niced too
    if Path("/proc/sys/kernel/sched_autogroup_enabled").is_file() and \
            Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1":
        assert group.read_text().split()[-1] == str(nice), group.read_text()
    assert codegen.usable(codegen._cached_name(src, codegen.DEFAULT_FLAGS, "probe"))


def test_a_tiered_build_of_large_kernels_compiles_them_optimised_at_once(tmp_path, monkeypatch):
    """compile_functions(tiered=True) serves -O0 libraries and compiles the optimised ones in the
    background, but not above TIERED_MAX_SOURCE bytes of C (-O0 code of large kernels runs many
    times slower): then the optimised libraries are compiled at once and nothing is pending."""
    import casadi as ca

    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path / "cache"))
    x = ca.SX.sym("x", 3)
    f = ca.Function("probe", [x], [ca.sin(x) * ca.dot(x, x)])
    monkeypatch.setattr(codegen, "TIERED_MAX_SOURCE", 10 ** 9)
    _, now, _, pending, size = codegen.compile_functions([f], "small", tiered=True)
    assert now and pending is not None and size > 0  # -O0 served, the optimised one pending
    assert codegen.Background.wait(120) and all(codegen.usable(Path(p)) for p in pending)
    monkeypatch.setattr(codegen, "TIERED_MAX_SOURCE", size - 1)
    ext, now, _, pending, _ = codegen.compile_functions([f], "large", tiered=True)
    assert now and pending is None and not codegen.Background._procs
    assert not codegen.compile_functions([f], "large")[1]  # the optimised library is the one cached
    np.testing.assert_allclose(np.asarray(ext[0]([1.0, 2.0, 3.0])).ravel(),
                               np.sin([1.0, 2.0, 3.0]) * 14.0, rtol=1e-12)
