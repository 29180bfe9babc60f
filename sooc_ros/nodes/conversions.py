"""Message <-> numpy conversions shared by the nodes (and the bag analysis)."""
from __future__ import annotations

from array import array
from typing import Sequence

import numpy as np
from builtin_interfaces.msg import Duration, Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ..bag.cdr import encode
from ..typed_plan import plan_arrays  # noqa: F401 (re-exported)
from ..contract import STAMP_LABEL_PREFIX, parse_stamp_label, stamp_label, stamp_str  # noqa: F401 (re-exported)

LEVELS = {"OK": DiagnosticStatus.OK, "WARN": DiagnosticStatus.WARN, "ERROR": DiagnosticStatus.ERROR}


def stamp_tuple(stamp: Time) -> tuple[int, int]:
    return int(stamp.sec), int(stamp.nanosec)


def checked_stamp(stamp, field: str) -> tuple[int, int]:
    """(sec, nanosec) of a header stamp, or ValueError naming the field when nanosec is not a
    fraction of a second (a uint32 may hold up to 4.29e9: 2.04e9 would read as 2.04 s more)."""
    sec, nanosec = stamp_tuple(stamp) if not isinstance(stamp, tuple) else stamp
    if not 0 <= nanosec < 1_000_000_000:
        raise ValueError(f"{field}.header.stamp.nanosec must be < 1e9, got {nanosec}")
    return sec, nanosec


def to_time(stamp: tuple[int, int]) -> Time:
    return Time(sec=int(stamp[0]), nanosec=int(stamp[1]))


def seconds_to_duration(t: float) -> Duration:
    ns = int(round(t * 1e9))
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def duration_to_seconds(d: Duration) -> float:
    return d.sec + d.nanosec * 1e-9


def stamp_to_seconds(stamp: tuple[int, int]) -> float:
    return stamp[0] + stamp[1] * 1e-9


def add_seconds(stamp: tuple[int, int], t: float) -> tuple[int, int]:
    ns = stamp[0] * 1_000_000_000 + stamp[1] + int(round(t * 1e9))
    return ns // 1_000_000_000, ns % 1_000_000_000


def trajectory(names: Sequence[str], t: np.ndarray, positions: np.ndarray, stamp: tuple[int, int],
               velocities: np.ndarray | None = None, frame_id: str = "") -> JointTrajectory:
    """JointTrajectory with one point per row of positions (K, len(names)) at times t (K,)."""
    msg = JointTrajectory()
    msg.header.stamp = to_time(stamp)
    msg.header.frame_id = frame_id
    msg.joint_names = list(names)
    points = []
    for k in range(positions.shape[0]):
        pt = JointTrajectoryPoint()
        # array('d') skips rclpy's per-element type checks of a list (3x faster to build)
        pt.positions = array("d", np.ascontiguousarray(positions[k], dtype=float).tobytes())
        if velocities is not None:
            pt.velocities = array("d", np.ascontiguousarray(velocities[k], dtype=float).tobytes())
        pt.time_from_start = seconds_to_duration(float(t[k]))
        points.append(pt)
    msg.points = points
    return msg


def _point_layout(phase: int, J: int, velocities: bool) -> tuple:
    """Byte offsets, from the point's start, of one JointTrajectoryPoint with J positions (and J
    velocities, or none) in classic CDR when it starts at ``phase`` (its offset mod 8): the
    positions' count, positions, velocities' count, velocities, accelerations' and effort's
    counts (0), time_from_start; and the point's length."""
    p = phase
    at = []

    def seq(n: int) -> None:
        nonlocal p
        p += -p % 4
        at.append(p - phase)
        p += 4
        if n:
            p += -p % 8
        at.append(p - phase)
        p += 8 * n

    seq(J)
    seq(J if velocities else 0)
    for _ in range(2):  # accelerations, effort: empty
        p += -p % 4
        at.append(p - phase)
        p += 4
    p += -p % 4
    at.append(p - phase)  # time_from_start: int32 sec, uint32 nanosec
    p += 8
    return tuple(at), p - phase


_LAYOUTS: dict = {}


def trajectory_cdr(names: Sequence[str], t: np.ndarray, positions: np.ndarray, stamp: tuple[int, int],
                   velocities: np.ndarray | None = None, frame_id: str = "") -> bytes:
    """:func:`trajectory` serialised (the bytes rclpy's serialize_message gives, which a publisher
    takes as they are), written with numpy: building a plan's 61 points as rclpy objects costs
    more than solving a warm re-plan."""
    pos = np.ascontiguousarray(positions, dtype="<f8")
    K, J = pos.shape
    t = np.asarray(t, float).reshape(-1)
    if t.size != K:
        raise ValueError(f"trajectory: {t.size} times for {K} points")
    vel = None if velocities is None else np.ascontiguousarray(velocities, dtype="<f8")
    if vel is not None and vel.shape != pos.shape:
        raise ValueError(f"trajectory: velocities {vel.shape} for positions {pos.shape}")
    head = encode("trajectory_msgs/msg/JointTrajectory",
                  {"header": {"stamp": {"sec": int(stamp[0]), "nanosec": int(stamp[1])}, "frame_id": frame_id},
                   "joint_names": list(names)})
    # a point's layout depends only on its offset mod 8, so the offsets repeat after a few points
    # (a cycle of the phase): walk until a phase comes again, then tile the cycle
    off = len(head) - 4  # the body's offset (after the 4-byte encapsulation header)
    starts, rels, lengths, seen = [], [], [], {}
    while len(starts) < K and off % 8 not in seen:
        seen[off % 8] = len(starts)
        key = (off % 8, J, vel is not None)
        lay = _LAYOUTS.get(key)
        if lay is None:
            lay = _LAYOUTS[key] = _point_layout(*key)
        starts.append(off)
        rels.append(lay[0])
        lengths.append(lay[1])
        off += lay[1]
    starts_a, rel = np.array(starts, np.int64), np.array(rels, np.int64).reshape(-1, 7)
    if len(starts) < K:
        c0 = seen[off % 8]
        period, span, more = len(starts) - c0, off - starts[c0], K - len(starts)
        j = np.arange(more)
        idx = c0 + j % period
        starts_a = np.concatenate([starts_a, starts_a[idx] + span * (j // period + 1)])
        rel = np.concatenate([rel, rel[idx]])
        off = int(starts_a[-1]) + lengths[idx[-1]]
    buf = np.zeros(4 + off, np.uint8)
    buf[:len(head)] = np.frombuffer(head, np.uint8)
    buf[len(head) - 4:len(head)] = np.frombuffer(np.uint32(K).astype("<u4").tobytes(), np.uint8)
    at = starts_a[:, None] + rel + 4  # absolute offsets in buf

    def put(col: int, values: np.ndarray) -> None:
        if not K:
            return
        b = values.view(np.uint8).reshape(K, -1)
        buf[at[:, col:col + 1] + np.arange(b.shape[1])] = b

    put(0, np.full(K, J, "<u4"))
    if J:
        put(1, pos)
    put(2, np.full(K, J if vel is not None else 0, "<u4"))
    if vel is not None and J:
        put(3, vel)
    ns = np.rint(t * 1e9).astype(np.int64)
    put(6, np.column_stack([(ns // 1_000_000_000).astype("<i4"), (ns % 1_000_000_000).astype("<i4")]).astype("<u4"))
    return buf.tobytes()


def trajectory_arrays(msg: JointTrajectory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (K,), positions (K, J), velocities (K, J) or empty) of a JointTrajectory."""
    t = np.array([duration_to_seconds(p.time_from_start) for p in msg.points], float)
    J = len(msg.joint_names)
    if not msg.points:
        return t, np.zeros((0, J)), np.zeros((0, J))
    if len({len(p.positions) for p in msg.points}) != 1:
        raise ValueError("trajectory points have different numbers of positions")
    pos = np.array([np.asarray(p.positions, float) for p in msg.points], float).reshape(len(msg.points), -1)
    if pos.shape[1] != J:
        raise ValueError(f"trajectory points have {pos.shape[1]} positions for {J} joint names")
    vel = np.zeros((0, J))
    if msg.points and all(len(p.velocities) == J for p in msg.points):
        vel = np.array([np.asarray(p.velocities, float) for p in msg.points], float)
    return t, pos, vel


def plan_message(plan, stamp: tuple[int, int], model: str, frame: str, outputs: dict):
    """A core Plan as sooc_interfaces/msg/Plan (row-major blocks; outputs: {name: (K, r, c)})."""
    from sooc_interfaces.msg import Plan as PlanMsg

    msg = PlanMsg()
    msg.header.stamp, msg.header.frame_id = to_time(stamp), frame
    msg.model, msg.problem = model, str(plan.meta.get("label", ""))
    msg.state_names, msg.control_names = list(plan.state_names), list(plan.control_names)
    flat = lambda a: array("d", np.ascontiguousarray(a, dtype=float).tobytes())  # noqa: E731
    msg.t, msg.controls, msg.mean, msg.covariance = flat(plan.t), flat(plan.u), flat(plan.mean), flat(plan.cov)
    if getattr(plan, "gains", None) is not None:
        msg.gains, msg.closed_loop_covariance = flat(plan.gains), flat(plan.closed_loop_cov)
    names = list(outputs)
    msg.output_names = names
    msg.output_rows = [int(np.shape(outputs[k])[1]) for k in names]
    msg.output_cols = [int(np.shape(outputs[k])[2]) for k in names]
    msg.outputs = flat(np.concatenate([np.asarray(outputs[k], float).reshape(-1) for k in names])
                       if names else np.zeros(0))
    msg.cost = float(plan.cost)
    msg.cost_term_names = list(plan.cost_terms)
    msg.cost_terms = [float(v) for v in plan.cost_terms.values()]
    msg.solver_status, msg.method = str(plan.status), str(plan.meta.get("method", "ipopt"))
    msg.iterations, msg.solve_time = int(plan.iterations), float(plan.solve_time)
    return msg


def covariance_series(cov: np.ndarray, stamp: tuple[int, int]) -> Float64MultiArray:
    """(K, n, n) -> Float64MultiArray, dims time, rows, cols (+ a size-1 dim carrying the stamp)."""
    K, n, _ = cov.shape
    msg = Float64MultiArray()
    msg.layout.dim = [
        MultiArrayDimension(label="time", size=K, stride=K * n * n),
        MultiArrayDimension(label="rows", size=n, stride=n * n),
        MultiArrayDimension(label="cols", size=n, stride=n),
        MultiArrayDimension(label=stamp_label(stamp), size=1, stride=1),
    ]
    msg.data = array("d", np.ascontiguousarray(cov, dtype=float).tobytes())
    return msg


def covariance_series_arrays(msg: Float64MultiArray) -> tuple[np.ndarray, tuple[int, int] | None]:
    dims = {d.label: d.size for d in msg.layout.dim}
    if not {"time", "rows", "cols"} <= set(dims):
        raise ValueError("predicted_covariance layout needs dims labelled time, rows, cols")
    K, n, c = dims["time"], dims["rows"], dims["cols"]
    data = np.asarray(msg.data, float)
    if n != c or data.size != K * n * n:
        raise ValueError(f"predicted_covariance has {data.size} values for dims {K}x{n}x{c}")
    stamp = None
    for d in msg.layout.dim:
        stamp = parse_stamp_label(d.label) or stamp
    return data.reshape(K, n, n), stamp


def square_matrix(msg: Float64MultiArray, n: int, field: str = "initial_covariance") -> np.ndarray:
    """An n x n row-major matrix; layout dims rows/cols if given must say n x n."""
    data = np.asarray(msg.data, float)
    if msg.layout.dim:
        dims = {d.label: d.size for d in msg.layout.dim}
        if dims.get("rows", n) != n or dims.get("cols", n) != n:
            raise ValueError(f"{field} layout must be rows={n}, cols={n}, got "
                             f"{[(d.label, d.size) for d in msg.layout.dim]}")
    if data.size != n * n:
        raise ValueError(f"{field} must have {n * n} values ({n}x{n} row-major), got {data.size}")
    return data.reshape(n, n)


def matrix_msg(P: np.ndarray) -> Float64MultiArray:
    n = P.shape[0]
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="rows", size=n, stride=n * n),
                      MultiArrayDimension(label="cols", size=n, stride=n)]
    msg.data = P.astype(float).reshape(-1).tolist()
    return msg


def _fmt(v) -> str:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


MESSAGE_LIMIT, VALUE_LIMIT, VALUES_LIMIT = 1024, 512, 64  # characters, characters, key-values


from ..text import bounded  # noqa: E402 - next to its one user


def diagnostic(name: str, level: str, message: str, values: dict, hardware_id: str = "") -> DiagnosticStatus:
    """A status whose size is bounded whatever the input it reports on (a few kB at most): the
    message, each value and the number of values are cut to the limits above, saying so."""
    st = DiagnosticStatus()
    st.level = LEVELS[level]
    st.name = bounded(name, 256)
    st.message = bounded(message, MESSAGE_LIMIT)
    st.hardware_id = bounded(hardware_id, 256)
    items = list(values.items())
    kept = items[:VALUES_LIMIT]
    st.values = [KeyValue(key=bounded(k, 128), value=bounded(_fmt(v), VALUE_LIMIT)) for k, v in kept]
    if len(items) > len(kept):
        st.values.append(KeyValue(key="values_left_out", value=str(len(items) - len(kept))))
    return st


def diagnostic_values(st: DiagnosticStatus) -> dict:
    return {kv.key: kv.value for kv in st.values}
