"""recorder_node (node name sooc_recorder): records topics into a bag in rosbag2's layout (a folder with
NAME_0.mcap and metadata.yaml, or one .mcap).

Topics are subscribed as their publishers appear (type and QoS taken from the graph, as rosbag2
does: reliable and transient local only if every publisher offers it). A publisher that appears
later and that subscription cannot receive (best effort after reliable, volatile after transient
local) makes the recorder re-subscribe with the weaker profile, with a WARN log and status; the
channel's offered_qos_profiles metadata stays the one written when the topic was first seen.

Messages are taken raw (the CDR bytes are stored untouched) from the node's own subscriptions that its
executor does not wait on (workers.OwnSubscriptions): one thread waits on a wait set of those subscriptions and takes
every waiting message straight from them (the executor's per-callback overhead would cap the rate
at a few thousand messages per second). It sleeps while nothing arrives: polling every 0.5 ms, as
it once did, slowed a planner's solves on the same 2 cores by 1.3-1.6x.
Guarantee: every received message is written once; after SIGKILL everything up to the last
completed chunk is on disk (a chunk completes when it reaches chunk_size bytes or flush_interval
seconds have passed), and `sooc bag repair` rebuilds the summary. SIGINT / SIGTERM close the file
cleanly.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from typing import Optional

from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import ParameterType as PT
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..bag.qos import offered_qos_yaml
from ..bag.writer import BagWriter
from . import conversions as C
from .cli import parse_cli
from .params import declare_parameters
from .spin import spin_node
from .workers import OwnSubscriptions, take, wait_on
from .qos import qos_latched
from .. import contract as T

NODE_NAME = "sooc_recorder"
DEFAULT_TOPICS = [t for t in T.TOPICS if t != T.RECORDER_STATUS]  # the whole contract
PARAMETERS = {
    "output": ("out/run", PT.PARAMETER_STRING, "the bag to write: a rosbag2 folder (NAME/NAME_0.mcap, "
               "NAME/metadata.yaml), or NAME.mcap for one file (a previous bag there is replaced)", None, None),
    "topics": (DEFAULT_TOPICS, PT.PARAMETER_STRING_ARRAY, "topics to record (relative names resolve "
               "in the node's namespace)", None, None),
    "chunk_size": (262144, PT.PARAMETER_INTEGER, "chunk size (bytes) before compression", 1024, 1 << 30),
    "flush_interval": (0.5, PT.PARAMETER_DOUBLE, "complete the open chunk at least this often (s)", 0.01, 3600.0),
    "compression": ("zstd", PT.PARAMETER_STRING, "zstd, lz4 or none", None, None),
    "discovery_period": (0.1, PT.PARAMETER_DOUBLE, "how often to look for new publishers (s)", 0.01, 10.0),
    "status_period": (1.0, PT.PARAMETER_DOUBLE, "how often recorder/status reports the messages written (s)",
                      0.01, 60.0),
}


def get_message(type_name: str):
    """The rclpy message class of 'pkg/msg/Type'."""
    import importlib

    pkg, sub, name = type_name.split("/")
    return getattr(importlib.import_module(f"{pkg}.{sub}"), name)


def subscription_qos(publishers) -> QoSProfile:
    """Compatible with every publisher: transient local only if all offer it, reliable likewise.

    KEEP_ALL: a reliable reader acknowledges only what it has stored, so a fast burst is held
    back by flow control instead of being overwritten in a bounded reader history."""
    durable = bool(publishers) and all(p.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                       for p in publishers)
    reliable = all(p.qos_profile.reliability == ReliabilityPolicy.RELIABLE for p in publishers)
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=1000,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE)


RETIRE_AFTER = 2.0  # s a replaced subscription keeps taking (the new one matches meanwhile)
# s between QoS checks of topics already recorded: a graph query per topic per discovery period
# (0.01 s, 300 topics) took enough of the GIL that the taking thread fell 1,000 messages behind
ADAPT_PERIOD = 0.5


class _Recording:
    """One recorded topic: its subscriptions (more than one only while one is being replaced)
    and the keys of the last messages written, so a message two of them deliver is written once."""

    KEEP = 4096

    def __init__(self, type_name: str, msg_class, qos: QoSProfile) -> None:
        self.type_name, self.msg_class, self.qos = type_name, msg_class, qos
        self.subs: list = []
        self.retire_at: Optional[float] = None
        self._keys: set = set()
        self._order: deque = deque()

    def seen(self, info: dict, size: int) -> bool:
        """True if this message was written already; otherwise remember it."""
        seq = info.get("publication_sequence_number")
        if seq is None:  # the middleware gives no sequence numbers: no duplicates to recognise
            return False
        key = (info.get("source_timestamp"), seq, size)
        if key in self._keys:
            return True
        self._keys.add(key)
        self._order.append(key)
        if len(self._order) > self.KEEP:
            self._keys.discard(self._order.popleft())
        return False


class RecorderNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        declare_parameters(self, PARAMETERS, {"compression": ("zstd", "lz4", "none")})
        self.pub_status = self.create_publisher(DiagnosticStatus, T.RECORDER_STATUS, qos_latched(10))
        self.writer: Optional[BagWriter] = None
        try:
            self.failed: Optional[str] = None
            self._subs = {}
            self._type_warned: set = set()
            self._next_adapt = 0.0
            self._lock = threading.Lock()
            self._io = OwnSubscriptions(self)
            self._wake = self._io.create_guard_condition(lambda: None)  # new subscriptions, stop
            self._wanted = [self.resolve_topic_name(t) for t in self.get_parameter("topics").value]
            try:
                self.writer = BagWriter(self.get_parameter("output").value,
                                        chunk_size=int(self.get_parameter("chunk_size").value),
                                        compression=self.get_parameter("compression").value)
            except (OSError, ValueError) as exc:
                self._fail(f"cannot open {self.get_parameter('output').value!r} for writing: {exc}")
            self.create_timer(float(self.get_parameter("discovery_period").value), self._discover)
            self.create_timer(float(self.get_parameter("flush_interval").value), self._flush)
            self.create_timer(float(self.get_parameter("status_period").value), self._report)
            self._discover()
            self._status("OK" if self.failed is None else "ERROR", self.failed or "recording")
            self._stop = threading.Event()
            self._taker = threading.Thread(target=self._take_loop, name="sooc_recorder_io", daemon=True)
            self._taker.start()
            if self.failed is None:  # a start-up line: users (and the shutdown test) see it is up
                self.get_logger().info(f"writing {self.writer.path}; recording {len(self._wanted)} topics "
                                       "as their publishers appear")
        except BaseException:  # a stop while it is made (spin._construct raises in __init__)
            if getattr(self, "_stop", None) is not None:
                self._stop.set()
            if self.writer is not None and not self.writer.closed:
                with self._lock:  # the taking thread may be writing
                    self.writer.close()  # a whole, readable bag, not one without its summary
            raise

    def _status(self, level: str, message: str) -> None:
        values = {"output": self.get_parameter("output").value,
                  "messages": self.writer.count if self.writer else 0,
                  "bytes": self.writer.bytes if self.writer else 0,
                  "topics": len(self.subscribed_topics)}
        self.pub_status.publish(C.diagnostic(f"{self.get_name()}: bag", level, message, values))

    def _report(self) -> None:
        if self.failed is None:
            self._status("OK", "recording")

    def _fail(self, message: str) -> None:
        self.failed = message
        self.get_logger().error(message)
        self._status("ERROR", message)

    def _discover(self) -> None:
        if self.writer is None or self.failed:
            return
        types = dict(self.get_topic_names_and_types())
        now = time.monotonic()
        adapt = now >= self._next_adapt  # QoS checks of recorded topics: at most every ADAPT_PERIOD
        if adapt:
            self._next_adapt = now + ADAPT_PERIOD
        for topic in self._wanted:
            if topic not in types or self._subs.get(topic, 0) is None:
                continue
            rec = self._subs.get(topic)
            if rec is not None and not adapt:
                continue
            pubs = self.get_publishers_info_by_topic(topic)
            if not pubs:
                continue
            if rec is not None:
                if len(types[topic]) > 1 and topic not in self._type_warned:
                    self._type_warned.add(topic)
                    msg = (f"{topic} has publishers of several types {types[topic]}: recording only "
                           f"{rec.type_name}; the others' messages are not recorded")
                    self.get_logger().warning(msg)
                    self._status("WARN", msg)
                same = [p for p in pubs if p.topic_type == rec.type_name]
                if same:
                    self._adapt(topic, rec, same)
                continue
            type_name = types[topic][0]
            pubs = [p for p in pubs if p.topic_type == type_name] or pubs
            try:
                msg_class = get_message(type_name)
                with self._lock:  # the taking thread writes into the same chunk under this lock
                    self.writer.add_topic(topic, type_name, offered_qos_yaml([p.qos_profile for p in pubs]))
            except (ValueError, AttributeError, ImportError) as exc:
                self.get_logger().warning(f"cannot record {topic} ({type_name}): {exc}")
                self._subs[topic] = None
                continue
            qos = subscription_qos(pubs)
            rec = _Recording(type_name, msg_class, qos)
            rec.subs.append(self._io.create_subscription(msg_class, topic, lambda _: None, qos, raw=True))
            with self._lock:
                self._subs[topic] = rec
            self._wake.trigger()
            self.get_logger().info(f"recording {topic} [{type_name}]")

    def _adapt(self, topic: str, rec: "_Recording", pubs) -> None:
        """Re-subscribe with a more permissive profile when a publisher appears that the current
        subscription cannot receive (best effort after reliable, volatile after transient local).
        The old subscription is kept for RETIRE_AFTER s so nothing in flight is lost; messages both
        deliver are written once (same source timestamp and sequence number)."""
        now = time.monotonic()
        need = subscription_qos(pubs)
        weaker_r = rec.qos.reliability == ReliabilityPolicy.RELIABLE and need.reliability != ReliabilityPolicy.RELIABLE
        weaker_d = (rec.qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
                    and need.durability != DurabilityPolicy.TRANSIENT_LOCAL)
        if not (weaker_r or weaker_d):
            return
        qos = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=rec.qos.depth,
                         reliability=ReliabilityPolicy.BEST_EFFORT if weaker_r else rec.qos.reliability,
                         durability=DurabilityPolicy.VOLATILE if weaker_d else rec.qos.durability)
        sub = self._io.create_subscription(rec.msg_class, topic, lambda _: None, qos, raw=True)
        with self._lock:
            rec.subs.append(sub)
            rec.qos, rec.retire_at = qos, now + RETIRE_AFTER
        self._wake.trigger()
        what = []
        if weaker_r:
            what.append("best effort (a publisher offers only best effort; messages lost on the "
                        "network are not resent)")
        if weaker_d:
            what.append("volatile (a publisher is volatile; later publishers' messages sent before "
                        "the recorder saw them are not replayed)")
        msg = f"{topic}: recording from now on as " + " and ".join(what)
        self.get_logger().warning(msg)
        self._status("WARN", msg)

    BATCH = 256  # messages taken before they are written under one hold of the lock

    def _drain_one(self, topic: str, rec: "_Recording", sub) -> int:
        n = 0
        while True:
            batch = []
            while len(batch) < self.BATCH:
                got = take(sub, raw=True)
                if got is None:
                    break
                batch.append((got[0], got[1], time.time_ns()))  # as rosbag2: log_time = receive time
            n += len(batch)
            if batch and self.writer is not None and not self.failed:
                with self._lock:
                    try:
                        for data, info, received in batch:
                            if not rec.seen(info, len(data)):  # (the same message through a
                                # subscription being replaced is written once); publish_time =
                                # the sender's timestamp
                                self.writer.write(topic, data, received, info.get("source_timestamp"))
                    except OSError as exc:  # e.g. ENOSPC: stop writing, keep the node up, say why
                        self._fail(f"writing {self.writer.path} failed: {exc}")
            if len(batch) < self.BATCH:
                return n

    def _drain(self) -> int:
        """Take and write every message waiting in the subscriptions; returns how many."""
        n = 0
        with self._lock:
            subs = [(t, r, s) for t, r in self._subs.items() if r is not None for s in r.subs]
        for topic, rec, sub in subs:
            n += self._drain_one(topic, rec, sub)
        for topic, rec, _ in subs:  # replaced subscriptions end here, on the thread that takes
            if rec.retire_at is not None and time.monotonic() >= rec.retire_at:
                with self._lock:
                    old, rec.subs, rec.retire_at = rec.subs[:-1], rec.subs[-1:], None
                for sub in old:
                    n += self._drain_one(topic, rec, sub)
                    self._io.destroy_subscription(sub)
        return n

    def _wait(self, timeout: float) -> None:
        """Until a subscription has a message, a new one is made (the guard condition) or timeout
        (s) has passed (a replaced subscription is retired on this thread, in _drain)."""
        with self._lock:
            subs = [s for r in self._subs.values() if r is not None for s in r.subs]
        wait_on(self.context, subs, [self._wake], timeout)

    def _take_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if self._drain() == 0:
                    self._wait(0.1)
            except Exception as exc:  # noqa: BLE001 - e.g. shutdown racing a take
                if not self._stop.is_set():
                    self.get_logger().error(f"recording loop: {exc}")
                    time.sleep(0.01)

    def _flush(self) -> None:
        if self.writer is not None and not self.failed:
            with self._lock:
                try:
                    self.writer.flush()
                except OSError as exc:
                    self._fail(f"writing {self.writer.path} failed: {exc}")

    @property
    def subscribed_topics(self) -> list:
        return [t for t, r in self._subs.items() if r is not None]

    def close(self) -> None:
        self._stop.set()
        self._wake.trigger()
        self._taker.join(timeout=2.0)
        try:
            self._drain()  # what DDS already delivered is "received": write it too
        except Exception:  # noqa: BLE001
            pass
        self._io.destroy()
        # under the writing lock: a taking thread that has not stopped yet (the join above timed
        # out under load) must not write into the file while its summary is written
        with self._lock:
            if self.writer is not None and not self.writer.closed:
                try:
                    self.writer.close()
                    self.get_logger().info(f"closed {self.writer.path} ({self.writer.count} messages)")
                except OSError as exc:
                    self.get_logger().error(f"closing {self.writer.path} failed: {exc}")


def main(argv=None) -> int:
    argv = parse_cli("recorder_node", "Records SOOC planner / simulator topics into a bag "
                     "(rosbag2's layout: a folder with metadata.yaml, or one .mcap).", argv,
                     example="-p output:=out/run -r __ns:=/arm1")
    return spin_node(RecorderNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())
