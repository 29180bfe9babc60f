"""What a hostile probe of the newer features found (plug-in faults, sweeps stopped or
short of disk, a damaged compile cache, unbounded re-planner state). Each test failed before
its fix."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parent / "data"
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(DATA), os.environ.get("PYTHONPATH", "")]))


def _sooc(*args, timeout=300, env=None, cwd=None):
    return subprocess.run([sys.executable, "-m", "sooc_ros.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, env=env or ENV, cwd=cwd)


def _one_line_exit_2(r):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr[-2000:]
    return r.stderr.strip()


# ---------------------------------------------------------------- 1. plug-in faults
@pytest.fixture()
def hostile_path(monkeypatch):
    monkeypatch.syspath_prepend(str(DATA))


@pytest.mark.parametrize("name,expect", [("RAISES", "problems factory raised RuntimeError: the plug-in's own bug"),
                                         ("RETURNS_STR", "returned a str, expected a dict"),
                                         ("RETURNS_LIST", "returned a list, expected a dict")])
def test_a_plugin_fault_is_a_value_error_naming_model_and_hook(hostile_path, name, expect):
    from sooc_ros.models.base import ModelError, get_model
    from sooc_ros.models.tasks import task_spec

    import hostile_models

    model = get_model(f"hostile_models:{name}")
    assert task_spec(model, {}, None, {"q_var": 5.0}).problem.N == 20  # good values plan
    with pytest.raises(ModelError) as err:
        task_spec(model, {}, None, {"q_var": hostile_models.BAD})
    text = str(err.value)
    assert isinstance(err.value, ValueError) and expect in text, text
    assert text.count(repr(model.name)) == 1, text  # the model named once


def test_sooc_plan_of_a_faulty_plugin_is_one_line_exit_2(tmp_path):
    for name in ("RAISES", "RETURNS_STR"):
        task = tmp_path / f"{name}.yaml"
        task.write_text(f"model: hostile_models:{name}\ntask: {{q_var: 666.0}}\n")
        text = _one_line_exit_2(_sooc("plan", task))
        assert f"hostile_models:{name}" in text or name.lower() in text, text


def test_planner_refuses_a_parameter_its_plugin_raises_on_and_stays_up(monkeypatch):
    """`param set task.q_var 666` on a plug-in whose factory raises there: the set is refused
    with the reason, the node stays up and plans; the same value at start: one line, exit 2."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rosutil import Client, start_executable, stop
    from sensor_msgs.msg import JointState

    from sooc_ros.nodes import conversions as C
    from sooc_ros.nodes.qos import qos_latched, qos_reliable

    monkeypatch.setenv("PYTHONPATH", ENV["PYTHONPATH"])  # start_executable passes os.environ on
    ns = "/hostile1"
    proc = start_executable("planner_node", ros_args=["-r", f"__ns:={ns}", "-p", "model:=hostile_models:RAISES"])
    bad = start_executable("planner_node", ros_args=["-r", "__ns:=/hostile1b", "-p",
                                                     "model:=hostile_models:RAISES", "-p", "task.q_var:=666.0"])
    client = Client("hostile1_client")
    client.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    pub = client.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    try:
        pc = AsyncParameterClient(client.node, f"{ns}/sooc_planner")
        assert pc.wait_for_services(60.0)
        for value in (666.0, 5.0):
            for _ in range(3):  # a response sent before the client's reader matched is lost: ask again
                fut = pc.set_parameters([Parameter("task.q_var", value=value)])
                if client.wait_for(fut.done, 10):
                    break
            assert fut.done(), "the set-parameters call was never answered"
            res = fut.result().results[0]
            if value == 666.0:
                assert not res.successful and "RuntimeError" in res.reason and "own bug" in res.reason, res.reason
            else:
                assert res.successful, res.reason
        assert proc.poll() is None
        assert client.wait_for_subscriber(pub)
        msg = JointState(name=["x"], position=[1.0])
        msg.header.stamp.sec = 5
        pub.publish(msg)
        key = C.stamp_str((5, 0))
        find = lambda: [s for s in client.messages(f"{ns}/plan_status")  # noqa: E731
                        if C.diagnostic_values(s).get("request_stamp") == key]
        assert client.wait_for(lambda: bool(find()), 120)
        assert find()[-1].level == DiagnosticStatus.OK, find()[-1].message
        bad.wait(60)
        out = bad.stdout.read()
        assert bad.returncode == 2 and "Traceback" not in out and "RuntimeError" in out, out[-2000:]
    finally:
        client.close()
        out = stop(proc)
        stop(bad)
    assert "Traceback" not in out, out[-3000:]


def test_a_plugins_outputs_are_checked_before_they_reach_a_publisher(hostile_path):
    """outputs returning a scalar or NaN (issue 42 item 1): the plan is refused naming the hook and
    the key; a good series is published as it is."""
    from sooc_ros.planning import PlannerConfig, PlanningService, PlanRequest

    import hostile_models

    for q, words in ((5.0, None), (hostile_models.BAD, "outputs['s'] must be a (21, a, b) series"),
                     (hostile_models.BAD + 1, "outputs['s'] contains NaN")):
        svc = PlanningService(PlannerConfig(model="hostile_models:BAD_OUTPUTS", task={"q_var": q},
                                            codegen=False))
        out = svc.plan(PlanRequest(names=["x"], position=[1.0], velocity=[], covariance=None, target=None))
        if words is None:
            assert out.level == "OK" and out.outputs["s"].shape == (21, 1, 1), out.message
        else:
            assert out.level == "ERROR" and out.plan is None and words in out.message, out.message


def test_a_plugin_whose_outputs_are_bad_does_not_stop_the_planner(monkeypatch):
    """Over DDS: the bad outputs' request gets an ERROR status naming the hook, and the requests
    after it (the parameter set back to a good value) are planned: the solver thread lives."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rosutil import Client, start_executable, stop
    from sensor_msgs.msg import JointState

    import hostile_models
    from sooc_ros.nodes import conversions as C
    from sooc_ros.nodes.qos import qos_latched, qos_reliable

    monkeypatch.setenv("PYTHONPATH", ENV["PYTHONPATH"])
    ns = "/hostile_out"
    proc = start_executable("planner_node", ros_args=["-r", f"__ns:={ns}", "-p", "model:=hostile_models:BAD_OUTPUTS",
                                                      "-p", f"task.q_var:={hostile_models.BAD}"])
    client = Client("hostile_out_client")
    client.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    pub = client.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    try:
        assert client.wait_for_subscriber(pub)

        def status(sec):
            msg = JointState(name=["x"], position=[1.0])
            msg.header.stamp.sec = sec
            pub.publish(msg)
            key = C.stamp_str((sec, 0))
            find = lambda: [s for s in client.messages(f"{ns}/plan_status")  # noqa: E731
                            if C.diagnostic_values(s).get("request_stamp") == key]
            assert client.wait_for(lambda: bool(find()), 120), f"no status for request {sec}"
            return find()[-1]

        first = status(1)
        assert first.level == DiagnosticStatus.ERROR and "outputs['s']" in first.message, first.message
        assert status(2).level == DiagnosticStatus.ERROR  # the same bad value: refused again, answered
        pc = AsyncParameterClient(client.node, f"{ns}/sooc_planner")
        assert pc.wait_for_services(60.0)
        fut = pc.set_parameters([Parameter("task.q_var", value=5.0)])
        assert client.wait_for(fut.done, 60) and fut.result().results[0].successful
        good = status(3)
        assert good.level == DiagnosticStatus.OK, good.message
        assert proc.poll() is None
    finally:
        client.close()
        out = stop(proc)
    assert "Traceback" not in out, out[-3000:]


# ---------------------------------------------------------------- 2, 3. sweep output
def _sweep_file(tmp_path, model: str, grid: str, samples: int = 0, name: str = "s.yaml") -> Path:
    task = tmp_path / f"{model.lower()}.yaml"
    task.write_text(f"model: hostile_models:{model}\ntask: {{T: 1.0, N: 20}}\n")
    f = tmp_path / name
    f.write_text(f"task: {task}\ngrid:\n{grid}\nmontecarlo: {{samples: {samples}, seed: 1}}\n")
    return f


def _rows(path: Path) -> list:
    import csv

    with path.open(newline="") as fh:
        return list(csv.reader(fh))


def test_a_full_disk_leaves_whole_rows_and_resume_repairs_a_torn_tail(tmp_path, hostile_path, monkeypatch):
    """A write cut short (ENOSPC after half the bytes) leaves the file as it was; a results.csv
    with the torn last row an interrupted writer leaves is repaired by --resume: one row per
    point, the table and Parquet readable."""
    import errno

    from sooc_ros import sweep as S

    path = tmp_path / "results.csv"
    w = S.RowWriter(path)
    w.add([{"point": 0, "label": "x", "cost": 1.5}])
    w.add([{"point": 1, "label": "x", "cost": 2.5}])
    before = path.read_bytes()
    real_write, calls = os.write, []

    def short_then_full(fd, data):
        calls.append(len(data))
        if len(calls) == 1:
            return real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "write", short_then_full)
    with pytest.raises(OSError, match="No space left"):
        w.add([{"point": 2, "label": "x", "cost": 3.5}])
    monkeypatch.setattr(os, "write", real_write)
    assert len(calls) == 2 and path.read_bytes() == before  # whole or not at all
    w.add([{"point": 2, "label": "x", "cost": 3.5}])  # space freed
    assert [r[0] for r in _rows(path)] == ["point", "0", "1", "2"]

    # end to end: the torn tail the old writer left, then --resume
    f = _sweep_file(tmp_path, "RAISES", "  q_var: [1.0, 2.0, 3.0, 4.0]\n")
    out = tmp_path / "out"
    S.run(S.Sweep.load(f), out, workers=1, progress=False)
    csv_path = out / "results.csv"
    full = csv_path.read_bytes()
    lines = full.splitlines(keepends=True)
    csv_path.write_bytes(b"".join(lines[:3]) + lines[3][: len(lines[3]) // 2])  # half of point 2's row
    res = S.run(S.Sweep.load(f), out, workers=1, progress=False, resume=True)
    assert res["repaired"] and res["resumed_from"] == 2 and res["ran"] == 2 and res["failed"] == 0
    rows = S.table(out)
    assert [r["point"] for r in rows] == [0, 1, 2, 3] and all(isinstance(r["cost"], float) for r in rows)
    pq = pytest.importorskip("pyarrow.parquet")
    assert pq.read_table(out / "results.parquet").num_rows == 4
    again = S.run(S.Sweep.load(f), out, workers=1, progress=False, resume=True)
    assert again["ran"] == 0 and not again["repaired"] and len(S.table(out)) == 4


def test_a_second_sweep_into_the_same_folder_is_refused(tmp_path):
    """While one sweep holds --out, a second (--resume or not) exits 2 with one line; the table
    is one row per point."""
    f = _sweep_file(tmp_path, "SLOW", "  q_var: [1.0, 2.0, 3.0]\n  sleep_s: [1.5]\n")
    out = tmp_path / "out"
    first = subprocess.Popen([sys.executable, "-m", "sooc_ros.cli", "sweep", str(f), "--out", str(out),
                              "--quiet", "--workers", "1", "--no-figures"], env=ENV,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.time() + 60
        while time.time() < end and not (out / "sweep.json").is_file():
            time.sleep(0.05)
        second = _sooc("sweep", f, "--out", out, "--quiet", "--workers", "1", "--resume", "--no-figures")
        text = _one_line_exit_2(second)
        assert "in use by another sweep" in text and str(first.pid) in text, text
    finally:
        first.wait(120)
    assert first.returncode == 0, first.stderr.read()[-2000:]
    from sooc_ros.sweep import table

    assert [r["point"] for r in table(out)] == [0, 1, 2]


def test_two_resumes_at_once_run_the_rest_once(tmp_path, hostile_path):
    """A sweep stopped half-way, then two `--resume` started together: exactly one runs the
    points left (the other exits 2 with one line naming it), and the table has every point once."""
    from sooc_ros import sweep as S

    # 1 s a point: the two processes start together, well within the 4 s the first holds the folder
    f = _sweep_file(tmp_path, "SLOW", "  q_var: [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]\n  sleep_s: [1.0]\n")
    out = tmp_path / "out"
    S.run(S.Sweep.load(f), out, workers=2, progress=False)
    csv_path = out / "results.csv"
    lines = csv_path.read_bytes().splitlines(keepends=True)
    csv_path.write_bytes(b"".join(lines[:3]))  # points 0 and 1 done, as a stopped sweep leaves it
    cmd = [sys.executable, "-m", "sooc_ros.cli", "sweep", str(f), "--out", str(out), "--quiet", "--workers", "1",
           "--resume", "--no-figures"]
    procs = [subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(120), p.stdout.read(), p.stderr.read()) for p in procs]
    assert sorted(rc for rc, _, _ in results) == [0, 2], results
    _, _, refused = next(r for r in results if r[0] == 2)
    assert len(refused.strip().splitlines()) == 1 and "in use by another sweep" in refused, refused
    _, done, _ = next(r for r in results if r[0] == 0)
    assert '"ran": 4' in done and '"resumed_from": 2' in done, done
    assert [r["point"] for r in S.table(out)] == [0, 1, 2, 3, 4, 5]


def test_the_file_size_limit_ends_a_sweep_in_one_line_and_resume_finishes_it(tmp_path):
    """`ulimit -f` (RLIMIT_FSIZE) below what results.csv needs: the sweep ends with one line
    naming the file, the points done and --resume (before: `[Errno 27] File too large`); the rows
    on disk are whole; --resume without the limit runs only the rest."""
    import resource

    from sooc_ros import sweep as S

    f = _sweep_file(tmp_path, "SLOW", "  q_var: {linspace: [1.0, 2.0, 40]}\n")
    out = tmp_path / "out"
    limit = 6000  # bytes: the header and some twenty rows

    def cap():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    r = subprocess.run([sys.executable, "-m", "sooc_ros.cli", "sweep", str(f), "--out", str(out), "--quiet",
                        "--workers", "1", "--no-figures"], env=ENV, capture_output=True, text=True,
                       timeout=300, preexec_fn=cap)
    text = _one_line_exit_2(r)
    assert "results.csv: File too large after" in text and "--resume" in text, text
    written = S.table(out)
    points = [row["point"] for row in written]
    assert 0 < len(points) < 40 and points == list(range(len(points)))
    assert all(isinstance(row["cost"], float) for row in written)
    assert (out / "results.csv").stat().st_size <= limit
    again = _sooc("sweep", f, "--out", out, "--quiet", "--workers", "1", "--resume", "--no-figures")
    assert again.returncode == 0, again.stderr[-2000:]
    assert f'"resumed_from": {len(points)}' in again.stdout and f'"ran": {40 - len(points)}' in again.stdout
    assert [row["point"] for row in S.table(out)] == list(range(40))


# ---------------------------------------------------------------- 8, 9, 10. sweeps that are stopped
@pytest.mark.parametrize("backend", ["local", "ray"])
def test_a_killed_worker_is_replaced_and_a_point_that_kills_twice_is_a_failed_row(tmp_path, backend):
    """q_var = BAD kills its worker: with kill_once_file only the first time (re-run, then a
    normal row), without it every time (a WORKER_DIED row); the sweep finishes, exit 1."""
    if backend == "ray":
        pytest.importorskip("ray")
    grid = "  q_var: [1.0, 666.0, 2.0, 3.0]\n"
    once = _sweep_file(tmp_path, "KILLER", grid + f"  kill_once_file: [{tmp_path / 'killed'}]\n", name="once.yaml")
    r = _sooc("sweep", once, "--out", tmp_path / "once", "--quiet", "--workers", "2", "--no-figures",
              "--backend", backend)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr[-3000:]
    assert (tmp_path / "killed").is_file()  # it did kill a worker
    from sooc_ros.sweep import table

    rows = table(tmp_path / "once")
    assert [x["point"] for x in rows] == [0, 1, 2, 3] and all(x["success"] for x in rows)
    always = _sweep_file(tmp_path, "KILLER", grid, name="always.yaml")
    r = _sooc("sweep", always, "--out", tmp_path / "always", "--quiet", "--workers", "2", "--no-figures",
              "--backend", backend)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr[-3000:]
    rows = {x["point"]: x for x in table(tmp_path / "always")}
    assert sorted(rows) == [0, 1, 2, 3]
    assert rows[1]["status"] == "WORKER_DIED" and "died 2 times" in rows[1]["message"], rows[1]
    assert all(rows[i]["success"] for i in (0, 2, 3))
    if backend == "local":
        assert "SIGKILL" in rows[1]["message"]


def _children(pid: int) -> list:
    found = []
    for t in Path(f"/proc/{pid}/task").iterdir():
        try:
            found += [int(c) for c in (t / "children").read_text().split()]
        except OSError:
            pass
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _family(pid: int) -> dict:
    """pid -> command name of every descendant of pid."""
    found, todo = {}, [pid]
    while todo:
        try:
            kids = _children(todo.pop())
        except OSError:  # it ended meanwhile
            continue
        for c in kids:
            if c not in found:
                try:
                    found[c] = Path(f"/proc/{c}/comm").read_text().strip()
                except OSError:
                    found[c] = ""
                todo.append(c)
    return found


def _start_big_sweep(tmp_path, workers: int = 2, backend: str = "local"):
    """A 10^6-point grid (stiffness1d-sized points): started, its first rows written."""
    f = _sweep_file(tmp_path, "SLOW", "  q_var: {linspace: [1.0, 2.0, 1000]}\n  T: {linspace: [0.5, 1.0, 1000]}\n")
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "sooc_ros.cli", "sweep", str(f), "--out", str(out),
                             "--quiet", "--workers", str(workers), "--no-figures", "--backend", backend], env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    csv_path = out / "results.csv"
    end = time.time() + 120
    while time.time() < end and proc.poll() is None:
        if csv_path.is_file() and len(csv_path.read_bytes().splitlines()) >= 3:
            break
        time.sleep(0.1)
    if proc.poll() is not None or not csv_path.is_file():
        proc.kill()
        pytest.fail(f"no rows after 120 s: {proc.communicate()[1][-3000:]}")
    return proc, out


def test_a_million_point_grid_starts_at_once_in_little_memory_and_sigint_stops_it(tmp_path):
    proc, out = _start_big_sweep(tmp_path)
    peak_kb = int([ln for ln in Path(f"/proc/{proc.pid}/status").read_text().splitlines()
                   if ln.startswith("VmHWM")][0].split()[1])
    workers = _children(proc.pid)
    assert peak_kb < 600_000, peak_kb  # points are made as workers free up, not all at once
    t0 = time.time()
    proc.send_signal(2)
    _, err = proc.communicate(timeout=10)
    assert time.time() - t0 < 2.0 and proc.returncode == 130, (time.time() - t0, proc.returncode, err)
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1 and "--resume" in err, err
    end = time.time() + 3  # the workers (killed) and the resource tracker (at its pipe's end)
    while time.time() < end and any(_alive(p) for p in workers):
        time.sleep(0.05)
    assert not [p for p in workers if _alive(p)]
    from sooc_ros.sweep import table

    rows = table(out)
    assert len(rows) >= 2 and all(r["success"] for r in rows)


@pytest.mark.parametrize("backend", ["local", "ray"])
@pytest.mark.parametrize("sig", [9, 15])
def test_workers_die_with_a_killed_or_terminated_sweep(tmp_path, sig, backend):
    """Every process a sweep started ends with it: the pool's workers, and a local Ray
    instance's server, raylet, workers and agents (its agents ran on for minutes after a SIGKILL,
    and a SIGTERM ended in Ray's stack dump with exit 15)."""
    if backend == "ray":
        pytest.importorskip("ray")
    proc, out = _start_big_sweep(tmp_path, backend=backend)
    family = list(_family(proc.pid))
    assert len(family) >= 2, family  # the two workers (and the resource tracker; Ray's processes)
    t0 = time.time()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=10)
    end = time.time() + 3
    while time.time() < end and any(_alive(p) for p in family):
        time.sleep(0.05)
    assert not [p for p in family if _alive(p)], family
    if sig == 15:
        assert time.time() - t0 < 2.5 and proc.returncode == 143 and "Traceback" not in err, err


def test_grids_over_the_limit_and_bad_ranges_are_refused_with_one_line(tmp_path):
    from sooc_ros.sweep import MAX_POINTS

    big = _sweep_file(tmp_path, "SLOW", "".join(f"  {k}: {{linspace: [1.0, 2.0, 65536]}}\n"
                                                for k in ("q_var", "T", "sleep_s", "N")), name="big.yaml")
    text = _one_line_exit_2(_sooc("sweep", big, "--out", tmp_path / "o"))
    assert "18,446,744,073,709,551,616 points" in text and f"{MAX_POINTS:,}" in text, text
    nan = _sweep_file(tmp_path, "SLOW", "  q_var: {linspace: [1, 2, .nan]}\n", name="nan.yaml")
    text = _one_line_exit_2(_sooc("sweep", nan, "--out", tmp_path / "o"))
    assert "grid.q_var.linspace" in text and "finite" in text, text
    from sooc_ros.sweep import Sweep

    assert Sweep(task=Path("x"), axes={k: [0.0] * 65536 for k in "abcd"}).size == 65536 ** 4


# ---------------------------------------------------------------- 4. a damaged compile cache
def _damage(lib: Path, how: str) -> None:
    data = bytearray(lib.read_bytes())
    if how == "truncated":
        lib.write_bytes(bytes(data[: len(data) // 2]))
    elif how == "flipped":  # 6 bytes in the middle of the file (inside .text for these libraries)
        mid = len(data) // 2
        for i in range(6):
            data[mid + i] ^= 0xFF
        lib.write_bytes(bytes(data))
    else:
        lib.write_bytes(b"")


def test_a_damaged_library_is_rebuilt_with_a_warning_never_loaded(tmp_path):
    """A truncated (SIGBUS before), bit-flipped (SIGSEGV / SIGILL) or empty (a silent
    interpreted fall-back, never rebuilt) library: `sooc plan` warns naming the file, compiles it
    again and plans the same cost; the next run is quiet."""
    import json

    env = dict(ENV, SOOC_CACHE_DIR=str(tmp_path / "cache"))
    args = ("plan", "stiffness1d.yaml", "--N", "30", "--json", "--no-grid-error")
    first = _sooc(*args, env=env)
    assert first.returncode == 0, first.stderr[-3000:]
    cost = json.loads(first.stdout)["cost24"]["cost"]
    libs = sorted((tmp_path / "cache").glob("*.so"), key=lambda p: p.stat().st_size)
    assert libs and all(Path(f"{p}.sha256").is_file() for p in libs)
    for how in ("truncated", "flipped", "empty"):
        lib = libs[-1]
        _damage(lib, how)
        r = _sooc(*args, env=env)
        assert r.returncode == 0, (how, r.returncode, r.stderr[-3000:])
        assert f"{lib} is damaged" in r.stderr and "code generation failed" not in r.stderr, (how, r.stderr)
        assert abs(json.loads(r.stdout)["cost24"]["cost"] - cost) <= 1e-9 * abs(cost)
        assert lib.stat().st_size > 0 and "damaged" not in _sooc(*args, env=env).stderr
    # a checksum file that is missing, empty or garbled is never trusted, nor written anew over a
    # library (issue 42 item 2: a flipped library beside an empty checksum was sealed and loaded)
    lib, sums = libs[-1], Path(f"{libs[-1]}.sha256")
    for how, text in (("flipped", None), ("flipped", ""), ("flipped", "garbage\n"),
                      ("none", f"{lib.stat().st_size} {'0' * 63}\n")):
        if how == "flipped":
            _damage(lib, how)
        if text is None:
            sums.unlink()
        else:
            sums.write_text(text)
        r = _sooc(*args, env=env)
        assert r.returncode == 0, (how, text, r.returncode, r.stderr[-3000:])
        assert f"{lib} is damaged" in r.stderr, (text, r.stderr)
        assert abs(json.loads(r.stdout)["cost24"]["cost"] - cost) <= 1e-9 * abs(cost)
        assert "damaged" not in _sooc(*args, env=env).stderr


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads /proc")
def test_two_planners_on_one_cache_and_one_killed_mid_compile(tmp_path):
    """Two `sooc plan` of the planar arm on one empty cache, one SIGKILLed while its compilers
    run: its compilers die with it (they ran on for seconds to minutes as orphans before, the
    Panda's using gigabytes), the other plans; a third run compiles nothing and plans the same
    cost; every library in the cache has its whole, matching checksum; the killed one's partial
    outputs and generated sources are what the sweep a compile starts with removes."""
    import json

    from sooc_ros.core import codegen

    cache = tmp_path / "cache"
    env = dict(ENV, SOOC_CACHE_DIR=str(cache))
    args = [sys.executable, "-m", "sooc_ros.cli", "plan", "planar2.yaml", "--json", "--no-grid-error"]
    victim = subprocess.Popen(args, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    other = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t0, compilers = time.time(), {}
        while time.time() - t0 < 120 and victim.poll() is None:
            compilers = {p: c for p, c in _family(victim.pid).items() if c in ("gcc", "cc1", "as")}
            if "cc1" in compilers.values():
                break
            time.sleep(0.01)
        assert "cc1" in compilers.values(), "the victim never ran a compiler"
        victim.kill()
        victim.wait()
        deadline, alive = time.time() + 10, compilers
        while alive and time.time() < deadline:
            alive = {p: c for p, c in compilers.items() if _alive(p)}
            time.sleep(0.1)
        assert not alive, f"compilers outlived the killed planner: {alive}"
        out, err = other.communicate(timeout=300)
    finally:
        for proc in (victim, other):
            if proc.poll() is None:
                proc.kill()
    assert other.returncode == 0, err[-3000:]
    cost = json.loads(out)["reach"]["cost"]
    libs = sorted(cache.glob("*.so"))
    stamps = {p: p.stat().st_mtime_ns for p in libs}
    third = _sooc("plan", "planar2.yaml", "--json", "--no-grid-error", env=env)
    assert third.returncode == 0, third.stderr[-3000:]
    assert abs(json.loads(third.stdout)["reach"]["cost"] - cost) <= 1e-12 * abs(cost)
    assert sorted(cache.glob("*.so")) == libs and all(p.stat().st_mtime_ns == stamps[p] for p in libs)
    assert all(codegen._seal_mismatch(p, p.stat().st_size) is None for p in libs)
    codegen._sweep_partial(cache)
    codegen._sweep_sources(Path(tempfile.gettempdir()))
    assert not list(cache.glob("*.tmp"))
    assert not list(Path(tempfile.gettempdir()).glob(f"sooc_cg_{victim.pid}_*"))


def test_an_unwritable_cache_is_said_once_and_plans_compile_elsewhere(tmp_path):
    """A compile cache that cannot be written (here a folder under /sys, which even root cannot
    create; a read-only mount behaves the same): one CACHE_UNWRITABLE warning, the plan made with
    kernels compiled into a temporary folder, nothing else said."""
    import json

    if _unwritable_probe("/sys/sooc_cache_probe") is None:
        pytest.skip("/sys is writable here")
    env = dict(ENV, SOOC_CACHE_DIR="/sys/sooc_cache_probe")
    r = _sooc("plan", "stiffness1d.yaml", "--N", "30", "--json", "--no-grid-error", env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stderr.count("CACHE_UNWRITABLE") == 1 and "code generation failed" not in r.stderr, r.stderr
    assert json.loads(r.stdout)["cost24"]["success"]


def _unwritable_probe(path: str):
    try:
        os.makedirs(path)
    except OSError as exc:
        return exc
    os.rmdir(path)
    return None


# ---------------------------------------------------------------- 11. task and sweep files
@pytest.mark.parametrize("text,words", [
    ("propogation: taylor1\n", ["unknown top-level key(s) ['propogation']", "'propagation'"]),
    ("task: {q: [1, 2]}\n", ["field 'q' must be like 4.0", "[1, 2]"]),
    ("task: {q: true}\n", ["field 'q' must be like 4.0", "True"]),
    ("solver: {bogus_opt: 3}\n", ["solver: unknown option(s) ['bogus_opt']", "transcription"]),
    ("solver: [1]\n", ["'solver' must be a mapping"]),
    # issue 42 items 8, 9, 11: Ipopt's options, montecarlo's keys, a file Ipopt would write
    ("solver: {ipopt: {bogus_option_x: 3}}\n", ["no such Ipopt option 'bogus_option_x'"]),
    ("solver: {ipopt: {max_iter: -5}}\n", ["solver.ipopt.max_iter", "refused by Ipopt"]),
    ("solver: {warm_ipopt: {tol: abc}}\n", ["solver.warm_ipopt.tol", "refused by Ipopt"]),
    ("solver: {ipopt: {output_file: /tmp/sooc_anywhere.txt}}\n", ["output_file is not taken from a task file"]),
    ("montecarlo: {bogus_key: 1, samples: 5}\n", ["montecarlo: unknown key(s) ['bogus_key']"]),
    ("montecarlo: {dt: -1.0}\n", ["montecarlo.dt must be finite and > 0"]),
    ("montecarlo: {samples: 2.5}\n", ["montecarlo.samples must be a whole number"]),
    ("task: {N: .inf}\n", ["field 'N' must be like", "inf"]),
])
def test_task_file_mistakes_are_refused_naming_the_key(tmp_path, text, words):
    f = tmp_path / "t.yaml"
    f.write_text("model: stiffness1d\n" + text)
    line = _one_line_exit_2(_sooc("plan", f))
    assert all(w in line for w in words), line


@pytest.mark.parametrize("args,words", [
    (["--delays", "inf"], "--delays and --delay-out must be finite"),
    (["--delays", "0.05", "--delay-out", "inf"], "--delays and --delay-out must be finite"),
    (["--trials", "3000000"], "--trials must be in [2, 100000]"),
    (["--measurement-std", "nan"], "--measurement-std must be finite"),
    (["--give-up", "-1"], "--give-up must be finite and in [0, 10] s"),
    (["--task", "FAILING"], "failed"),
])
def test_sooc_replan_refuses_at_once_in_one_line(tmp_path, args, words):
    """Issue 42 items 8, 10: infinite delays (OverflowError after 51 s), three million trials (a
    26.8 GiB noise array), a NaN noise std (refused after 25 s) and a task whose open-loop plan
    fails (a RuntimeError traceback): each one line, exit 2, before any work."""
    if "FAILING" in args:
        task = tmp_path / "failing.yaml"
        task.write_text("model: stiffness1d\ntask: {N: 20}\nsolver: {ipopt: {max_iter: 1}}\n")
        args = ["--task", str(task)]
    line = _one_line_exit_2(_sooc("replan", "--out", tmp_path / "out", "--trials", "2", *args, timeout=120))
    assert words in line, line


def test_hostile_yaml_is_one_line_exit_2_quickly(tmp_path):
    """Issue 42 items 7, 8: a 480-byte alias bomb (9 levels of 10 aliases: 10^9 numbers once
    expanded; it ran > 120 s to 2 GB), a 20,000-deep list (RecursionError) and an 8 GB sparse file
    (MemoryError) are each refused in one line naming the file, within a minute; the alias bomb's
    message is short (a 336-byte one gave 4.3 MB)."""
    lines = ["a0: &a0 [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]"]
    for k in range(1, 10):
        lines.append(f"a{k}: &a{k} [" + ", ".join([f"*a{k - 1}"] * 10) + "]")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("model: stiffness1d\nanchors:\n" + "".join(f"  {ln}\n" for ln in lines) + "task: {q: *a9}\n")
    deep = tmp_path / "deep.yaml"
    deep.write_text("model: stiffness1d\ntask: {q: " + "[" * 20000 + "]" * 20000 + "}\n")
    huge = tmp_path / "huge.yaml"
    with open(huge, "wb") as fh:
        fh.truncate(8 << 30)
    for path, words in ((bomb, "aliases are expanded"), (deep, "nested deeper than"), (huge, "bytes; a task or model file is at most")):
        line = _one_line_exit_2(_sooc("plan", path, timeout=60))  # (the bomb hung > 120 s)
        assert words in line and str(path) in line and len(line) < 600, line



def test_a_boolean_field_takes_only_true_or_false():
    from sooc_ros.models.fields import from_mapping
    from dataclasses import dataclass

    @dataclass
    class T:
        flag: bool = False
        n: int = 3

    assert from_mapping(T, {"flag": True, "n": 4.0}, "t") == T(True, 4)
    for bad in ({"flag": "false"}, {"flag": 1}, {"n": True}):
        with pytest.raises(ValueError, match="must be like"):
            from_mapping(T, bad, "t")


# ---------------------------------------------------------------- 5. the re-planner dies mid-batch
def test_closed_loop_without_a_replanner_finishes_open_loop_at_once():
    """ROS-free: a wait that finds no re-planner (NoReplanner) ends the waiting: the batch's other
    requests are not sent, each counted missing, the trials finish with the commands they have."""
    from sooc_ros.simulation import NoReplanner, PlantSimulator, SimulatorConfig
    from test_simulation import constant_plan

    plan = constant_plan(0.6, 30)
    sim = PlantSimulator(SimulatorConfig(trials=3, closed_loop=True, real_time_factor=0.0,
                                         replan_period=0.04, replan_timeout=5.0, seed=3))
    sent, waits = [], []

    def wait(i, k, timeout):
        waits.append((i, k))
        if len(waits) > 4:
            raise NoReplanner()
        return plan.u[k:]

    t0 = time.monotonic()
    s = sim.run_closed_loop((1, 0), plan, lambda i, k, y: sent.append((i, k)), wait, lambda i: {}).summary
    assert time.monotonic() - t0 < 2.0  # not 5 s per request
    assert len(waits) == 5 and len(sent) == 5 and s["replans"] == 3 * 14
    assert s["replans_applied"] == 4 and s["replies_missing"] == 3 * 14 - 4
    assert s["replans_unasked_no_replanner"] == 3 * 14 - 5


def _closed_loop_rig(tmp_path, ns: str, trials: int):
    import yaml
    from diagnostic_msgs.msg import DiagnosticStatus
    from rosutil import Client, start_executable
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from sooc_ros.nodes.qos import qos_latched, qos_reliable

    pp, sp = tmp_path / "p.yaml", tmp_path / "s.yaml"
    pp.write_text(yaml.safe_dump({"/**/sooc_planner": {"ros__parameters": {"replan": True, "task": {"N": 60}}}}))
    sp.write_text(yaml.safe_dump({"/**/sooc_plant_simulator": {"ros__parameters": {
        "trials": trials, "seed": 4, "closed_loop": True, "replan_period": 0.02, "real_time_factor": 0.0}}}))
    planner = start_executable("planner_node", pp, ros_args=["-r", f"__ns:={ns}"])
    sim = start_executable("plant_simulator_node", sp, ros_args=["-r", f"__ns:={ns}"])
    c = Client(f"{ns.strip('/')}_client")
    c.subscribe(DiagnosticStatus, f"{ns}/simulated/summary", qos_latched(10))
    c.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(5000))  # deep: a burst of statuses
    c.subscribe(JointTrajectory, f"{ns}/replanned_commands", qos_reliable(1000))
    pub = c.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    js = c.node.create_publisher(JointState, f"{ns}/simulated/joint_states", qos_reliable(100))
    return planner, sim, c, pub, js, pp


def _arm_request(pub, sec: int, nanosec: int = 0):
    from sensor_msgs.msg import JointState

    from sooc_ros.models.tasks import load_arm

    msg = JointState(name=["shoulder", "elbow"], position=load_arm("arm6.yaml").inverse_kinematics([0, 0.2]).tolist(),
                     velocity=[0.0, 0.0])
    msg.header.stamp.sec, msg.header.stamp.nanosec = sec, nanosec
    pub.publish(msg)


def test_a_planner_killed_mid_batch_ends_the_batch_and_a_new_one_is_simulated(tmp_path):
    """SIGKILL of the re-planning planner during a closed-loop batch at real_time_factor 0: once
    its match is gone (the DDS lease) the batch finishes open loop with a WARN summary naming the
    missing replies (before: each request waited replan_timeout, no summary after 45 s); a
    restarted planner's plan is simulated."""
    import yaml
    from diagnostic_msgs.msg import DiagnosticStatus
    from rosutil import start_executable, stop

    from sooc_ros.nodes import conversions as C

    ns = "/killed_planner"
    planner, sim, c, pub, _, pp = _closed_loop_rig(tmp_path, ns, trials=30)
    planner2 = None
    try:
        assert c.wait_for_subscriber(pub)
        assert c.wait_for(lambda: c.node.count_subscribers(f"{ns}/replanned_commands") >= 2, 30)
        _arm_request(pub, 40)
        assert c.wait_for(lambda: len(c.messages(f"{ns}/replanned_commands")) >= 20, 300)
        planner.kill()
        planner.wait()
        killed = time.monotonic()

        def summary(sec):
            key = C.stamp_str((sec, 0))
            found = [s for s in c.messages(f"{ns}/simulated/summary") if C.diagnostic_values(s).get("plan_stamp") == key]
            return found[-1] if found else None

        assert c.wait_for(lambda: summary(40) is not None, 60), "no summary 60 s after the planner died"
        st = summary(40)
        vals = {k: yaml.safe_load(v) for k, v in C.diagnostic_values(st).items()}
        assert st.level == DiagnosticStatus.WARN and "re-planner went away" in st.message, st.message
        assert vals["replans_unasked_no_replanner"] > 0 and vals["replies_missing"] >= vals["replans_unasked_no_replanner"]
        assert time.monotonic() - killed < 45
        planner2 = start_executable("planner_node", pp, ros_args=["-r", f"__ns:={ns}"])
        assert c.wait_for(lambda: c.node.count_publishers(f"{ns}/replanned_commands") >= 1, 60)
        _arm_request(pub, 41)
        assert c.wait_for(lambda: summary(41) is not None, 300), "the restarted planner's plan was not simulated"
        assert summary(41).level == DiagnosticStatus.OK, summary(41).message
    finally:
        c.close()
        out = stop(sim) + (stop(planner2) if planner2 else "")
        stop(planner)
    assert "Traceback" not in out, out[-3000:]


# ---------------------------------------------------------------- 12. stamps, superseded states
def test_stamps_with_nanosec_over_a_second_are_refused_and_superseded_states_are_answered(tmp_path):
    """initial_state and simulated/joint_states with nanosec >= 1e9: refused naming the field;
    a burst of measured states: every one superseded gets an empty reply and a REPLAN_SUPERSEDED
    status with the running count."""
    import yaml
    from diagnostic_msgs.msg import DiagnosticStatus
    from rosutil import stop
    from sensor_msgs.msg import JointState

    from sooc_ros.nodes import conversions as C

    ns = "/stamps"
    planner, sim, c, pub, js, _ = _closed_loop_rig(tmp_path, ns, trials=1)
    sim.kill()  # the test plays the simulator
    sim.wait()
    try:
        assert c.wait_for_subscriber(pub) and c.wait_for_subscriber(js)

        def statuses(sec, nanosec=0):
            key = C.stamp_str((sec, nanosec))
            return [s for s in c.messages(f"{ns}/plan_status") if C.diagnostic_values(s).get("request_stamp") == key]

        _arm_request(pub, 7, 2_040_000_000)
        assert c.wait_for(lambda: statuses(7, 2_040_000_000), 60)
        st = statuses(7, 2_040_000_000)[-1]
        assert st.level == DiagnosticStatus.ERROR and "initial_state.header.stamp.nanosec must be < 1e9" in st.message
        _arm_request(pub, 50)
        assert c.wait_for(lambda: any(s.level == DiagnosticStatus.OK for s in statuses(50)), 300)
        bad = JointState(name=["shoulder", "elbow"], position=[0.3, 1.9], velocity=[0.0, 0.0])
        bad.header.stamp.sec, bad.header.stamp.nanosec, bad.header.frame_id = 50, 2_040_000_000, "trial_0"
        js.publish(bad)
        assert c.wait_for(lambda: statuses(50, 2_040_000_000), 60)
        st = statuses(50, 2_040_000_000)[-1]
        assert st.level == DiagnosticStatus.WARN and "simulated/joint_states.header.stamp.nanosec" in st.message, st.message
        for i in range(200):  # a burst at nodes 2..: the worker runs the newest, the others superseded
            m = JointState(name=["shoulder", "elbow"], position=[0.3, 1.9], velocity=[0.0, 0.0])
            m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 50, 20_000_000, f"trial_{i}"
            js.publish(m)
        sup = lambda: [s for s in c.messages(f"{ns}/plan_status")  # noqa: E731
                       if C.diagnostic_values(s).get("error_code") == "REPLAN_SUPERSEDED"]
        assert c.wait_for(lambda: len(sup()) >= 1, 60), "no REPLAN_SUPERSEDED status"
        totals = [int(C.diagnostic_values(s)["replan_superseded_total"]) for s in sup()]
        assert totals == list(range(1, len(totals) + 1))
        frames = {s.header.frame_id for s in c.messages(f"{ns}/replanned_commands") if not s.points}
        named = {yaml.safe_load(C.diagnostic_values(s)["trial"]) for s in sup()}
        assert named <= frames  # each superseded one got its empty reply
    finally:
        c.close()
        out = stop(planner)
    assert "Traceback" not in out, out[-3000:]


# ---------------------------------------------------------------- 6. bounded re-planner state
def test_the_replanners_trial_state_is_bounded_under_10000_distinct_trials():
    """Measured states of 10,000 distinct trials of one plan (a new frame_id each): the per-trial
    tables keep at most max_trials, the least recently re-planned evicted first, and the
    process's memory stays flat (before: ~26 KB more per trial, unbounded until the plan went)."""
    import resource

    from sooc_ros.replanning import TrialReplanner
    from test_replanning import _ctrl

    ctrl, m0 = _ctrl(q_var=0.0, N=8)  # re-plans of 2 Newton steps: the test is about the tables
    plan = ctrl.plan(m0)
    tr = TrialReplanner(ctrl, max_trials=256)
    tr.add_plan(0, plan)
    k = plan.N - ctrl.min_intervals
    for i in range(300):
        tr.replan(0, f"trial_{i}", k, plan.mean[k])
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for i in range(300, 10_000):
        tr.replan(0, f"trial_{i}", k, plan.mean[k])
        if i % 1000 == 0:
            assert tr.trials_held() <= 256
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0) / 1024
    assert tr.trials_held() == 256 and grown_mb < 40, grown_mb
    assert (0, "trial_9999") in tr._trials and (0, "trial_0") not in tr._last_k  # LRU
    tr.replan(0, "trial_9744", k + 0, plan.mean[k])  # a held trial stays held when re-planned
    assert (0, "trial_9744") in tr._last_k and tr.trials_held() == 256


def test_a_planner_rebuilt_40_times_keeps_one_nlp(tmp_path, monkeypatch):
    """task.q_var flipped 40 times with a plan after each (what the 10-minute soak does every 5 s):
    the NLPs of earlier configurations are freed, not kept by the stage-wise binders' registry
    (its values held their own weak keys: the soak's planner grew 137 MB in 10 minutes, about 1
    MB per rebuild). Counted as live objects (at most the current NLP and the one being
    replaced), and the process's RSS grows < 0.2 MB per rebuild over the last 30 (measured 0.04)."""
    import dataclasses
    import gc

    from sooc_ros.core.structured import StructuredNLP
    from sooc_ros.planning import PlannerConfig, PlanningService, PlanRequest

    monkeypatch.setenv("SOOC_CACHE_DIR", str(tmp_path))

    def rss_mb():
        with open("/proc/self/status") as fh:
            return next(int(ln.split()[1]) / 1024 for ln in fh if ln.startswith("VmRSS"))

    cfg = PlannerConfig(threads=1, tiered_compile=False)
    svc = PlanningService(cfg)
    rss = []
    for i in range(40):
        svc.configure(dataclasses.replace(cfg, task={"q_var": 2e4 if i % 2 else 1e4}))
        out = svc.plan(PlanRequest(names=["shoulder", "elbow"], position=[0.0625, 2.5347],
                                   velocity=[0.0, 0.0], covariance=None, target=None, stamp=(i + 1, 0)))
        assert out.error == "NONE", out.message
        gc.collect()
        rss.append(rss_mb())
        assert sum(isinstance(o, StructuredNLP) for o in gc.get_objects()) <= 2
    assert (rss[-1] - rss[9]) / 30 < 0.2, rss


# ---------------------------------------------------------------- 7. a slow plug-in factory
def test_a_slow_factory_blocks_neither_requests_nor_a_stop(monkeypatch):
    """A factory that takes 20 s at a parameter set: the set is answered within CONFIGURE_WAIT
    (+ margin) and a bad request sent meanwhile gets its ERROR at once (before: 19.6 s late);
    SIGTERM during a 30 s start-up factory stops the node within 2 s, never saying "ready"."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from procutil import Output, stop_within
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rosutil import Client, start_executable, stop
    from sensor_msgs.msg import JointState

    from sooc_ros.nodes import conversions as C
    from sooc_ros.nodes.planner import CONFIGURE_WAIT
    from sooc_ros.nodes.qos import qos_latched, qos_reliable

    monkeypatch.setenv("PYTHONPATH", ENV["PYTHONPATH"])  # start_executable passes os.environ on
    starting = start_executable("planner_node", ros_args=["-r", "__ns:=/slow_start", "-p", "model:=hostile_models:SLOW",
                                                          "-p", "task.sleep_s:=30.0"])
    out = Output(starting)
    time.sleep(4.0)  # inside the 30 s factory
    took = stop_within(starting, 15, 10.0)
    assert took is not None and took < 2.0, took
    text = out.text()
    assert starting.returncode == 0 and "ready" not in text and "Traceback" not in text, text[-2000:]

    ns = "/slow_set"
    proc = start_executable("planner_node", ros_args=["-r", f"__ns:={ns}", "-p", "model:=hostile_models:SLOW"])
    client = Client("slow_set_client")
    client.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    pub = client.node.create_publisher(JointState, f"{ns}/initial_state", qos_reliable(10))
    try:
        pc = AsyncParameterClient(client.node, f"{ns}/sooc_planner")
        assert pc.wait_for_services(60.0) and client.wait_for_subscriber(pub)
        t0 = time.monotonic()
        fut = pc.set_parameters([Parameter("task.sleep_s", value=20.0)])
        assert client.wait_for(fut.done, 10) and fut.result().results[0].successful
        answered = time.monotonic() - t0
        msg = JointState(name=["nope"], position=[1.0])
        msg.header.stamp.sec = 9
        sent = time.monotonic()
        pub.publish(msg)
        key = C.stamp_str((9, 0))
        find = lambda: [s for s in client.messages(f"{ns}/plan_status")  # noqa: E731
                        if C.diagnostic_values(s).get("request_stamp") == key]
        assert client.wait_for(lambda: bool(find()), 30)
        late = time.monotonic() - sent
        assert find()[-1].level == DiagnosticStatus.ERROR
        assert answered < CONFIGURE_WAIT + 1.5 and late < 2.0, (answered, late)
        took = stop_within(proc, 15, 10.0)  # the 20 s factory is still running
        assert took is not None and took < 2.0, took
    finally:
        client.close()
        text = stop(proc)
    assert "Traceback" not in text, text[-3000:]


def test_a_change_that_fails_after_it_was_accepted_is_set_back(monkeypatch):
    """Issue 42 item 4: task.q_var = 666 on a plug-in that takes 1.5 s and then raises there: the
    set is accepted (it outlasts CONFIGURE_WAIT), then the CONFIGURE_FAILED status says the value
    was set back, `param get` shows the value in effect again, and later sets of other
    parameters succeed and take effect (before, each rebuilt with the bad q_var and failed)."""
    from diagnostic_msgs.msg import DiagnosticStatus
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    from rosutil import Client, start_executable, stop

    from sooc_ros.nodes.qos import qos_latched

    import hostile_models

    monkeypatch.setenv("PYTHONPATH", ENV["PYTHONPATH"])
    ns = "/late_fail"
    proc = start_executable("planner_node", ros_args=["-r", f"__ns:={ns}", "-p", "model:=hostile_models:LATE_RAISES",
                                                      "-p", "task.q_var:=5.0"])
    client = Client("late_fail_client")
    client.subscribe(DiagnosticStatus, f"{ns}/plan_status", qos_latched(10))
    try:
        pc = AsyncParameterClient(client.node, f"{ns}/sooc_planner")
        assert pc.wait_for_services(60.0)
        fut = pc.set_parameters([Parameter("task.q_var", value=hostile_models.BAD)])
        assert client.wait_for(fut.done, 30) and fut.result().results[0].successful  # accepted unseen
        failed = lambda: [m for m in client.messages(f"{ns}/plan_status")  # noqa: E731
                          if "CONFIGURE_FAILED" in str(C_values(m))]
        assert client.wait_for(lambda: bool(failed()), 30), "no CONFIGURE_FAILED status"
        assert "task.q_var = 5.0 set back" in failed()[-1].message and "late bug" in failed()[-1].message
        got = pc.get_parameters(["task.q_var"])
        assert client.wait_for(got.done, 30) and got.result().values[0].double_value == 5.0
        for name, value in (("task.T", 1.2), ("solver.tol", 1e-7)):
            fut = pc.set_parameters([Parameter(name, value=value)])
            assert client.wait_for(fut.done, 30) and fut.result().results[0].successful, name
        assert len(failed()) == 1  # the later sets rebuilt with q_var 5.0 and succeeded
        assert proc.poll() is None
    finally:
        client.close()
        text = stop(proc)
    assert "Traceback" not in text, text[-3000:]


def C_values(msg) -> dict:
    from sooc_ros.nodes import conversions as C

    return C.diagnostic_values(msg)


def test_sooc_replan_with_no_replan_node_is_one_line(tmp_path):
    text = _one_line_exit_2(_sooc("replan", "--every", "59", "--trials", "2", "--out", tmp_path / "r"))
    assert "--every must be <= 58" in text, text
