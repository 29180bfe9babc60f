"""Small rclpy helpers shared by the nodes: --help handling, spinning, parameter descriptors."""
from __future__ import annotations

import argparse
import sys
from typing import Callable, Optional

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)


def parse_cli(prog: str, description: str, argv: Optional[list] = None) -> list:
    """Handle --help for the non-ROS part of argv; return the full argv for rclpy.init."""
    argv = list(sys.argv if argv is None else argv)
    try:
        from rclpy.utilities import remove_ros_args

        plain = remove_ros_args(args=argv)[1:]
    except Exception:  # noqa: BLE001 - rclpy missing: plain argparse is still useful for --help
        plain = argv[1:]
    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog="ROS arguments go after --ros-args, e.g. --ros-args --params-file "
               "config/planner.yaml -r __ns:=/arm1")
    parser.parse_known_args(plain)
    return argv


def descriptor(description: str, kind: int, lo=None, hi=None, read_only: bool = False,
               step=None) -> ParameterDescriptor:
    d = ParameterDescriptor(description=description, type=kind, read_only=read_only)
    if lo is not None and kind == ParameterType.PARAMETER_DOUBLE:
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                     step=float(step or 0.0))]
    if lo is not None and kind == ParameterType.PARAMETER_INTEGER:
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=int(step or 1))]
    return d


def spin_node(make_node: Callable, argv: list) -> int:
    """Init, spin until SIGINT/SIGTERM, then close and destroy the node and shut down cleanly.

    rclpy's own signal handlers (SIGINT and SIGTERM) wake the executor from its wait; a Python
    handler would only run once the blocking wait returned, which for a node without timers is never.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=argv)
    node = None
    executor = SingleThreadedExecutor()  # nodes solve on their own worker threads
    try:
        node = make_node()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close:
                close()
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - the context may already be shut down
                pass
        executor.shutdown(timeout_sec=0.5)
        rclpy.try_shutdown()
    return 0
