"""`sooc demo`, `sooc record`, `sooc replay`: the nodes over DDS."""
from __future__ import annotations

import argparse


def _demo(args: argparse.Namespace) -> int:
    from ..demo import run_demo, run_replan_demo

    args.out = args.out or ("out/demo_replan" if args.replan else "out/demo")
    args.trials = args.trials if args.trials is not None else (30 if args.replan else 100)
    if args.trials < 2:
        raise ValueError(f"--trials must be >= 2, got {args.trials}")
    return run_replan_demo(args) if args.replan else run_demo(args)


def _record(args: argparse.Namespace) -> int:
    from rclpy.parameter import Parameter

    from ..nodes.spin import spin_node
    from ..nodes.recorder import RecorderNode

    overrides = [Parameter("output", value=args.output),
                 Parameter("chunk_size", value=int(args.chunk_size)),
                 Parameter("flush_interval", value=float(args.flush_interval))]
    if args.topics:
        overrides.append(Parameter("topics", value=list(args.topics)))
    return spin_node(lambda: RecorderNode(parameter_overrides=overrides), ["sooc"])


def _replay(args: argparse.Namespace) -> int:
    from ..nodes.replay import run

    return run(args.bag, args.rate, args.topics, args.loop, args.start_paused)


def register(sub) -> None:
    """Add this area's subcommands to the `sooc` parser."""
    p = sub.add_parser("demo", help="the main job: planner, simulator and recorder over DDS, then analysis")
    p.add_argument("--qvar", type=float, default=1e4, help="variance weight q_var (default 1e4)")
    p.add_argument("--trials", type=int, help="simulated trials (default 100; with --replan 30 per q_var)")
    p.add_argument("--N", type=int, default=60, help="control intervals (default 60)")
    p.add_argument("--out", help="output folder (default out/demo, with --replan out/demo_replan)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timeout", type=float, default=240.0, help="give up after this many seconds")
    p.add_argument("--replan", action="store_true",
                   help="re-planning from measured states over DDS instead: q_var 0 and 1e4, open "
                        "loop and re-planned side by side (out/demo_replan unless --out)")
    p.add_argument("--real-time-factor", type=float, default=1.0,
                   help="with --replan: 1 paces the trials to wall-clock (honest delays), 0 waits "
                        "for each re-plan")
    p.add_argument("--planner-param", action="append", default=[], metavar="NAME=VALUE",
                   help="with --replan: a planner parameter (YAML value), e.g. replan_time_limit=0 "
                        "or solver.threads=1; repeatable")
    p.set_defaults(func=_demo)

    p = sub.add_parser("record", help="record topics into a bag, as `ros2 bag record -o OUT`")
    p.add_argument("output", help="OUT: a rosbag2 folder (OUT/OUT_0.mcap, OUT/metadata.yaml); OUT.mcap: one file")
    p.add_argument("--topics", nargs="+", help="topics (default: every planner, simulator, status topic)")
    p.add_argument("--chunk-size", type=int, default=262144)
    p.add_argument("--flush-interval", type=float, default=0.5)
    p.set_defaults(func=_record)

    p = sub.add_parser("replay", help="publish a recorded bag (a folder or a .mcap) like `ros2 bag play`")
    p.add_argument("bag")
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--topics", nargs="+")
    p.add_argument("--loop", action="store_true")
    p.add_argument("--start-paused", action="store_true")
    p.set_defaults(func=_replay)
