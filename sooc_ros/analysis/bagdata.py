"""Read the planner / simulator topics of a bag into arrays, paired by stamp (no rclpy): a plan is
its typed message (``plan``) where the bag has one, else its three topics (muscle_commands,
predicted_mean, predicted_covariance)."""
from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .. import contract as T
from ..contract import parse_stamp, parse_stamp_label
from ..typed_plan import plan_arrays


def _stamp(h) -> tuple:
    return int(h.stamp.sec), int(h.stamp.nanosec)


def _dur(d) -> float:
    return d.sec + d.nanosec * 1e-9


def _traj(msg):
    t = np.array([_dur(p.time_from_start) for p in msg.points])
    pos = np.array([list(p.positions) for p in msg.points], float)
    vel = np.array([list(p.velocities) for p in msg.points], float) if msg.points and \
        all(len(p.velocities) == len(msg.joint_names) for p in msg.points) else None
    return t, pos, vel


def _values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def _num(text: str):
    import yaml

    try:
        return yaml.safe_load(text)
    except Exception:  # noqa: BLE001 - a value that is not YAML stays a string
        return text


@dataclass
class RecordedPlan:
    """One plan and what was recorded about it; arrays in the planner's units."""

    stamp: tuple
    muscle_names: list
    t: np.ndarray
    u: np.ndarray  # (N, 6)
    mean: Optional[np.ndarray] = None  # (N+1, 4)
    cov: Optional[np.ndarray] = None  # (N+1, 4, 4)
    status: dict = field(default_factory=dict)
    summary: dict = field(default_factory=dict)
    trials: dict = field(default_factory=dict)  # trial index -> (N+1, 4)
    # a closed-loop batch: its trials re-planned from measured states, these under the open-loop
    # plan with the same noise (frame_id open_loop_<i>)
    open_loop_trials: dict = field(default_factory=dict)
    namespace: str = ""  # the topics' namespace ("" = the root)
    occurrence: int = 0  # > 0: a later plan with the same stamp in the same namespace
    # re-plans of its trials that the planner published as the iterate at their deadline
    # (plan_status REPLAN_DEADLINE stamped within [stamp, stamp + T))
    replans_at_deadline: int = 0
    outputs: dict = field(default_factory=dict)  # the model's series (typed plan): name -> (N+1, r, c)
    source: str = "topics"  # "plan": its typed message, "topics": the three plan topics

    @property
    def label(self) -> str:
        """namespace, stamp (and #occurrence for a re-used stamp): unique within a bag."""
        s = f"{self.stamp[0]}.{self.stamp[1]:09d}"
        return (f"{self.namespace.strip('/')}:" if self.namespace else "") + s + \
            (f"#{self.occurrence + 1}" if self.occurrence else "")

    @property
    def paths(self) -> np.ndarray:
        return np.stack([self.trials[i] for i in sorted(self.trials)]) if self.trials else np.zeros((0,))


PLAN_TOPICS = T.PLAN_TOPICS + (T.PLAN, T.PLAN_STATUS, T.SIM_SUMMARY, T.SIM_TRIAL)


def _split(topic: str):
    """(namespace, plan topic) for a plan topic in any namespace, else None."""
    for name in PLAN_TOPICS:
        if topic == name or topic.endswith("/" + name):
            return topic[:len(topic) - len(name)].rstrip("/"), name
    return None


def _parse_stamp(text: str) -> tuple:
    return parse_stamp(text)


@dataclass
class BagContents:
    """The plans of a bag and what could not be read (one entry per message left out)."""

    plans: list
    skipped: list = field(default_factory=list)  # {"topic", "log_time_ns", "reason"}, first SKIP_KEEP
    skipped_count: int = 0
    reused_stamps: list = field(default_factory=list)  # {"namespace", "stamp", "plans"}

    SKIP_KEEP = 100


class Decoders:
    """One mcap_ros2 decoder per schema; a message that does not decode is reported, not fatal."""

    def __init__(self) -> None:
        from mcap_ros2.decoder import DecoderFactory

        self._factory, self._by_schema = DecoderFactory(), {}

    def decode(self, schema, channel, message):
        if schema.id not in self._by_schema:
            self._by_schema[schema.id] = self._factory.decoder_for(channel.message_encoding, schema)
        return self._by_schema[schema.id](message.data)


def read_bag(path: str | Path) -> list[RecordedPlan]:
    """Plans of a bag (planner + simulator topics, any namespace), in (namespace, stamp) order."""
    return read_bag_contents(path).plans


def read_bag_contents(path: str | Path) -> BagContents:
    """Plans of a bag, keyed by namespace and stamp together: two arms that share stamps stay two
    plans, and a stamp re-used within one namespace gives one plan per typed plan (else per
    muscle_commands message), listed in reused_stamps. A stamp with a typed plan is read from it. Messages that do not decode, or do not fit (a trial whose frame_id
    is not trial_<i> or open_loop_<i>, a covariance without a stamp), are left out and listed in
    skipped."""
    from mcap.reader import make_reader

    commands, means, covs = defaultdict(list), defaultdict(list), defaultdict(list)
    typed = defaultdict(list)  # (namespace, stamp) -> plan_arrays of its typed plans
    statuses, summaries = defaultdict(list), defaultdict(list)
    deadline_stamps = defaultdict(list)  # namespace -> stamps (ns) of REPLAN_DEADLINE statuses
    trials = defaultdict(lambda: defaultdict(dict))  # key -> batch index -> trial -> (N+1, 4)
    open_trials = defaultdict(lambda: defaultdict(dict))  # closed-loop batches' open-loop trials
    out = BagContents(plans=[])
    decoders = Decoders()

    def skip(topic, log_time, reason) -> None:
        out.skipped_count += 1
        if len(out.skipped) < BagContents.SKIP_KEEP:
            out.skipped.append({"topic": topic, "log_time_ns": int(log_time), "reason": reason[:300]})

    from ..bag.errors import bag_file, read_summary, reading

    path = bag_file(path)  # a rosbag2 folder's .mcap, or the file
    read_summary(path)
    with reading(path, "reading messages"), open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            where = _split(channel.topic)
            if where is None or schema is None:
                continue
            ns, name = where
            try:
                msg = decoders.decode(schema, channel, message)
                if name == T.PLAN:
                    a = plan_arrays(msg)
                    a.update(names=list(msg.control_names), status={
                        "cost": float(msg.cost), "solve_time_s": float(msg.solve_time),
                        "iterations": int(msg.iterations), "solver_status": msg.solver_status,
                        "method": msg.method, "model": msg.model, "problem": msg.problem,
                        **{f"cost.{k}": float(v) for k, v in zip(msg.cost_term_names, msg.cost_terms)}})
                    typed[(ns, _stamp(msg.header))].append(a)
                elif name == T.MUSCLE_COMMANDS:
                    commands[(ns, _stamp(msg.header))].append(msg)
                elif name == T.PREDICTED_MEAN:
                    means[(ns, _stamp(msg.header))].append(msg)
                elif name == T.PREDICTED_COVARIANCE:
                    stamp = None
                    for d in msg.layout.dim:
                        stamp = parse_stamp_label(d.label) or stamp
                    dims = {d.label: d.size for d in msg.layout.dim}
                    if stamp is None or not {"time", "rows", "cols"} <= set(dims):
                        raise ValueError("predicted_covariance without a stamp or time/rows/cols dims")
                    covs[(ns, stamp)].append(np.asarray(msg.data, float).reshape(
                        dims["time"], dims["rows"], dims["cols"]))
                elif name == T.PLAN_STATUS:
                    v = _values(msg)
                    if v.get("error_code", v.get("category")) == "REPLAN_DEADLINE" and "request_stamp" in v:
                        sec, nsec = _parse_stamp(v["request_stamp"])
                        deadline_stamps[ns].append(sec * 1_000_000_000 + nsec)
                    elif msg.level == 0 and "request_stamp" in v:
                        statuses[(ns, _parse_stamp(v["request_stamp"]))].append(v)
                elif name == T.SIM_SUMMARY:
                    v = _values(msg)
                    if "plan_stamp" in v and (msg.level == 0 or v.get("trials", "0") != "0"):
                        key = (ns, _parse_stamp(v["plan_stamp"]))
                        summaries[key].append(v)  # the next trials of this key are the next batch
                elif name == T.SIM_TRIAL:
                    fid = msg.header.frame_id
                    is_open = fid.startswith("open_loop_") and fid[10:].isdigit()
                    if not (fid.startswith("trial_") and fid[6:].isdigit()) and not is_open:
                        raise ValueError(f"trial frame_id {fid[:40]!r} is not trial_<i> or open_loop_<i>")
                    _, q, dq = _traj(msg)
                    key = (ns, _stamp(msg.header))
                    batch = len(summaries[key])  # (a batch's trials come before its summary)
                    (open_trials if is_open else trials)[key][batch][int(fid.rpartition("_")[2])] = np.hstack([q, dq])
            except Exception as exc:  # noqa: BLE001 - one odd message must not cost the report
                skip(channel.topic, message.log_time, f"{type(exc).__name__}: {exc}")
    for key in sorted(set(commands) | set(typed)):
        ns, stamp = key
        count = len(typed[key]) or len(commands[key])
        if count > 1:
            out.reused_stamps.append({"namespace": ns or "/", "stamp": f"{stamp[0]}.{stamp[1]:09d}",
                                      "plans": count})
        for j in range(count):
            try:
                pick = lambda seq: seq[j] if j < len(seq) else None  # noqa: E731 - j-th of a re-used stamp
                status = {k: _num(v) for k, v in (pick(statuses[key]) or {}).items()}
                common = dict(namespace=ns, summary={k: _num(v) for k, v in (pick(summaries[key]) or {}).items()},
                              trials=dict(trials[key].get(j, {})), occurrence=j,
                              open_loop_trials=dict(open_trials[key].get(j, {})))
                if typed[key]:
                    a = typed[key][j]
                    t = a["t"]
                    p = RecordedPlan(stamp, a["names"], t, a["controls"], mean=a["mean"], cov=a["covariance"],
                                     status={**a["status"], **status}, outputs=a["outputs"], source="plan",
                                     **common)
                else:
                    cm = commands[key][j]
                    t, U, _ = _traj(cm)
                    p = RecordedPlan(stamp, list(cm.joint_names), t, U[:-1], status=status, **common)
                    mean = pick(means[key])
                    if mean is not None:
                        _, q, dq = _traj(mean)
                        p.mean = np.hstack([q, dq])
                    p.cov = pick(covs[key])
                if deadline_stamps[ns] and len(t):
                    s0 = stamp[0] * 1_000_000_000 + stamp[1]
                    s1 = s0 + int(round(float(t[-1]) * 1e9))
                    p.replans_at_deadline = sum(s0 <= d < s1 for d in deadline_stamps[ns])
                out.plans.append(p)
            except Exception as exc:  # noqa: BLE001
                topic = T.PLAN if typed[key] else T.MUSCLE_COMMANDS
                skip(f"{ns}/{topic}", 0, f"plan {stamp}: {type(exc).__name__}: {exc}")
    return out
