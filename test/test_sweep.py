"""`sooc sweep` (ROS-free): each row against a direct solve, determinism across workers and
backends' worker counts, resume, failed points, bad files."""
from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sooc_ros.core import monte_carlo
from sooc_ros.core.transcription import KernelCache
from sooc_ros.models import arm6
from sooc_ros.models.tasks import load_task
from sooc_ros.sweep import Sweep, SweepError, run, table

SOOC = [sys.executable, "-m", "sooc_ros.cli"]


def _sweep_file(tmp_path: Path, grid: str, samples: int = 60) -> Path:
    f = tmp_path / "s.yaml"
    f.write_text(f"task: arm_reaching.yaml\ngrid:\n{grid}\nmontecarlo: {{samples: {samples}, seed: 3}}\n")
    return f


GRID = "  N: [20]\n  q_var: [0.0, 100.0, 1.0e4]\n  T: [0.5, 0.6]\n"


def test_rows_are_direct_solves_and_do_not_depend_on_workers(tmp_path):
    sweep = Sweep.load(_sweep_file(tmp_path, GRID))
    assert sweep.size == 6 and sweep.point(4) == {"N": 20, "q_var": 1e4, "T": 0.5}
    one = run(sweep, tmp_path / "one", workers=1, progress=False)
    two = run(sweep, tmp_path / "two", workers=2, progress=False)
    assert one["failed"] == two["failed"] == 0 and one["ran"] == two["ran"] == 6
    rows1, rows2 = table(tmp_path / "one"), table(tmp_path / "two")
    skip = {"build_s", "solve_time_s", "finished_s"}  # wall times
    for a, b in zip(rows1, rows2):
        assert {k: v for k, v in a.items() if k not in skip} == {k: v for k, v in b.items() if k not in skip}
    cache = KernelCache()
    for r in rows1:  # independent: a cold solve of the task file with the point's fields, its MC
        spec = load_task("arm_reaching.yaml", sweep.point(r["point"]))
        plan = cache.solver(spec.problem, **spec.solver).solve()
        assert abs(plan.cost - r["cost"]) <= 1e-8 * abs(plan.cost)
        assert r["iterations"] == plan.iterations and r["status"] == plan.status
        mc = monte_carlo(spec.problem.system, plan, samples=60, dt=1e-3, seed=3 + r["point"])
        stats = arm6.endpoint_stats(spec.context, mc.paths[:, -1], spec.task.target_hand, 0.01)
        assert np.isclose(r["endpoint_std_mc_x_m"], stats["endpoint_std_mc_m"][0], rtol=1e-9)
        assert np.isclose(r["hit_rate"], stats["hit_rate"])
    assert (tmp_path / "one" / "results.parquet").is_file()
    pq = pytest.importorskip("pyarrow.parquet")
    t = pq.read_table(tmp_path / "one" / "results.parquet")
    assert t.num_rows == 6 and np.allclose(sorted(t.column("cost").to_pylist()),
                                           sorted(r["cost"] for r in rows1))


def test_a_stopped_sweep_resumes_where_it_stopped(tmp_path):
    sweep = Sweep.load(_sweep_file(tmp_path, "  N: [16]\n  q_var: [0.0, 10.0, 100.0, 1000.0]\n", 20))
    out = tmp_path / "out"
    full = run(sweep, out, workers=1, progress=False)
    ref = table(out)
    csv_path = out / "results.csv"
    lines = csv_path.read_text().splitlines()
    csv_path.write_text("\n".join(lines[:3]) + "\n")  # header + 2 rows survive: "stopped"
    with pytest.raises(SweepError, match="--resume"):
        run(sweep, out, workers=1, progress=False)
    resumed = run(sweep, out, workers=1, progress=False, resume=True)
    assert full["ran"] == 4 and resumed["resumed_from"] == 2 and resumed["ran"] == 2
    again = table(out)
    skip = {"build_s", "solve_time_s", "finished_s"}
    assert [{k: v for k, v in r.items() if k not in skip} for r in again] == \
        [{k: v for k, v in r.items() if k not in skip} for r in ref]
    other = Sweep.load(_sweep_file(tmp_path, "  N: [16]\n  q_var: [5.0]\n", 20))
    with pytest.raises(SweepError, match="another sweep"):
        run(other, out, workers=1, progress=False, resume=True)


def test_failed_points_are_rows_and_bad_files_one_line(tmp_path):
    f = _sweep_file(tmp_path, "  N: [12]\n  q_var: [10.0, -1.0]\n", 0)
    r = subprocess.run(SOOC + ["sweep", str(f), "--out", str(tmp_path / "o"), "--quiet", "--workers", "1"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr  # a point failed; the sweep finished
    with (tmp_path / "o" / "results.csv").open() as fh:
        rows = {int(x["point"]): x for x in csv.DictReader(fh)}
    assert rows[0]["success"] == "True" and rows[1]["status"] == "INVALID_POINT"
    assert "q_var" in rows[1]["message"]
    for grid, words in (("  bogus: [1]\n", "bogus"), ("  q_var: {log: [0, 10, 3]}\n", "grid.q_var.log"),
                        ("  q_var: {linspace: [1, 2]}\n", "grid.q_var.linspace")):
        bad = tmp_path / "bad.yaml"
        bad.write_text(f"task: arm_reaching.yaml\ngrid:\n{grid}")
        r = subprocess.run(SOOC + ["sweep", str(bad), "--out", str(tmp_path / "b")],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
        assert len(r.stderr.strip().splitlines()) == 1


def test_shipped_sweep_files_load():
    sizes = {name: Sweep.load(f"sweeps/{name}.yaml").size
             for name in ("qvar", "movement_time", "movement_time_noise", "spider_noise", "activation_sigma",
                          "rest_posture", "hold", "variance_bound")}
    assert sizes == {"qvar": 12, "movement_time": 15, "movement_time_noise": 32, "spider_noise": 21,
                     "activation_sigma": 10, "rest_posture": 12, "hold": 4,
                     "variance_bound": 14}  # the sizes docs/sweeps.md gives
    q = Sweep.load("sweeps/qvar.yaml").axes["q_var"]
    assert q[0] == 0.0 and np.isclose(q[1], 1.0) and np.isclose(q[-1], 1e5)


def test_spider_sweep_finds_the_switch(tmp_path):
    """Both targets are planned at each g and the cheaper is marked: the bridge (right) for small
    noise, the detour (left) for large (Section 3.1)."""
    f = tmp_path / "sp.yaml"
    f.write_text("task: spider.yaml\ngrid:\n  N: [20]\n  g: [0.0, 1.0]\nmontecarlo: {samples: 0}\n")
    out = tmp_path / "sp"
    from sooc_ros.studies.sweep import run_sweep

    res = run_sweep(Sweep.load(f), out, workers=1, progress=False)  # the study: its figures too
    rows = table(out)
    chosen = {r["g"]: r["label"] for r in rows if r["chosen"]}
    assert chosen == {0.0: "right", 1.0: "left"} and res["failed"] == 0
    assert any(p.endswith("spider_cost_vs_g.png") for p in res["figures"])


def test_ray_backend_gives_the_local_table(tmp_path):
    """A 12-point sweep on a local 2-actor Ray cluster started for the run: the same table as
    the local backend (same seeds, cold solves)."""
    pytest.importorskip("ray")
    grid = "  N: [20]\n  q_var: [0.0, 10.0, 100.0, 1000.0, 1.0e4, 1.0e5]\n  T: [0.5, 0.6]\n"
    sweep = Sweep.load(_sweep_file(tmp_path, grid, 40))
    assert sweep.size == 12
    local = run(sweep, tmp_path / "local", workers=2, progress=False)
    ray_ = run(sweep, tmp_path / "ray", backend="ray", workers=2, progress=False)
    assert local["failed"] == ray_["failed"] == 0 and ray_["ran"] == 12
    skip = {"build_s", "solve_time_s", "finished_s"}
    strip = lambda rows: [{k: v for k, v in r.items() if k not in skip} for r in rows]  # noqa: E731
    assert strip(table(tmp_path / "ray")) == strip(table(tmp_path / "local"))


def test_warm_started_sweep_reaches_the_same_optima(tmp_path):
    """warm_start: true starts each point from the worker's previous plan on the same NLP: the
    same costs as the cold sweep to the solver's tolerance."""
    grid = "  N: [20]\n  q_var: [100.0, 200.0, 400.0, 800.0]\n"
    cold = Sweep.load(_sweep_file(tmp_path, grid, 0))
    f = tmp_path / "w.yaml"
    f.write_text(_sweep_file(tmp_path, grid, 0).read_text() + "warm_start: true\n")
    warm = Sweep.load(f)
    run(cold, tmp_path / "c", workers=1, progress=False)
    run(warm, tmp_path / "w", workers=1, progress=False)
    rc, rw = table(tmp_path / "c"), table(tmp_path / "w")
    assert [r["method"] for r in rw][1:] != ["riccati_ipm"] * 3  # warm points did not start cold
    for a, b in zip(rc, rw):
        assert b["success"] and abs(a["cost"] - b["cost"]) <= 1e-6 * abs(a["cost"])


def test_sweep_figures_carry_monte_carlo_error_bars(tmp_path, monkeypatch):
    """std_vs_T and pareto_qvar draw the Monte Carlo points with ±1 standard error bars of a std
    (std / sqrt(2 (n - 1))), and label the axes with units."""
    from types import SimpleNamespace

    from matplotlib.container import ErrorbarContainer

    from sooc_ros.analysis import sweep_figures as SF

    seen = {}
    real = SF._save

    def keep(plt, fig, ax, path):
        seen[path.name] = ([c for c in ax.containers if isinstance(c, ErrorbarContainer)], ax.get_ylabel(),
                           ax.get_xlabel())
        return real(plt, fig, ax, path)
    monkeypatch.setattr(SF, "_save", keep)
    rows = [{"success": True, "T": T, "q_var": q, "effort": 1.0 + q / 1e4, "cost.variance": 1.0,
             "endpoint_std_pred_x_m": 0.003 * T, "endpoint_std_pred_y_m": 0.004 * T,
             "endpoint_std_mc_x_m": 0.003 * T, "endpoint_std_mc_y_m": 0.004 * T}
            for T, q in ((0.5, 0.0), (0.6, 1e2), (0.7, 1e4))]
    figs = SF.draw_figures(rows, SimpleNamespace(axes=("T", "q_var"), samples=201), tmp_path)
    assert {p.name for p in figs} == {"std_vs_T.png", "pareto_qvar.png"} and all(p.is_file() for p in figs)
    bars, ylabel, xlabel = seen["std_vs_T.png"]
    assert len(bars) == 1 and "(mm)" in ylabel and "(s)" in xlabel
    seg = bars[0].lines[2][0].get_segments()[0]  # the first point's bar: ±std / sqrt(2 * 200)
    std = 1e3 * np.hypot(0.003 * 0.5, 0.004 * 0.5)
    assert abs((seg[1][1] - seg[0][1]) / 2 - std / np.sqrt(400)) < 1e-9
    assert len(seen["pareto_qvar.png"][0]) == 1


def test_std_vs_T_draws_one_line_per_value_of_the_other_axes(tmp_path, monkeypatch):
    """A T x noise_level grid (movement_time_noise.yaml): one predicted line and one set of Monte
    Carlo bars per noise model, each labelled with its value."""
    from types import SimpleNamespace

    from matplotlib.container import ErrorbarContainer

    from sooc_ros.analysis import sweep_figures as SF

    seen = {}
    real = SF._save

    def keep(plt, fig, ax, path):
        seen[path.name] = ([c for c in ax.containers if isinstance(c, ErrorbarContainer)],
                           [ln.get_label() for ln in ax.get_lines()])
        return real(plt, fig, ax, path)
    monkeypatch.setattr(SF, "_save", keep)
    rows = [{"success": True, "T": T, "noise_level": lvl, "effort": 1.0,
             "endpoint_std_pred_x_m": 0.003 * T * k, "endpoint_std_pred_y_m": 0.004 * T,
             "endpoint_std_mc_x_m": 0.003 * T * k, "endpoint_std_mc_y_m": 0.004 * T}
            for lvl, k in (("acceleration", 1.0), ("activation", 2.0)) for T in (0.3, 0.6, 0.9)]
    SF.draw_figures(rows, SimpleNamespace(axes={"T": [0.3, 0.6, 0.9], "noise_level": ["acceleration", "activation"]},
                                          samples=201), tmp_path)
    bars, labels = seen["std_vs_T.png"]
    assert len(bars) == 2
    assert {"noise_level = acceleration: predicted", "noise_level = activation: predicted"} <= set(labels)


def test_a_sweep_reports_the_monte_carlo_steps_bias_when_asked(tmp_path):
    """montecarlo.dt_bias: each row carries mc_dt_bias_in_se, and the other numbers are the rows
    of the same sweep without it (the paths are the same); without it the manifest is the one an
    older sweep wrote (resumable)."""
    f = tmp_path / "b.yaml"
    f.write_text("task: arm_reaching.yaml\ngrid:\n  N: [20]\n  q_var: [0.0, 1.0e4]\n"
                 "montecarlo: {samples: 100, seed: 2, dt_bias: true}\n")
    g = tmp_path / "p.yaml"
    g.write_text(f.read_text().replace(", dt_bias: true", ""))
    with_bias = run(Sweep.load(f), tmp_path / "b", workers=1, progress=False)
    plain = run(Sweep.load(g), tmp_path / "p", workers=1, progress=False)
    assert with_bias["failed"] == plain["failed"] == 0
    rb, rp = table(tmp_path / "b"), table(tmp_path / "p")
    assert all(r["mc_dt_bias_in_se"] >= 0 for r in rb) and all("mc_dt_bias_in_se" not in r for r in rp)
    for a, b in zip(rb, rp):
        assert a["endpoint_std_mc_x_m"] == b["endpoint_std_mc_x_m"] and a["cost"] == b["cost"]
    assert "dt_bias" not in Sweep.load(g).to_dict()
