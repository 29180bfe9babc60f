"""The ROS-free layer under the nodes for any model: models.io.StateIO (how a state
travels on the topics), PlanningService (requests validated once, run-time changes without
a compile, the cheaper alternative chosen) and PlantSimulator on a model's system parameters."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from sooc_ros.core import Solver
from sooc_ros.planning import PlannerConfig, PlanningService
from sooc_ros.scene import plane
from sooc_ros.models.base import get_model
from sooc_ros.models.io import StateIO
from sooc_ros.models.tasks import load_task
from sooc_ros.planning import PlanRequest
from sooc_ros.simulation import PlantSimulator, SimulatorConfig


def _system(n, names):
    return SimpleNamespace(n=n, state_names=names, control_names=("u",))


def test_state_io_splits_every_state_entry_once():
    arm = StateIO.of(get_model("arm6"), _system(4, ("s", "e", "s_v", "e_v")))
    assert arm.position_names == ("s", "e") and arm.velocities == (2, 3)
    x = arm.state(["e", "s"], [2.0, 1.0], [4.0, 3.0], np.zeros(4))  # any order
    np.testing.assert_array_equal(x, [1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(arm.state(["s", "e"], [1, 2], [], np.full(4, 9.0)), [1, 2, 9, 9])
    with pytest.raises(ValueError, match=r"initial_state.velocity has 1 entries, expected 2"):
        arm.state(["s", "e"], [1, 2], [3], np.zeros(4))
    with pytest.raises(ValueError, match=r"initial_state.name must be \['s', 'e'\]"):
        arm.state(["s", "x"], [1, 2], [], np.zeros(4))
    with pytest.raises(ValueError, match=r"exceeds 1e\+06"):
        arm.state(["s", "e"], [1e7, 2], [], np.zeros(4))
    X = arm.trajectory(["e", "s"], [[2, 1], [2, 1]], [[4, 3], [4, 3]], "predicted_mean")
    np.testing.assert_array_equal(X[0], [1, 2, 3, 4])
    bad = SimpleNamespace(name="m", positions=(0,), velocities=())
    with pytest.raises(ValueError, match=r"state entries \[1\] \(\['b'\]\) are neither"):
        StateIO.of(bad, _system(2, ("a", "b")))
    with pytest.raises(ValueError, match="overlap"):
        StateIO.of(SimpleNamespace(name="m", positions=(0, 1), velocities=(1, 0)), _system(2, ("a", "b")))
    one = StateIO.of(SimpleNamespace(name="m", positions=(), velocities=()), _system(2, ("a", "b")))
    assert one.positions == (0, 1)  # none declared: every entry is a position
    with pytest.raises(ValueError, match="velocity must be empty"):
        one.state(["a", "b"], [0, 0], [1, 1], np.zeros(2))
    # a model with one position is drawn against the movement's fraction
    np.testing.assert_array_equal(plane(StateIO("m", ("x",), ("u",), (0,)), np.array([[[5.0], [6.0]]])),
                                  [[[0.0, 5.0], [1.0, 6.0]]])


@pytest.fixture(scope="module")
def spider():
    return PlanningService(PlannerConfig(model="spider"))


def _request(svc, pos, **kw):
    return PlanRequest(**{"names": list(svc.io.position_names), "position": pos, "velocity": [],
                          "covariance": None, "target": None, **kw})


def test_spider_publishes_the_cheaper_target_as_sooc_plan_does(spider):
    out = spider.plan(_request(spider, [0.0, 0.0]))
    spec = load_task("spider.yaml")
    direct = {k: Solver(pb).solve().cost for k, pb in spec.problems.items()}
    assert out.level == "OK" and out.values["problem"] == min(direct, key=direct.get)
    for k, c in direct.items():
        np.testing.assert_allclose(out.values[f"cost[{k}]"], c, rtol=1e-6)


def test_requests_are_validated_once_and_name_the_field(spider):
    req = _request(spider, [0.0, 0.0], covariance=np.diag([1e-3, -1e-3]))
    with pytest.raises(ValueError, match="initial_covariance is not positive semi-definite"):
        spider.validate(req)
    out = spider.plan(req)
    assert out.level == "ERROR" and out.error == "INVALID_COVARIANCE" and out.plan is None
    with pytest.raises(ValueError, match="takes no target"):
        spider.check_target([1.0, 0.0, 0.0])
    ok = _request(spider, [0.0, 0.1])
    first = spider.validate(ok)
    assert spider.validate(ok) is first  # the typed values are kept on the request


def test_runtime_changes_compile_nothing(spider, monkeypatch):
    """N, T and the model's numbers change at run time without a compile (nor a tiered
    build's background one). Judged by the compiler calls: the cache folder's listing also
    changes when an earlier test's background compile finishes."""
    from sooc_ros.core import codegen

    spider.plan(_request(spider, [0.0, 0.0]))  # kernels built (or loaded) for the structure
    compiled = []
    real_many, real_start = codegen.compile_many, codegen.Background.start

    def many(*a, **k):
        out = real_many(*a, **k)
        compiled.append(out[1])
        return out

    def start(sources, flags):
        compiled.append(("background", [str(s[0]) for s in sources]))
        return real_start(sources, flags)

    monkeypatch.setattr(codegen, "compile_many", many)
    monkeypatch.setattr(codegen.Background, "start", staticmethod(start))
    cfg = spider.config
    for task in ({"N": 80}, {"T": 1.5}, {"g": 0.5}, {"c": 3.0}):
        spider.configure(PlannerConfig(model="spider", task=task, nlp_scaling=cfg.nlp_scaling))
        assert not spider.needs_kernels(spider.spec, True), task
        out = spider.plan(_request(spider, [0.0, 0.0]))
        assert out.level == "OK", (task, out.message)
        if "N" in task:
            assert out.plan.u.shape[0] == 80
    assert not [c for c in compiled if c], compiled
    with pytest.raises(ValueError, match="sigma"):
        spider.configure(PlannerConfig(model="spider", task={"sigma": -1.0}))


def test_simulator_takes_the_models_system_parameters():
    spec = load_task("stiffness1d.yaml", {"N": 50})
    plan = Solver(spec.problem).solve()
    runs = {}
    for g in (0.5, 0.0):
        sim = PlantSimulator(SimulatorConfig(model="stiffness1d", system={"g": g}, trials=400,
                                             initial_state=(), initial_covariance=()))
        runs[g] = sim.run((1, 0), plan).summary
    # the planned gain with the plant's noise: g = 0 leaves only the spread of x0 ~ N(1, 0.1)
    p0 = spec.problem.P0[0, 0]
    assert runs[0.0]["endpoint_std_mc"][0] < runs[0.5]["endpoint_std_mc"][0]
    x_T = plan.mean[-1, 0] / plan.mean[0, 0]  # the open-loop gain exp(int u) of the plan
    np.testing.assert_allclose(runs[0.0]["endpoint_std_mc"][0], abs(x_T) * np.sqrt(p0), rtol=0.15)
    with pytest.raises(ValueError, match=r"system parameters \['sigma'\] are not the plant's"):
        PlantSimulator(SimulatorConfig(model="stiffness1d", system={"sigma": 1.0}, initial_state=(),
                                       initial_covariance=()))
    with pytest.raises(ValueError, match=r"initial_state must have shape \(1,\)"):
        PlantSimulator(SimulatorConfig(model="stiffness1d", initial_state=(1.0, 2.0), initial_covariance=()))


def test_the_planner_limits_a_solve_by_the_task_files_max_solve_time(tmp_path):
    """max_solve_time 0 (the planner's default) takes the task file's solver.max_solve_time, else
    10 s; a value of the planner's own wins; a bad one in the file is refused by name."""
    import yaml

    from sooc_ros.models.files import resolve_config
    from sooc_ros.planning import DEFAULT_MAX_SOLVE_TIME, planner_settings

    cfg = yaml.safe_load(resolve_config("arm_reaching.yaml").read_text())
    assert "max_solve_time" not in (cfg.get("solver") or {})
    path = tmp_path / "slow.yaml"
    path.write_text(yaml.safe_dump({**cfg, "solver": {**(cfg.get("solver") or {}), "max_solve_time": 42}}))

    def limit(**kw):
        svc = PlanningService(PlannerConfig(model="arm6", codegen=False, **kw))
        return svc._solver_options(svc.config, svc.spec)["max_solve_time"]

    assert limit() == DEFAULT_MAX_SOLVE_TIME == 10.0
    assert limit(task_file=str(path)) == 42.0
    assert limit(task_file=str(path), max_solve_time=5.0) == 5.0
    defaults = {s.name: s.default for s in planner_settings(get_model("arm6"), str(path))}
    assert defaults["max_solve_time"] == 42.0  # the node parameter's default
    path.write_text(yaml.safe_dump({**cfg, "solver": {"max_solve_time": -1}}))
    with pytest.raises(ValueError, match=r"solver\.max_solve_time must be finite and > 0"):
        PlanningService(PlannerConfig(model="arm6", codegen=False, task_file=str(path)))


def test_fastest_threads_times_each_count_unless_one_solve_outlasts_its_budget():
    """core.transcription.fastest_threads: every candidate count's cold solves are timed and the
    fastest solver returned; a first solve with the most threads longer than the budget ends the
    measurement there with that count (the planner's first plan on a robot waited for four cold
    solves of tens of seconds each). The solvers plan what a plain Solver plans."""
    from sooc_ros.core.transcription import KernelCache, fastest_threads

    spec = load_task("stiffness1d.yaml", {"N": 12})
    kernels = KernelCache(codegen=False).kernels(spec.problem, 1, False)
    ref = Solver(spec.problem, kernels=kernels).solve()
    solver, timings = fastest_threads(spec.problem, kernels, (1, 2), repeats=2, budget=1e9)
    assert set(timings) == {1, 2} and all(0 < t < 1e9 for t in timings.values())
    assert solver.threads == min(timings, key=timings.get)
    solver, timings = fastest_threads(spec.problem, kernels, (1, 2), repeats=2, budget=0.0)
    assert list(timings) == [2] and solver.threads == 2
    plan = solver.solve()
    assert plan.success and plan.cost == pytest.approx(ref.cost, rel=1e-9)
