"""`sooc bench --tiny`: every section runs and bench/results.json has the documented format.

Timings are not asserted (noisy machines); only that each is a positive {median, min, max, runs}.
"""
import json
import subprocess
import sys

TIMINGS = ["arm_plan.build_s", "arm_plan.cold_solve_s", "arm_plan.warm_solve_s",
           "arm_plan.iterations_cold",
           "montecarlo.sample_steps_per_s", "node.overhead_s", "recorder.messages_per_s",
           "arm_plan.runtime_change_s", "arm_plan_scaling.cold_N60_s", "arm_plan_scaling.cold_N240_s",
           "state_scaling.k1_cold_solve_s", "state_scaling.k2_warm_replan_s", "state_scaling.k2_ipopt_cold_s"]


def test_bench_tiny_writes_the_documented_keys(tmp_path):
    out = tmp_path / "results.json"
    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "bench", "--tiny", "--out", str(out)],
                       capture_output=True, text=True, timeout=1200)  # a hang's bound: 200-600 s
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(out.read_text())
    assert res["machine"]["cores"] >= 1 and res["machine"]["cpu"]
    assert res["date"][:2] == "20"
    for key in TIMINGS:
        section, name = key.split(".")
        v = res[section][name]
        assert set(v) >= {"median", "min", "max", "runs"}, key
        assert 0 < v["min"] <= v["median"] <= v["max"] and v["runs"] >= 1, (key, v)
    for section in ("arm_plan", "montecarlo", "node", "recorder", "analysis"):
        assert res[section]["peak_mb"] > 0
    bl = res["baselines"]  # the Opti baselines: construction, first solve, steady re-solve, apart
    for name in ("arm", "chain_k2"):
        ip = bl[name]["ipopt"]
        assert ip["success"] and ip["cost_gap"] < 1e-6 and 0 < ip["construction_s"] and 0 < ip["first_solve_s"]
        st = ip["steady_resolve_s"]
        assert 0 < st["min"] <= st["median"] <= st["max"] and st["runs"] == 2
        assert ip["cold_speedup"] > 0 and ip["warm_speedup"] > 0 and ip["first_plan_speedup"] > 0
        assert "status" in bl[name]["fatrop"] and bl[name]["ours_build_from_cache_s"] > 0
    for name in ("arm", "planar2"):  # the feedback law of a plan
        g = res["gains"][name]["law_s"]
        assert 0 < g["min"] <= g["median"] <= g["max"] and res["gains"][name]["first_law_s"] > 0
    assert res["gains"]["planar2"]["clip_risk"] == 0.0 < res["gains"]["arm"]["clip_risk"]
    f = res["gains"]["filter_step_s"]
    assert 0 < f["min"] <= f["median"] <= f["max"]
    assert res["arm_plan"]["runtime_change_new_cache_files"] == 0  # N, T, weights: no compile
    assert res["arm_plan"]["threads_chosen"] in (1, 2) and res["arm_plan_scaling"]["t240_over_t60"] > 0
    assert res["sweep"]["local_points_per_s"] > 0 and res["sweep"]["local_1worker_points_per_s"] > 0
    assert res["replan"]["replans"] > 0 and res["replan"]["deadline_misses"] >= 0
    assert 0 < res["replan"]["replan_s"]["min"] <= res["replan"]["replan_s"]["median"]
    rp = res["replan"]  # the planner's default, then a 15 ms deadline; how many stop at it is a
    # timing (a slow VM stopped 2 of 87 at the default's limit): counted, not asserted
    assert rp["replans_deadline"] == rp["replans"] and 0 <= rp["stopped_at_deadline"] <= rp["replans"]
    assert 0 <= rp["stopped_at_deadline_deadline"] <= rp["replans"] and rp["time_limit_deadline_s"] == 0.015
    ss = res["state_scaling"]  # the chain, k = 1 and 2 with --tiny: sizes, first plan, compile
    assert (ss["k1_nz"], ss["k2_nz"]) == (5, 14) and ss["k2_first_plan_s"] >= ss["k2_first_build_s"] > 0
    assert ss["k2_cost_gap"] < 1e-5 and ss["k2_ipopt_over_cold"] > 0 and ss["k2_compiler_peak_mb"] >= 0
    rb = res["robots"]  # the urdf model's planar arm (UR5 and Panda only with --robots-all)
    assert rb["planar2_nz"] == 14 and rb["planar2_first_plan_s"] >= rb["planar2_first_build_s"] > 0
    assert rb["planar2_cost_gap"] < 1e-6 and rb["planar2_ipopt_over_cold"] > 0 and rb["planar2_libraries_mb"] > 0
    assert rb["planar2_method"] == "riccati_ipm" and rb["planar2_own_method_targets"].endswith("/10")
    assert "planar2_tiered_first_plan_s" not in rb  # the planner's first plan: not with --tiny
    # fatrop on the problem written in Opti (its RK4 on the full P, not our congruent step: the
    # optimum differs by the discretisation, 2e-5 relative at N = 60)
    assert rb["planar2_fatrop_status"] == "0" and rb["planar2_fatrop_cost_gap"] < 1e-3
    assert rb["planar2_fatrop_over_cold"] > 0
    pf = res["platform"]  # the machine's own stalls (a spinning process per core)
    assert pf["cores_watched"] >= 1 and pf["stalls"] >= 0 and "sched_rt_runtime_us" in pf
    assert 0 <= pf["stalled_fraction"] < 1 and (pf["stall_ms"] is None or pf["stall_ms"]["min"] > 5)
    assert "fifo_refused" in pf or 0 <= pf["fifo_stalled_fraction"] < 1
    assert "arm_plan:" in r.stdout and "written:" in r.stdout  # the table


def test_the_opti_baseline_with_the_upper_triangle_of_p_solves_the_full_ones_problem():
    """bench.baselines' Opti transcription with P's upper triangle as variables (storage 'vech')
    has n (n + 1) / 2 covariance variables a stage instead of n^2, and Ipopt reaches the same
    optimum with it as with the full P and as our own solver (the arm, N = 8)."""
    import pytest

    from sooc_ros.bench.baselines import OptiBaseline
    from sooc_ros.core import Solver
    from sooc_ros.models.tasks import load_task

    spec = load_task("arm_reaching.yaml", {"N": 8, "q_var": 1e4})
    pb, n, m = spec.problem, spec.problem.system.n, spec.problem.system.m
    ours = Solver(pb, **{**spec.solver, "codegen": False}).solve()
    assert ours.success
    for storage, per_stage in (("full", n + n * n), ("vech", n + n * (n + 1) // 2)):
        b = OptiBaseline(pb, "ipopt", ipopt_options=spec.solver.get("ipopt", {}), storage=storage)
        assert b.opti.nx == (pb.N + 1) * per_stage + pb.N * m
        got = b.solve()
        assert got.success and abs(got.cost - ours.cost) <= 1e-6 * abs(ours.cost), (storage, got)
    with pytest.raises(ValueError, match="storage must be one of"):
        OptiBaseline(pb, "ipopt", storage="lower")
