"""`sooc bench` / `make bench`: planning, Monte Carlo, node, recorder and analysis speed, one module
per section.

Each section runs in its own subprocess (so its peak memory is its own) and every figure is a
median over repeated runs with min and max. Results: a table on stdout and bench/results.json.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

from .analysis import section_analysis
from .arm_plan import section_plan
from .arm_plan_scaling import section_scaling
from .baselines import section_baselines
from .gains import section_gains
from .montecarlo import section_montecarlo
from .node import section_node
from .recorder import section_recorder
from .replan import section_replan
from .robots import _robot_point, section_robots
from .soak import section_soak
from .stalls import section_platform
from .state_scaling import _chain_point, section_state_scaling
from .sweep import section_sweep

__all__ = ["SECTIONS", "run", "add_arguments", "main", "machine"]

# the sections in the order a full run takes them
SECTIONS = {"arm_plan": section_plan, "baselines": section_baselines, "arm_plan_scaling": section_scaling, "montecarlo": section_montecarlo,
            "node": section_node, "recorder": section_recorder, "analysis": section_analysis,
            "sweep": section_sweep, "replan": section_replan, "gains": section_gains, "platform": section_platform,
            "state_scaling": section_state_scaling, "robots": section_robots, "soak": section_soak}
# sections a full run leaves out (named with --sections): the soak takes --soak-seconds of an idle machine
ON_REQUEST = ("soak",)
_INTERNAL = {"_chain_point": _chain_point,  # one state_scaling point, in a process of its own
             "_robot_point": _robot_point}  # one robot's phase (section robots)


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "system": platform.platform()}


def _fmt(v) -> str:
    if isinstance(v, dict) and "median" in v:
        return f"{v['median']:.4g} [{v['min']:.4g}, {v['max']:.4g}] x{v['runs']}"
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def run(args: argparse.Namespace) -> int:
    if args.tiny:
        args.N, args.repeats, args.baseline_repeats = 8, 2, 1
        args.samples, args.messages, args.no_codegen = 200, 500, True
    results = {"machine": machine(), "date": datetime.datetime.now().isoformat(timespec="seconds"),
               "settings": {k: getattr(args, k) for k in ("N", "repeats", "baseline_repeats", "samples",
                                                           "messages", "no_codegen", "no_baseline", "tiny")}}
    names = args.sections or [n for n in SECTIONS if n not in ON_REQUEST]
    for name in names:
        print(f"[bench] {name} ...", flush=True)
        cmd = [sys.executable, "-m", "sooc_ros.bench", "--section", name, "--N", str(args.N),
               "--repeats", str(args.repeats), "--baseline-repeats", str(args.baseline_repeats),
               "--samples", str(args.samples), "--messages", str(args.messages)]
        cmd += ["--no-codegen"] if args.no_codegen else []
        cmd += ["--no-baseline"] if args.no_baseline else []
        cmd += ["--tiny"] if args.tiny else []
        cmd += ["--robots-all"] if args.robots_all else []
        cmd += ["--robot-timeout", str(args.robot_timeout), "--soak-seconds", str(args.soak_seconds)]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            print(r.stdout[-2000:], r.stderr[-4000:], file=sys.stderr)
            raise RuntimeError(f"benchmark section {name} failed")
        results[name] = json.loads(r.stdout.strip().splitlines()[-1])
        results[name]["date"] = datetime.datetime.now().isoformat(timespec="seconds")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.sections and out.exists():  # a partial run updates its sections, keeps the others
        try:
            previous = json.loads(out.read_text())
        except (OSError, ValueError):
            previous = {}
        results = {**previous, **results}
    out.write_text(json.dumps(results, indent=2))
    print(f"\nmachine: {results['machine']['cpu']} ({results['machine']['cores']} cores), {results['date']}")
    for name in names:
        print(f"{name}:")
        for k, v in results[name].items():
            print(f"  {k:28s} {_fmt(v)}")
    print(f"\nwritten: {out}")
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="bench/results.json")
    p.add_argument("--N", type=int, default=60)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--baseline-repeats", type=int, default=2)
    p.add_argument("--samples", type=int, default=10000)
    p.add_argument("--messages", type=int, default=20000)
    p.add_argument("--no-codegen", action="store_true", help="interpreted NLP (no C compiler needed)")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--tiny", action="store_true", help="smoke-test sizes (format check, not timings)")
    p.add_argument("--sections", nargs="+", choices=list(SECTIONS))
    p.add_argument("--robots-all", action="store_true",
                   help="section robots: also the UR5 and the Panda (each stopped after --robot-timeout)")
    p.add_argument("--robot-timeout", type=float, default=900.0, help="s per robot phase (section robots)")
    p.add_argument("--soak-seconds", type=float, default=600.0,
                   help="section soak (only when named in --sections): how long the mix runs")


def main() -> int:
    p = argparse.ArgumentParser(prog="python -m sooc_ros.bench")
    add_arguments(p)
    p.add_argument("--section", choices=list(SECTIONS) + list(_INTERNAL))
    p.add_argument("--chain-k", type=int, default=1)
    p.add_argument("--chain-phase", choices=("first", "warm"), default="warm")
    p.add_argument("--robot", default="planar2.yaml")
    p.add_argument("--robot-phase", choices=("first", "tiered", "warm"), default="warm")
    args = p.parse_args()
    if args.section:
        res = {**SECTIONS, **_INTERNAL}[args.section](args)
        print(json.dumps(res))
        return 0
    return run(args)
