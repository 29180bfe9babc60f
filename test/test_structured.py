"""Stage-wise derivatives (core.structured) against CasADi's own AD of the whole NLP, and codegen."""
import os

import casadi as ca
import numpy as np
import pytest

from procutil import processes_naming
from sooc_ros.core import PathConstraint, Problem, Solver, StochasticSystem, TerminalConstraint
from sooc_ros.models import stiffness1d


def _rich_problem(propagation="taylor2", N=8):
    """Nonlinear 2-state system using every kind of cost, constraint and a parameter."""
    system = StochasticSystem(
        n=2, m=2, k=2,
        drift=lambda x, u, t: ca.vertcat(x[1], -ca.sin(x[0]) - 0.3 * x[1] + u[0] * x[0] + u[1]),
        dispersion=lambda x, u, t: ca.vertcat(ca.horzcat(0.1, 0), ca.horzcat(0.05 * x[0], 0.2 + 0.1 * u[0])))
    return Problem(
        system, T=1.0, N=N, m0=[0.3, 0.0], P0=np.diag([0.01, 0.02]), propagation=propagation,
        running_cost={"effort": lambda m, P, u, t: ca.sumsqr(u) + (1 + t) * m[0] ** 2 * P[1, 1],
                      "p": lambda m, P, u, t, p: p["w"][0] * ca.sumsqr(m)},
        terminal_cost={"var": lambda m, P: P[0, 0] * 10 + m[1] ** 4},
        u_min=[-2, -1], u_max=[2, 1],
        terminal_mean=[np.nan, 0.0],
        terminal_mean_lb=[-1.0, -np.inf], terminal_mean_ub=[1.0, np.inf],
        terminal_constraints=[TerminalConstraint(fn=lambda m, P, p: ca.sin(m[0]) * P[0, 1] - p["c"][0],
                                                 lb=[-1.0], ub=[1.0], name="nl")],
        terminal_cov_trace=[(np.eye(2), 1.0)], terminal_cov_bounds=[(0, 1, -0.5, 0.5)],
        path_constraints=[PathConstraint(fn=lambda m, u, t: ca.vertcat(m[0] * u[0], u[1] ** 2 + m[1]),
                                         lb=[-3, -3], ub=[3, 3], name="box")],
        parameters={"w": [0.5], "c": [0.1]})


@pytest.mark.parametrize("propagation,terminal", [("taylor1", True), ("taylor2", True), ("taylor1", False)])
def test_structured_derivatives_equal_casadi_ad(propagation, terminal):
    pb = _rich_problem(propagation)
    if not terminal:  # no terminal cost: its gradient is structurally zero
        pb.terminal_cost = None
    auto = Solver(pb, structured=False)
    mine = Solver(pb, structured=True)
    rng = np.random.default_rng(3)
    p = auto.parameter_vector(params={"w": [0.7], "c": [0.2]})
    x = auto.initial_guess(p) + 0.1 * rng.standard_normal(auto._nw)
    lam_g = rng.standard_normal(auto.lbg.size)
    fa, fm = auto.nlp_solver, mine.nlp_solver
    for name, args in (("nlp_jac_g", (x, p)), ("nlp_grad_f", (x, p)), ("nlp_hess_l", (x, p, 0.8, lam_g))):
        ra, rm = fa.get_function(name)(*args), fm.get_function(name)(*args)
        ra, rm = (ra if isinstance(ra, tuple) else (ra,)), (rm if isinstance(rm, tuple) else (rm,))
        if name == "nlp_grad_f":  # Ipopt reads the gradient's non-zeros as a dense vector
            assert rm[1].is_dense()
        for a, b in zip(ra, rm):
            a, b = np.array(ca.densify(a)), np.array(ca.densify(b))
            assert np.allclose(a, b, rtol=1e-10, atol=1e-10 * (1 + np.abs(a).max())), name
    pa, pm = auto.solve(), mine.solve()
    assert pa.success and pm.success
    assert pm.iterations == pa.iterations
    assert np.allclose(pm.u, pa.u, atol=1e-8) and abs(pm.cost - pa.cost) < 1e-9


def test_structured_codegen_matches_and_is_cached(tmp_path, monkeypatch):
    from sooc_ros.core import codegen
    from sooc_ros.core.kernels import KERNELS

    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path))
    task = stiffness1d.StiffnessTask(N=30, m0=1.0, P0=0.05)
    pb = stiffness1d.problem(task)
    ref = Solver(pb).solve()
    first = Solver(pb, codegen=True)
    assert first.compiled_now and first.compile_time > 0
    # the stage-loop driver is compiled once per process, into this cache when this test runs first
    kernels = lambda: sorted(p for p in tmp_path.glob("*.so") if not p.name.startswith("sooc_stagemap"))  # noqa: E731
    libs = kernels()
    assert len(libs) == len(KERNELS)  # one library per kernel, none per N or per number
    again = Solver(pb, codegen=True)
    assert not again.compiled_now and kernels() == libs
    for s in (first, again):
        plan = s.solve()
        assert plan.success and plan.iterations == ref.iterations
        assert np.allclose(plan.u, ref.u, atol=1e-9)

    # every number a user sets is a run-time input: a new N, T, weight or bound starts no compiler
    # and adds no file to the cache, and gives the plan the interpreted NLP gives
    def no_compiler(*args, **kwargs):
        raise AssertionError(f"a compiler was started: {args[0] if args else kwargs}")

    monkeypatch.setattr(codegen.subprocess, "Popen", no_compiler)
    for change in (dict(N=31), dict(N=80, T=2.5), dict(q=5.0, q_f=2.0), dict(g=0.8, m0=0.5)):
        fields = {**task.__dict__, **change}
        pb2 = stiffness1d.problem(stiffness1d.StiffnessTask(**fields))
        other = Solver(pb2, codegen=True)
        assert not other.compiled_now and kernels() == libs, change
        plan, interp = other.solve(), Solver(pb2).solve()
        assert plan.success and interp.success, change
        assert abs(plan.cost - interp.cost) <= 1e-8 * abs(interp.cost), change


@pytest.mark.parametrize("codegen", [False, True])
def test_threaded_derivatives_give_the_same_plan(codegen, tmp_path, monkeypatch):
    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path))
    pb = _rich_problem("taylor1", N=12)
    one = Solver(pb, codegen=codegen).solve()
    two = Solver(pb, codegen=codegen, threads=2).solve()
    assert one.success and two.success and two.iterations == one.iterations
    assert np.allclose(two.u, one.u, atol=1e-10) and np.allclose(two.cov, one.cov, atol=1e-12)
    with pytest.raises(ValueError, match="threads"):
        Solver(pb, threads=0)


def test_compile_errors_name_the_file(tmp_path, monkeypatch):
    from sooc_ros.core.codegen import compile_many

    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path / "cache"))
    good, bad = tmp_path / "good.c", tmp_path / "bad.c"
    good.write_text("double f(double x) { return 2 * x; }\n")
    bad.write_text("double g(double x) { return x +; }\n")
    with pytest.raises(RuntimeError, match="compiling bad.c failed"):
        compile_many([(good, "good"), (bad, "bad")])
    libs, now, _ = compile_many([(good, "good")])  # the good one was compiled and cached
    assert not now and libs[0].is_file()


def test_ctrl_c_during_a_compile_stops_the_compiler(tmp_path):
    """The compilers run in their own process group (so that a shutdown can stop cc1 and as with
    them), which keeps a terminal's Ctrl-C from them: compile_many must stop them itself."""
    import signal
    import subprocess
    import sys
    import time

    slow = tmp_path / "slow.c"  # ~5 s at -O1
    slow.write_text("double f(double x){\n" + "".join(f"  x = x*1.0001 + {i}.0/(x+{i % 7 + 1}.0);\n"
                                                        for i in range(10000)) + "  return x;}\n")
    cache, tmp = tmp_path / "cache", tmp_path / "tmp"
    tmp.mkdir()
    env = dict(os.environ, SOOC_CACHE_DIR=str(cache), TMPDIR=str(tmp))
    def python_sigint():  # the child starts with SIGINT deliverable and at its default, so that
        # Python installs its KeyboardInterrupt handler whatever this test process inherited
        signal.pthread_sigmask(signal.SIG_UNBLOCK, [signal.SIGINT])
        signal.signal(signal.SIGINT, signal.SIG_DFL)

    proc = subprocess.Popen([sys.executable, "-c", "import sys; from sooc_ros.core.codegen import compile_c; "
                             "compile_c(__import__('pathlib').Path(sys.argv[1]))", str(slow)],
                            env=env, stderr=subprocess.PIPE, text=True, preexec_fn=python_sigint)
    end = time.time() + 60
    while time.time() < end and not processes_naming(str(cache)):
        time.sleep(0.05)
    assert processes_naming(str(cache)), "no compiler started"
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=10)[1]
    assert "KeyboardInterrupt" in err
    time.sleep(0.2)
    assert processes_naming(str(cache)) == []
    assert list(cache.glob("*")) == [] and list(tmp.iterdir()) == []


def test_code_generation_never_changes_the_working_directory(tmp_path, monkeypatch):
    """Generation and compilation work without os.chdir (the planner and simulator build on worker
    threads while the executor resolves relative paths): with chdir made to fail, the structured
    NLP, the whole-NLP (collocation) codegen, a raw-call kernel and the Monte Carlo kernels still
    build and solve as before."""
    import sooc_ros.core.codegen as cg
    from sooc_ros.core.fastcall import CompiledFunction
    from sooc_ros.core.montecarlo import Stepper

    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path))
    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=12, m0=1.0, P0=0.05))
    ref = Solver(pb).solve()

    def no_chdir(*_):
        raise AssertionError("os.chdir called")

    monkeypatch.setattr(os, "chdir", no_chdir)
    for kw in ({}, {"transcription": "collocation"}):
        plan = Solver(pb, codegen=True, **kw).solve()
        assert plan.success
        if not kw:
            assert np.allclose(plan.u, ref.u, atol=1e-9)
    x = ca.SX.sym("x", 3)
    f = CompiledFunction(ca.Function("sq_no_chdir", [x], [x * x]))
    out = np.zeros(3)
    f([np.array([1.0, 2.0, 3.0])], [out])
    assert out.tolist() == [1.0, 4.0, 9.0]
    Stepper(pb.system).prepare()
    assert any(p.name.startswith("sooc_nlp") for p in tmp_path.iterdir())  # collocation's whole NLP


def test_no_environment_change_at_import_and_libraries_tracked_weakly():
    """Importing the engine sets no environment variable; the external -> library map holds its
    keys weakly, not by id()."""
    import subprocess
    import sys

    code = ("import os; os.environ.pop('OMP_WAIT_POLICY', None); before = dict(os.environ); "
            "import sooc_ros.core, sooc_ros.core.codegen, sooc_ros.core.fastcall, sooc_ros.planning; "
            "print(sorted(set(os.environ.items()) ^ set(before.items())))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
    import gc
    import weakref

    from sooc_ros.core.codegen import LIBRARY_OF

    assert isinstance(LIBRARY_OF, weakref.WeakKeyDictionary)
    x = ca.SX.sym("x")
    f = ca.Function("weak_probe", [x], [x])
    LIBRARY_OF[f] = "probe.so"
    assert LIBRARY_OF.get(f) == "probe.so"
    del f
    gc.collect()
    assert "probe.so" not in list(LIBRARY_OF.values())
