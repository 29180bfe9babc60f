"""Section sweep: sweep throughput on a local pool and on Ray."""
from __future__ import annotations

import tempfile
from pathlib import Path

from .common import peak_mb


def section_sweep(args) -> dict:
    """Sweep throughput: the arm at N = 60 (--tiny: its N, 8 points, no Ray) with 200 Monte Carlo
    samples per point over a q_var grid,
    after the workers started (the first 2 points per worker are excluded as start-up: process
    spawn, kernel loading), with 2 local workers, 1 local worker and 2 Ray actors (when Ray is
    installed)."""
    from ..sweep import Sweep, run

    points, N = (8, args.N) if args.tiny else (60, 60)
    tmp = Path(tempfile.mkdtemp(prefix="sooc_bench_sweep_"))
    f = tmp / "s.yaml"
    f.write_text(f"task: arm_reaching.yaml\ngrid:\n  N: [{N}]\n  q_var: {{log: [1.0, 1.0e5, {points}]}}\n"
                 "montecarlo: {samples: 200, seed: 0}\n")
    sweep = Sweep.load(f)
    out = {"points": points, "samples": 200, "N": N}

    def rate(backend, workers):
        import csv

        d = tmp / f"{backend}{workers}"
        res = run(sweep, d, backend=backend, workers=workers, progress=False)
        if res["failed"]:
            raise RuntimeError(f"sweep bench: {res['failed']} points failed")
        with (d / "results.csv").open() as fh:
            done = sorted(float(r["finished_s"]) for r in csv.DictReader(fh))
        k = 2 * workers  # start-up: each worker's first two points (spawn, kernel loading)
        steady = (len(done) - k) / (done[-1] - done[k - 1])
        return steady, res["ran"] / res["wall_s"], res["wall_s"]

    for key, backend, workers in (("local", "local", 2), ("local_1worker", "local", 1), ("ray", "ray", 2)):
        if args.tiny and backend == "ray":  # a Ray cluster's start is most of a tiny run's time
            out[f"{key}_points_per_s"] = None
            out[f"{key}_error"] = "not run with --tiny (test_sweep runs the Ray backend)"
            continue
        try:
            steady, overall, wall = rate(backend, workers)
        except Exception as exc:  # noqa: BLE001 - e.g. Ray not installed: said in the output
            out[f"{key}_points_per_s"] = None
            out[f"{key}_error"] = str(exc).splitlines()[0][:200]
            continue
        out[f"{key}_points_per_s"] = steady  # after the start-up
        out[f"{key}_with_startup_points_per_s"] = overall
        out[f"{key}_wall_s"] = wall
    if out.get("local_points_per_s") and out.get("local_1worker_points_per_s"):
        out["local_2_over_1"] = out["local_points_per_s"] / out["local_1worker_points_per_s"]
    if out.get("ray_points_per_s") and out.get("local_points_per_s"):
        out["ray_over_local"] = out["ray_points_per_s"] / out["local_points_per_s"]
    out["peak_mb"] = peak_mb()
    return out
