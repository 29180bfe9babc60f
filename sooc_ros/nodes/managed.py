"""Managed (lifecycle) nodes, as nav2's servers are: what a node serves is made on configure and
unmade on cleanup; its publishers publish, and its requests are taken, only while it is active.

``autostart`` (read-only, default true) configures and activates the node at start, as nav2's
lifecycle manager does with its own ``autostart``: the plain start works as before. With
``autostart: false`` the node waits, unconfigured, for ``ros2 lifecycle set <node> configure`` and
then ``activate``; ``deactivate`` stops serving, ``cleanup`` frees what configure made,
``shutdown`` ends it (finalized).
"""
from __future__ import annotations

import threading
from typing import Callable, Optional

from rcl_interfaces.msg import ParameterDescriptor, ParameterType
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

__all__ = ["ManagedNode", "AUTOSTART"]

AUTOSTART = ("autostart", True, "configure and activate at start; false: a managed node, brought "
             "up with `ros2 lifecycle set <node> configure`, then `activate`; set at start")

SUCCESS, FAILURE = TransitionCallbackReturn.SUCCESS, TransitionCallbackReturn.FAILURE


class ManagedNode(LifecycleNode):
    """A lifecycle node whose subclass makes what it serves in make() and ends it in unmake(ended
    -> bool), with the publishers, subscriptions and services it makes through publisher(),
    subscription() and owned() (destroyed on cleanup). ``serving`` is True while active."""

    def __init__(self, name: str, **kwargs) -> None:
        super().__init__(name, **kwargs)
        self.declare_parameter(AUTOSTART[0], AUTOSTART[1], ParameterDescriptor(
            description=AUTOSTART[2], type=ParameterType.PARAMETER_BOOL, read_only=True))
        self.autostart = bool(self.get_parameter(AUTOSTART[0]).value)
        self.serving = False  # active: requests are taken
        self.made = False  # configured: what make() made exists
        self.interrupted = threading.Event()  # SIGINT / SIGTERM (spin.spin_node): a configure waiting stops
        self._entities: list = []  # (destroy callable) of what make() made, in order
        self._failure: Optional[BaseException] = None
        self._starting = False  # autostart's configure and activate are running

    # -- for subclasses
    def make(self) -> None:  # pragma: no cover - subclasses
        raise NotImplementedError

    def unmake(self) -> bool:
        """Stop what make() started (workers); True if everything ended."""
        return True

    def publisher(self, msg_type, topic: str, qos):
        """A lifecycle publisher (publishes only while active), destroyed on cleanup."""
        pub = self.create_lifecycle_publisher(msg_type, topic, qos)
        if self._starting:  # autostart: enabled at once (what configure's workers publish before activate is not lost)
            pub.on_activate(None)
        self._entities.append(lambda: self.destroy_lifecycle_publisher(pub))
        return pub

    def subscription(self, msg_type, topic: str, callback: Callable, qos):
        sub = self.create_subscription(msg_type, topic, callback, qos)
        self._entities.append(lambda: self.destroy_subscription(sub))
        return sub

    def owned(self, destroy: Callable[[], object]) -> None:
        """destroy() runs on cleanup (after unmake), before what was made earlier."""
        self._entities.append(destroy)

    def start(self) -> None:
        """At the end of the subclass's __init__: with autostart, configure and activate (a
        configure that fails raises its error: the node does not start)."""
        if not self.autostart:
            name = self.get_fully_qualified_name()
            self.get_logger().info(f"unconfigured (autostart false): `ros2 lifecycle set {name} configure`, "
                                   f"then `ros2 lifecycle set {name} activate`")
            return
        # serving from the start: a request that comes while configure's workers start, before
        # activate, is not refused (with autostart the node is never meant to be inactive)
        self.serving = self._starting = True
        try:
            if self.trigger_configure() != SUCCESS:
                self.serving = False
                raise self._failure or ValueError("configure failed")
            self.trigger_activate()
        finally:
            self._starting = False

    def interrupt(self) -> None:
        self.interrupted.set()

    # -- transitions
    def on_configure(self, state) -> TransitionCallbackReturn:
        self._failure = None
        try:
            self.make()
            self.made = True
        except Exception as exc:  # noqa: BLE001 - reported; the node stays unconfigured
            self._failure = exc
            self.get_logger().error(f"configure failed: {exc}")
            self._unmake()
            return FAILURE
        self.get_logger().info("configured (inactive)" if not self.autostart else "configured")
        return SUCCESS

    def on_activate(self, state) -> TransitionCallbackReturn:
        if not self.made:
            return FAILURE
        result = super().on_activate(state)  # the lifecycle publishers
        self.serving = result == SUCCESS
        if not self.autostart:
            self.get_logger().info("active: serving")
        return result

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.serving = False
        self.get_logger().info("inactive: requests are refused until activated")
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.serving = False
        if not self._unmake():
            self.get_logger().error("cleanup: a worker (a solve or a batch) has not ended; try again")
            return FAILURE
        self.get_logger().info("cleaned up (unconfigured)")
        return SUCCESS

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self.serving = False
        self._unmake()
        return SUCCESS

    def on_error(self, state) -> TransitionCallbackReturn:
        self.serving = False
        self._unmake()
        return SUCCESS

    def _unmake(self) -> bool:
        """unmake(), then, if it ended, destroy the entities make() made; True if done."""
        if self._entities or self.made:
            if not self.unmake():
                return False
        entities, self._entities = self._entities, []
        for destroy in reversed(entities):
            try:
                destroy()
            except Exception:  # noqa: BLE001 - the context may be shutting down
                pass
        self.made = False
        return True

    def close(self) -> bool:
        """At the process's end (spin.spin_node): stop the workers; False if one is still busy."""
        self.serving = False
        return self.unmake() if self.made else True
