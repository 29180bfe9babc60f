"""Running a node: construction that a signal can interrupt, spinning until SIGINT / SIGTERM, a
clean exit."""
from __future__ import annotations

import os
import sys
from typing import Callable


class _Stopped(BaseException):
    """SIGINT / SIGTERM while the node is being made (not an Exception: nothing catches it)."""


def _construct(make_node: Callable, stop):
    """make_node(), or None when SIGINT / SIGTERM came first: until it returns, a signal raises
    in the main thread, so a model's slow Python code (a factory that takes 30 s) does not hold
    the stop (code inside one long C call is left when that call returns)."""
    import signal

    made = [False]  # once set, a signal only sets stop (restoring the handlers cannot be interrupted)

    def raise_stop(*_):
        stop.set()
        if not made[0]:
            raise _Stopped()

    previous = {}
    try:
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, raise_stop)
        node = make_node()
        made[0] = True
        return node
    except _Stopped:
        return None
    finally:
        made[0] = True
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def spin_node(make_node: Callable, argv: list, poll: float = 0.1) -> int:
    """Init, spin until SIGINT/SIGTERM, then close and destroy the node and shut down cleanly.
    poll (s): how often the main thread leaves the executor's wait to look for a signal.

    The signals are ours, not rclpy's: rclpy's handler shuts the context down and triggers a guard
    condition from its own thread, and that wake-up is sometimes lost (under CPU load the simulator
    waited forever after SIGTERM in 3 of 140 runs: main thread in rcl_wait, rclpy's signal thread
    already back at its semaphore).
    A Python handler only runs in the main thread between bytecodes, so the executor waits at most
    `poll` seconds at a time; shutdown is then a flag check, whatever the middleware does.
    """
    import signal
    import threading

    import rclpy
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    try:
        from rclpy._rclpy_pybind11 import RCLError
    except ImportError:  # pragma: no cover - other rclpy builds
        RCLError = RuntimeError
    prog = os.path.basename(argv[0]) if argv else "node"
    stop = threading.Event()
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except RCLError as exc:  # e.g. a params file that does not parse
        print(f"{prog}: error: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 2
    node = None

    def on_signal(*_):
        stop.set()
        interrupt = getattr(node, "interrupt", None)  # a managed node's configure waiting for a build
        if interrupt is not None:
            interrupt()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    executor = SingleThreadedExecutor()  # nodes solve on their own worker threads
    try:
        try:
            node = _construct(make_node, stop)
        except (ValueError, ParameterException) as exc:  # a bad parameter: one line, exit 2
            print(f"{prog}: error: {exc}", file=sys.stderr)
            return 2
        if node is None:  # stopped while the node was being made (a model's slow code)
            from ..core.codegen import abort_compiles

            abort_compiles()
            rclpy.try_shutdown()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)  # a half-made node and its threads: nothing to close cleanly
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            executor.spin_once(timeout_sec=poll)
    except ExternalShutdownException:  # the context was shut down by other code
        pass
    finally:
        ended = True
        from ..core.codegen import Background

        Background.refuse()  # a compile the stopping node is finishing starts no detached one
        if node is not None:
            close = getattr(node, "close", None)
            if close:
                ended = close() is not False
            try:
                node.destroy_node()
            except Exception:  # noqa: BLE001 - the context may already be shut down
                pass
        executor.shutdown(timeout_sec=0.5)
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if not ended:
            # a worker still inside a build or a batch: interpreter teardown would destroy the C++
            # state it uses under it (the planner aborted with "terminate called" when stopped
            # mid-build); node, files and middleware are closed, so end here
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
    return 0
