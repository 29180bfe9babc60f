"""`sooc replay`: publish a recorded .mcap on its topics with the recorded QoS and timing.

Pacing: at any --rate, a publisher sends at most its depth of messages before every reliable
subscriber has acknowledged them (a reader acknowledges what it has stored). Volatile topics are
republished with depth PACE_WINDOW = 3, so a subscriber of depth 10 (rclpy's usual) has room for
three more windows while it takes the last one (smaller windows lost fewer messages to a
depth-10 subscriber beside CPU-bound processes at --rate 1000; test_load.py checks that every
message arrives). An acknowledgement says stored, not taken, so a reader starved for longer than
that can still overwrite some. Transient-local topics keep their recorded depth (what
late joiners get). Each window costs one acknowledgement round trip, which bounds how fast one
topic replays. A message published more than LATE behind its time (a window waited for a periodic
heartbeat, 3 s) delays the rest by as much, so the recorded gaps between messages stay. What is
not acknowledged within 5 s is reported and the exit status is 1."""
from __future__ import annotations

import sys
import threading
import time
from typing import Optional, Sequence

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy

from ..bag.qos import replay_profile
from .pacing import AckPacer
from .recorder import get_message

NODE_NAME = "sooc_replay"
PACE_WINDOW = 3  # messages a volatile topic's publisher may have unacknowledged
LATE = 0.01  # s behind its time after which a message delays the rest of the replay
MATCH_WAIT = 2.0  # s replay waits, past its first 0.5 s, for every topic to have a subscriber


class ReplayNode(Node):
    """Publishes every message of the bag (optionally only some topics) at `rate` x real time."""

    def __init__(self, path: str, rate: float = 1.0, topics: Optional[Sequence[str]] = None,
                 loop: bool = False, start_paused: bool = False) -> None:
        super().__init__(NODE_NAME)
        if not rate > 0:
            raise ValueError(f"--rate must be > 0, got {rate}")
        from ..bag.errors import bag_file, read_summary

        self.path, self.rate, self.loop = bag_file(path), float(rate), loop
        self.topics = set(topics) if topics else None
        self._resume = threading.Event()
        if not start_paused:
            self._resume.set()
        summary = read_summary(self.path)
        self.publishers_by_channel = {}
        for cid, ch in summary.channels.items():
            if self.topics is not None and ch.topic not in self.topics:
                continue
            schema = summary.schemas[ch.schema_id]
            msg_class = get_message(schema.name)
            qos = replay_profile(ch.metadata.get("offered_qos_profiles", ""))
            if qos.durability == DurabilityPolicy.VOLATILE:
                qos.depth = PACE_WINDOW  # the pacing window: see the module docstring
            self.publishers_by_channel[cid] = self.create_publisher(msg_class, ch.topic, qos)
        if self.topics is not None:
            missing = self.topics - {p.topic_name for p in self.publishers_by_channel.values()}
            if missing:
                raise ValueError(f"topics not in {path}: {sorted(missing)}")
        from std_srvs.srv import Trigger

        self.create_service(Trigger, "~/resume", self._on_resume)
        self.published = 0
        # a keep-last writer overwrites what is not yet acknowledged, and a reader gets at most its
        # depth at once: after depth messages on a publisher, wait for every reliable subscriber
        self.acks = AckPacer(timeout=5.0)
        self.done = threading.Event()

    def _on_resume(self, request, response):
        self._resume.set()
        response.success, response.message = True, "playing"
        return response

    def resume(self) -> None:
        self._resume.set()

    def play(self, delay: float = 0.5) -> int:
        """Blocking: wait for resume, then publish with the recorded relative timing."""
        from mcap.reader import make_reader

        time.sleep(delay)  # let subscribers match the new publishers
        end, late = time.monotonic() + MATCH_WAIT, False  # (discovery is slower on a busy machine)
        while time.monotonic() < end and any(p.get_subscription_count() == 0
                                             for p in self.publishers_by_channel.values()):
            late = True
            time.sleep(0.05)
        if late:  # a writer's match comes before its reader's: give the readers' side the same time
            time.sleep(delay)
        self._resume.wait()
        from ..bag.errors import reading

        while True:
            with reading(self.path, "reading messages"), open(self.path, "rb") as f:
                first, wall0 = None, time.monotonic()
                messages = make_reader(f, validate_crcs=True).iter_messages(log_time_order=True)
                for _, channel, message in messages:
                    pub = self.publishers_by_channel.get(channel.id)
                    if pub is None:
                        continue
                    if first is None:
                        first = message.log_time
                    due = wall0 + (message.log_time - first) * 1e-9 / self.rate
                    wait = due - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    pub.publish(message.data)
                    self.published += 1
                    self.acks.published(pub)
                    late = time.monotonic() - due
                    if late > LATE:  # a wait for acknowledgements (or a slow publish) delays the
                        wall0 += late  # rest: the recorded gaps stay
            if not self.loop:
                break
        self.acks.flush()
        self.done.set()
        return self.published


def run(path: str, rate: float, topics, loop: bool, start_paused: bool) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from ..bag.errors import read_summary

    read_summary(path)  # a bad file is one line before any ROS set-up
    rclpy.init()
    try:
        node = ReplayNode(path, rate, topics, loop, start_paused)
    except Exception:
        rclpy.try_shutdown()
        raise
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spin = threading.Thread(target=ex.spin, daemon=True)
    spin.start()
    status = 0
    try:
        if start_paused:
            print("paused: press Enter (or call the ~/resume service) to play", file=sys.stderr)
            if sys.stdin and sys.stdin.isatty():
                threading.Thread(target=lambda: (sys.stdin.readline(), node.resume()), daemon=True).start()
        n = node.play()
        print(f"published {n} messages from {path}")
        if node.acks.undelivered:
            print(f"sooc replay: {node.acks.undelivered} of {n} messages were not acknowledged by every "
                  f"reliable subscriber within {node.acks.timeout:g} s", file=sys.stderr)
            status = 1
        time.sleep(0.5)  # let the last messages leave before the publishers go away
    except KeyboardInterrupt:
        pass
    finally:
        ex.shutdown(timeout_sec=1.0)
        spin.join(timeout=2.0)  # a thread still waiting at shutdown aborts the process
        node.destroy_node()
        rclpy.try_shutdown()
    return status
