"""The nodes' worker threads: the latest-wins request policy, the worker that takes its own
subscription's messages, and the intake thread that takes a subscription's messages for another
(neither with an executor), on subscriptions of the node's own that its executor does not wait on
(OwnSubscriptions)."""
from __future__ import annotations

import threading
import time
from contextlib import ExitStack
from typing import Callable, Optional


class LatestWins:
    """Runs one job at a time on a worker thread; a job submitted while another waits replaces it
    and the replaced one is handed to on_dropped (the nodes' "superseded" policy)."""

    def __init__(self, name: str, run: Callable, on_dropped: Callable, setup: Optional[Callable] = None) -> None:
        self._run, self._on_dropped, self._setup = run, on_dropped, setup
        self._cv = threading.Condition()
        self._pending = None
        self.running = True
        self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self.thread.start()

    def submit(self, job) -> None:
        with self._cv:
            dropped, self._pending = self._pending, job
            self._cv.notify()
        if dropped is not None:
            self._on_dropped(dropped)

    @property
    def pending(self):
        return self._pending

    def _loop(self) -> None:
        if self._setup is not None:
            self._setup()
        while True:
            with self._cv:
                while self.running and self._pending is None:
                    self._cv.wait()
                if not self.running:
                    return
                job, self._pending = self._pending, None
            self._run(job)

    def close(self, timeout: float = 0.5) -> bool:
        """Stop taking jobs; give the one running up to timeout (s) to end. True if the worker ended."""
        with self._cv:
            self.running = False
            self._cv.notify_all()
        self.thread.join(timeout)
        return not self.thread.is_alive()


def wait_on(context, subscriptions, guards, timeout: float) -> None:
    """Block until one of the subscriptions has a message, a guard condition is triggered or
    timeout (s) has passed: rcl's wait set, without an executor (GIL released while waiting)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    with ExitStack() as stack:
        for e in (*subscriptions, *guards):
            stack.enter_context(e.handle)
        stack.enter_context(context.handle)
        ws = _rclpy.WaitSet(len(subscriptions), len(guards), 0, 0, 0, 0, context.handle)
        ws.clear_entities()
        for sub in subscriptions:
            ws.add_subscription(sub.handle)
        for gc in guards:
            ws.add_guard_condition(gc.handle)
        ws.wait(int(timeout * 1e9))


def _shutting_down(running: bool) -> bool:
    """After a take or wait that raised: True if the worker is stopping (its thread ends), else
    False after a short pause (the error was a take racing something else; the loop goes on)."""
    if not running:
        return True
    time.sleep(0.01)
    return False


def take(sub, raw: bool = False) -> Optional[tuple]:
    """(message, message info) of the oldest message waiting in a subscription no executor
    spins, or None if none waits; raw: the serialized bytes instead of the message."""
    with sub.handle:
        return sub.handle.take_message(sub.msg_type, raw)


class TakingWorker(LatestWins):
    """LatestWins whose jobs also come straight from one subscription: its thread waits on a wait
    set of that subscription (made by ``io_node``, an OwnSubscriptions: no executor waits on it) and a guard condition
    that submit() triggers, takes every waiting message and runs the newest one's job (``to_job(msg)``;
    None: not a job), the older ones going to on_dropped. A message reaches its job without an
    executor callback or a hand-over between threads: over DDS on 2 cores each of those cost about
    1 ms of a 20 ms re-planning period.

    spin (s): after a job the thread polls for the next message this long before it sleeps, so
    its core stays busy: on these 2-core VMs a solve that starts on a core that has just slept
    runs about 1.5x slower (the arm's re-plans: 1.65-1.85 against 1.04-1.16 ms per Newton step),
    and with spin 0.03 `sooc demo --replan` missed 20-30 % fewer deadlines. It costs that core.

    idle: called on the thread whenever no job is waiting: after a job, on wake(), and at least
    every 0.1 s while the thread sleeps. It returns True if it did some work (the messages are then
    looked at again before it is called next), False if it had none; it must be quick then: while
    spinning it is called at every poll. Idle work that can stop early asks job_waiting().

    listen False: the subscription is made only when listen() is called (by the thread itself, so
    its wait set never races the creation): a node that does not need the topic yet does not
    subscribe to it."""

    def __init__(self, name: str, run: Callable, on_dropped: Callable, io_node, msg_type, topic: str,
                 qos, to_job: Callable, setup: Optional[Callable] = None, spin: float = 0.0,
                 idle: Optional[Callable] = None, listen: bool = True) -> None:
        self._io, self._to_job, self.spin, self._idle = io_node, to_job, float(spin), idle
        self._subscription = (msg_type, topic, qos)
        self._sub = None
        self._listen = bool(listen)
        if self._listen:
            self._sub = io_node.create_subscription(msg_type, topic, lambda _: None, qos)
        self._wake = io_node.create_guard_condition(lambda: None)
        super().__init__(name, run, on_dropped, setup)

    def listen(self) -> None:
        """Subscribe (once), from the worker's thread."""
        self._listen = True
        self._wake.trigger()

    def submit(self, job) -> None:
        super().submit(job)
        self._wake.trigger()

    def wake(self) -> None:
        """Have the thread look at its messages and call idle, without a job."""
        self._wake.trigger()

    def job_waiting(self) -> bool:
        """Whether a job waits (the subscription's messages taken first): idle work that can stop
        calls it, on the worker's thread only, to yield at once to a job that has come."""
        self._take()
        return self._pending is not None

    def _take(self) -> None:
        """Every waiting message; the newest job becomes the pending one (latest wins)."""
        if self._sub is None:
            if not self._listen:
                return
            msg_type, topic, qos = self._subscription
            self._sub = self._io.create_subscription(msg_type, topic, lambda _: None, qos)
        while True:
            got = take(self._sub)
            if got is None:
                return
            job = self._to_job(got[0])
            if job is not None:
                with self._cv:
                    dropped, self._pending = self._pending, job
                if dropped is not None:
                    self._on_dropped(dropped)

    def _loop(self) -> None:
        if self._setup is not None:
            self._setup()
        spin_until = 0.0
        while self.running:
            try:
                self._take()
                with self._cv:
                    job, self._pending = self._pending, None
                if job is None:  # a poll while spinning (the core stays busy), else a sleep
                    if self._idle is not None and self._idle():
                        continue
                    wait_on(self._io.context, [self._sub] if self._sub is not None else [], [self._wake],
                            0.0 if time.perf_counter() < spin_until else 0.1)
                    continue
            except Exception:  # noqa: BLE001 - a take racing the node's shutdown
                if _shutting_down(self.running):
                    return
                continue
            self._run(job)
            spin_until = time.perf_counter() + self.spin

    def close(self, timeout: float = 0.5) -> bool:
        self.running = False  # before the wake-up, which the waiting thread must see it after
        self._wake.trigger()
        return super().close(timeout)


class Intake:
    """A thread that takes one subscription's messages as they come and hands each to
    on_message(msg), in order: a wait set of its own on a subscription of ``io_node`` (OwnSubscriptions: no executor waits on it)
    instead of an executor callback, whose wait-set rebuild and dispatch on 2 cores delayed a
    request's hand-over to the solver by about half a millisecond. on_message must be quick (it
    runs between two takes) and report its own errors; one it raises goes to on_error and the
    thread goes on."""

    def __init__(self, name: str, io_node, msg_type, topic: str, qos, on_message: Callable,
                 on_error: Callable[[Exception], None]) -> None:
        self._io, self._on_message, self._on_error = io_node, on_message, on_error
        self._sub = io_node.create_subscription(msg_type, topic, lambda _: None, qos)
        self._wake = io_node.create_guard_condition(lambda: None)
        self.running = True
        self.thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self.thread.start()

    def _loop(self) -> None:
        while self.running:
            try:
                got = take(self._sub)
                if got is None:
                    wait_on(self._io.context, [self._sub], [self._wake], 0.1)
                    continue
            except Exception:  # noqa: BLE001 - a take racing the node's shutdown
                if _shutting_down(self.running):
                    return
                continue
            try:
                self._on_message(got[0])
            except Exception as exc:  # noqa: BLE001 - one bad message must not end the intake
                self._on_error(exc)

    def close(self, timeout: float = 0.5) -> bool:
        """Stop taking; True if the thread ended."""
        self.running = False
        self._wake.trigger()
        self.thread.join(timeout)
        return not self.thread.is_alive()


class OwnSubscriptions:
    """Subscriptions of ``owner``'s own rcl node (`ros2 node info` lists them under it) that no
    executor waits on: a worker thread takes their messages itself (wait_on, take), without an
    executor's callback or a hand-over between threads. They are made as rclpy's
    Node.create_subscription makes them, but not registered with the node's entities, so the
    executor that spins the node never takes from them; guard conditions likewise. The interface
    is the part of a node's the workers use (create_subscription, destroy_subscription,
    create_guard_condition, context); destroy() ends them all, before the owner's destroy_node."""

    def __init__(self, owner) -> None:
        self.owner, self.context = owner, owner.context
        self._subs: list = []
        self._guards: list = []
        self._lock = threading.Lock()

    def create_subscription(self, msg_type, topic: str, callback: Callable, qos, raw: bool = False):
        from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
        from rclpy.event_handler import SubscriptionEventCallbacks
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
        from rclpy.qos import QoSProfile
        from rclpy.subscription import Subscription
        from rclpy.type_support import check_is_valid_msg_type

        check_is_valid_msg_type(msg_type)
        qos = QoSProfile(depth=qos) if isinstance(qos, int) else qos
        with self.owner.handle:  # the owner's remaps apply to the name, as to any of its subscriptions
            impl = _rclpy.Subscription(self.owner.handle, msg_type, topic, qos.get_c_qos_profile())
        sub = Subscription(impl, msg_type, topic, callback, MutuallyExclusiveCallbackGroup(), qos, raw,
                           event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        with self._lock:
            self._subs.append(sub)
        return sub

    def destroy_subscription(self, sub) -> bool:
        with self._lock:
            if sub not in self._subs:
                return False
            self._subs.remove(sub)
        sub.destroy()
        return True

    def create_guard_condition(self, callback: Callable):
        from rclpy.guard_condition import GuardCondition

        gc = GuardCondition(callback, None, context=self.context)
        with self._lock:
            self._guards.append(gc)
        return gc

    def destroy(self) -> None:
        with self._lock:
            subs, guards, self._subs, self._guards = self._subs, self._guards, [], []
        for e in (*subs, *guards):
            e.destroy()
