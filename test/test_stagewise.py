"""The stage-wise evaluation (core.stagewise: compiled loops over the intervals) against the CasADi
MX functions it stands in for, which test_structured checks against CasADi's own AD."""
import casadi as ca
import numpy as np
import pytest

from sooc_ros.core import Solver
from sooc_ros.core import stagewise as SW
from sooc_ros.core.fastcall import bind
from sooc_ros.models import stiffness1d
from sooc_ros.models.tasks import load_task


def _mx(fn, ins):
    """fn evaluated by CasADi itself (MX virtual machine), outputs as non-zero vectors."""
    args = [ca.DM(fn.sparsity_in(i), np.asarray(a, float).ravel()) for i, a in enumerate(ins)]
    return [np.array(o.nonzeros()) for o in fn.call(args)]


def _stagewise(fn, ins):
    ins = [np.ascontiguousarray(np.asarray(a, float).ravel()) for a in ins]
    outs = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
    call = bind(fn, ins, outs)
    assert SW.BINDERS.get(fn) is not None, f"{fn.name()} is not evaluated stage-wise"
    call()
    return outs


def _point(solver, rng):
    plan = solver.solve()
    assert plan.success
    x = plan.w + 1e-3 * rng.standard_normal(plan.w.size)
    lam = plan.lam_g + 1e-2 * rng.standard_normal(plan.lam_g.size)
    return x, solver.parameter_vector(), lam


def _compare(solver, seed):
    """Every stage-wise function equals its MX function at a perturbed optimum; returns the step's
    minimum pivot (to check the recursion ran on real data)."""
    rng = np.random.default_rng(seed)
    nlp = solver.nlp
    fns = {**nlp.functions, **nlp.riccati_functions()}
    x, p, lam = _point(solver, rng)
    L = nlp.layout
    fns["terms"] = nlp._terms_fn  # each cost term's value, for the Plan
    for name, ins in (("nlp", [x, p]), ("grad_f", [x, p]), ("jac_g", [x, p]),
                      ("hess_lag", [x, p, [1.0], lam]), ("terms", [x, p])):
        ref, got = _mx(fns[name], ins), _stagewise(fns[name], ins)
        for i, (r, o) in enumerate(zip(ref, got)):
            assert np.allclose(o, r, rtol=1e-12, atol=1e-12 * max(1.0, np.max(np.abs(r), initial=0))), \
                f"{name} output {i}: max error {np.max(np.abs(o - r))}"
    g, J = _mx(fns["jac_g"], [x, p])
    _, grad = _mx(fns["grad_f"], [x, p])
    H, = _mx(fns["hess_lag"], [x, p, [1.0], lam])
    free = (rng.random(L.m * L.N) > 0.2).astype(float)
    sigma = rng.random(L.m * L.N)
    for delta, delta_c in ((0.0, 0.0), (1e-3, 0.0), (0.0, 1e-6)):
        ins = [J, H, grad, g, free, sigma, [delta], [delta_c]]
        ref, got = _mx(fns["step"], ins), _stagewise(fns["step"], ins)
        for i, (r, o) in enumerate(zip(ref, got)):
            scale = max(1.0, np.max(np.abs(r), initial=0))
            assert np.allclose(o, r, rtol=1e-9, atol=1e-10 * scale), \
                f"step output {i} (delta {delta}): max error {np.max(np.abs(o - r))}"
    return got[3][0]


@pytest.mark.parametrize("threads", [1, 2])
def test_arm_functions_equal_the_mx_ones(threads):
    """The arm (terminal constraints, bounded controls), serial and on the thread pool."""
    spec = load_task("arm_reaching.yaml", {"N": 16, "q_var": 1e4})
    solver = Solver(spec.problem, **{**spec.solver, "threads": threads, "codegen": True})
    assert solver.nlp._stagewise is not None
    assert np.isfinite(_compare(solver, seed=threads))


def test_model_without_terminal_constraints():
    """stiffness1d: no terminal constraint (nT = 0), unbounded above."""
    pb = stiffness1d.problem(stiffness1d.StiffnessTask(N=20))
    solver = Solver(pb, codegen=True, ipopt={"nlp_scaling_method": "none"})
    assert solver.nlp._structured.nT == 0 and solver.nlp._stagewise is not None
    _compare(solver, seed=3)


def test_plans_equal_with_and_without_stagewise(monkeypatch):
    """The IPM and Newton re-plans take the same iterates through either evaluation."""
    spec = load_task("arm_reaching.yaml", {"N": 20, "q_var": 1e4})
    fast = Solver(spec.problem, **spec.solver, codegen=True)
    monkeypatch.setattr(SW, "register", lambda *a, **k: None)
    slow = Solver(spec.problem, **spec.solver, kernels=fast.kernels)
    assert slow.nlp._stagewise is None and fast.nlp._stagewise is not None
    a, b = fast.solve(), slow.solve()
    assert a.meta["method"] == b.meta["method"] == "riccati_ipm"
    assert a.iterations == b.iterations and abs(a.cost - b.cost) <= 1e-12 * abs(b.cost)
    assert np.allclose(a.u, b.u, atol=1e-10)
    m0 = a.mean[0] + np.deg2rad([1.0, -1.0, 0, 0])
    wa, wb = fast.solve(m0=m0, warm_start=a), slow.solve(m0=m0, warm_start=b)
    assert wa.meta["method"] == wb.meta["method"] == "newton" and wa.iterations == wb.iterations
    assert np.allclose(wa.u, wb.u, atol=1e-10)


def test_stage_map_checks_its_buffers():
    spec = load_task("arm_reaching.yaml", {"N": 8})
    solver = Solver(spec.problem, **spec.solver, codegen=True)
    k = SW.Kernel(solver.kernels["terminal"])
    x, p = np.zeros(14), np.ones(solver.kernels["terminal"].nnz_in(1))  # the parameter vector
    with pytest.raises(ValueError, match="terminal: input 0 needs 28 elements, has 14"):
        SW.StageMap(k, 2, [(x, 0, 14), (p, 0, 0)], [None, None])
    with pytest.raises(ValueError, match="terminal: input 1 must be contiguous float64"):
        SW.StageMap(k, 1, [(x, 0, 0), (np.zeros(20)[::2], 0, 0)], [None, None])
    out = np.zeros(3)
    maps = [SW.StageMap(k, 3, [(x, 0, 0), (p, 0, 0)], [(out, 0, 1), None], threads=t) for t in (1, 2)]
    for m in maps:  # the same x for every stage: phi(x) three times, serial and pooled
        x[:] = np.linspace(0.1, 1.0, 14)
        out[:] = 0
        m()
        assert np.all(out == out[0]) and out[0] != 0


def test_serial_runs_a_pooled_map_on_the_calling_thread_only_and_only_there(monkeypatch):
    """stagewise.serial(): inside the block a pooled StageMap calls the C driver with one thread
    (the same values), on this thread only (another thread's calls stay pooled), and it nests."""
    import threading

    spec = load_task("arm_reaching.yaml", {"N": 8})
    solver = Solver(spec.problem, **spec.solver, codegen=True)
    k = SW.Kernel(solver.kernels["terminal"])
    x, p, out = np.linspace(0.1, 1.0, 14), np.ones(solver.kernels["terminal"].nnz_in(1)), np.zeros(3)
    real, used = SW.driver(), []

    def recording(*args):  # the thread count is the driver's 4th argument
        used.append(args[3])
        return real(*args)
    monkeypatch.setattr(SW, "driver", lambda: recording)
    pooled = SW.StageMap(k, 3, [(x, 0, 0), (p, 0, 0)], [(out, 0, 1), None], threads=2)
    pooled()
    want = out.copy()
    with SW.serial():
        out[:] = 0
        pooled()
        assert np.array_equal(out, want)
        other = threading.Thread(target=pooled)
        other.start()
        other.join()
        with SW.serial():
            pooled()
        pooled()
    pooled()
    assert used == [2, 1, 2, 1, 1, 2]
