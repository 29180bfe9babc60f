"""The installed package is found the way `ros2 run` finds it."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import EXECUTABLES
from procutil import package_prefix, share_dir, sooc_exe

# what the README's `colcon test` line runs
COLCON_TEST_SUBSET = ("test/test_contract.py", "test/test_robot.py")


def _ros2run_lookup(package: str, executable: str) -> Path:
    """What ros2run does: the package prefix from the ament index, then lib/<pkg>/<exe>."""
    from ament_index_python.packages import get_package_prefix

    prefix = Path(get_package_prefix(package))
    candidates = [p for p in (prefix / "lib" / package).iterdir()
                  if p.name == executable and p.is_file() and os.access(p, os.X_OK)]
    assert candidates, f"{executable} not found in {prefix / 'lib' / package}"
    return candidates[0]


def test_every_executable_found_and_runs_help():
    env = dict(os.environ)
    for exe in EXECUTABLES:
        path = _ros2run_lookup("sooc_ros", exe)
        assert path.read_text().startswith("#!/bin/sh")
        r = subprocess.run([str(path), "--help"], capture_output=True, text=True, env=env, timeout=60)
        assert r.returncode == 0, r.stderr
        assert "usage:" in r.stdout


def test_ros2_run_finds_the_sooc_command():
    """`ros2 run sooc_ros sooc` (a colcon install puts the console script under lib/, not on
    PATH): the launcher runs the CLI."""
    path = _ros2run_lookup("sooc_ros", "sooc")
    r = subprocess.run([str(path), "plan", "stiffness1d.yaml", "--N", "20", "--no-grid-error"],
                       capture_output=True, text=True, env=dict(os.environ),
                       timeout=300)
    assert r.returncode == 0 and "[stiffness1d/cost24]" in r.stdout, r.stderr[-2000:]


def test_share_files_installed():
    from ament_index_python.packages import get_package_share_directory

    share = Path(get_package_share_directory("sooc_ros"))
    assert (share / "package.xml").is_file()
    for name in ("arm6.yaml", "arm_reaching.yaml", "planner.yaml", "spider.yaml", "stiffness1d.yaml"):
        assert (share / "config" / name).is_file(), name


def test_installed_package_is_not_the_source_tree(repo_root):
    import sooc_ros

    assert Path(sooc_ros.__file__).resolve().parents[1] != repo_root


def test_core_does_not_import_rclpy(repo_root):
    code = ("import sys, sooc_ros.core, sooc_ros.models.arm6, sooc_ros.models.tasks; "
            "assert 'rclpy' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_sooc_cli_plan_spider(tmp_path):
    sooc = sooc_exe()
    r = subprocess.run([sooc, "plan", "spider.yaml", "--json", "--out", str(tmp_path / "p.npz")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import json

    out = json.loads(r.stdout)
    assert out["chosen"] == "left" and out["left"]["success"]
    assert (tmp_path / "p_left.npz").is_file()


def test_sooc_cli_reports_bad_task_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: arm6\ntask: {N: -3}\n")
    sooc = sooc_exe()
    r = subprocess.run([sooc, "plan", str(bad)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "N" in r.stderr and "Traceback" not in r.stderr


def test_cli_missing_files_are_clear_errors(tmp_path):
    sooc = sooc_exe()
    for args in (["replay", str(tmp_path / "none.mcap")], ["analyze", str(tmp_path / "none.mcap"), "--out", str(tmp_path)],
                 ["bag", "info", str(tmp_path / "none.mcap")], ["bag", "repair", str(tmp_path / "none.mcap"), str(tmp_path / "o.mcap")]):
        r = subprocess.run([sooc, *args], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and "none.mcap" in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
    assert not (tmp_path / "o.mcap").exists()


def test_nodes_start_errors_are_one_line_and_params_files_resolve(tmp_path):
    """A missing or malformed parameter file and a bad value end the node with one line and exit 2
    (before: tracebacks); `--params-file config/planner.yaml` works from any folder."""
    import subprocess as sp

    from procutil import Output
    from rosutil import installed_executable

    env = dict(os.environ)
    bad_value = tmp_path / "bad.yaml"
    bad_value.write_text("/**/sooc_planner:\n  ros__parameters:\n    task:\n      N: 2\n")
    broken = tmp_path / "broken.yaml"
    broken.write_text("/**/sooc_planner: [unclosed\n")
    for exe in ("planner_node", "plant_simulator_node", "recorder_node"):
        for args, expect in ((["--params-file", str(tmp_path / "none.yaml")], "not found"),
                             (["--params-file", str(broken)], "error"),
                             (["--params-file", str(bad_value)], "task.N") if exe == "planner_node" else
                             (["-p", "trials:=1"] if exe == "plant_simulator_node" else ["-p", "chunk_size:=5"],
                              "trials" if exe == "plant_simulator_node" else "chunk_size")):
            r = sp.run([str(installed_executable(exe)), "--ros-args", *args], capture_output=True, text=True,
                       timeout=60, cwd=tmp_path, env=env)
            # one line of ours (rcl may log its own "[ERROR] [rcl]: Failed to parse" before it)
            err = [ln for ln in r.stderr.splitlines() if ln.startswith(f"{exe}: error:")]
            assert r.returncode == 2 and len(err) == 1 and expect in err[0], (exe, args, r.stderr)
            assert "Traceback" not in r.stderr + r.stdout
    proc = sp.Popen([str(installed_executable("planner_node")), "--ros-args", "--params-file", "config/planner.yaml",
                     "-r", "__ns:=/cwdtest"], stdout=sp.PIPE, stderr=sp.STDOUT, text=True, cwd=tmp_path, env=env)
    out = Output(proc)
    try:
        assert out.wait_for("ready", 60), out.text()
    finally:
        proc.send_signal(2)
        proc.wait(timeout=15)


def test_launch_files_declare_described_arguments_and_real_executables(repo_root):
    """`launch` is not on PyPI, so the launch files are read, not run, here (the README's
    `ros2 launch` lines were run with a real Jazzy launch): every argument has a default and a
    description, every Node of sooc_ros names an installed executable and every other Node's
    package is declared in package.xml, closed_loop starts all four of ours (the player with
    robot:=true) and robot_state_publisher, tf2_ros's static transform and rviz2 where installed."""
    import ast
    import xml.etree.ElementTree as ET

    executables = {p.name for p in (repo_root / "launchers").iterdir()}
    declared_pkgs = {e.text for e in ET.parse(repo_root / "package.xml").getroot() if e.tag == "exec_depend"}
    for path in sorted((repo_root / "launch").glob("*.launch.py")):
        tree = ast.parse(path.read_text())
        calls = [n for n in ast.walk(tree) if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
        declared = [c for c in calls if c.func.id == "DeclareLaunchArgument"]
        assert declared, path
        for c in declared:
            assert {"default_value", "description"} <= {k.arg for k in c.keywords}, (path, ast.dump(c)[:200])
        nodes = [{k.arg: k.value.value for c in [c] for k in c.keywords if k.arg in ("package", "executable")}
                 for c in calls if c.func.id == "Node"]
        exes = {n["executable"] for n in nodes if n["package"] == "sooc_ros"}
        assert exes and exes <= executables, (path, exes)
        others = {(n["package"], n["executable"]) for n in nodes if n["package"] != "sooc_ros"}
        assert {p for p, _ in others} <= declared_pkgs, (path, others)
        if path.name == "closed_loop.launch.py":
            assert exes == {"planner_node", "plant_simulator_node", "recorder_node", "plan_player_node"}
            assert others == {("robot_state_publisher", "robot_state_publisher"), ("rviz2", "rviz2"),
                              ("tf2_ros", "static_transform_publisher")}
            table = next(n.value for n in tree.body if isinstance(n, ast.Assign)
                         and getattr(n.targets[0], "id", "") == "ARGUMENTS")
            names = []
            for entry in table.elts:
                assert len(entry.elts) == 3
                desc = entry.elts[2]
                text = desc.value if isinstance(desc, ast.Constant) else "".join(
                    v.value for v in ast.walk(desc) if isinstance(v, ast.Constant) and isinstance(v.value, str))
                assert len(text) > 10, ast.dump(entry)[:200]
                names.append(entry.elts[0].value)
            assert {"namespace", "record", "bag", "replay_bag"} <= set(names)


def test_sooc_plan_T_overrides_the_duration():
    """`sooc plan TASK --T 1.0` plans the task with T = 1 s: the same cost as the engine on the
    task loaded with T = 1; a bad T is one line, exit 2."""
    import json

    from sooc_ros.core import Solver
    from sooc_ros.models.tasks import load_task

    sooc = sooc_exe()
    r = subprocess.run([sooc, "plan", "stiffness1d.yaml", "--T", "1.0", "--N", "20", "--json"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout)
    spec = load_task("stiffness1d.yaml", {"T": 1.0, "N": 20})
    (label, pb), = spec.problems.items()
    assert pb.T == 1.0
    assert abs(got[label]["cost"] - Solver(pb, **spec.solver).solve().cost) < 1e-8
    r = subprocess.run([sooc, "plan", "stiffness1d.yaml", "--T", "-1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "T must be" in r.stderr


def test_package_xml_declares_every_import(repo_root):
    """Every third-party module the package, its launch files and launchers import is declared in
    package.xml with its rosdep key (the sweep extra's ray and pyarrow, the robots extra's adam
    are setup.py's)."""
    import ast
    import sys
    import xml.etree.ElementTree as ET

    keys = {"casadi": "casadi-pip", "numpy": "python3-numpy", "yaml": "python3-yaml",
            "matplotlib": "python3-matplotlib", "tqdm": "python3-tqdm", "mcap": "mcap-ros2-support",
            "mcap_ros2": "mcap-ros2-support"}
    extras = {"ray", "pyarrow", "adam"}  # setup.py's sweep and robots extras (no rosdep keys)
    declared = {e.text for e in ET.parse(repo_root / "package.xml").getroot()
                if e.tag in ("exec_depend", "depend", "build_depend", "test_depend")}
    files = [*(repo_root / "sooc_ros").rglob("*.py"), *(repo_root / "launch").glob("*.py"),
             *(p for p in (repo_root / "launchers").iterdir() if p.is_file() and "python" in p.read_text().split("\n")[0])]
    imported = set()
    for path in files:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                imported |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                imported.add(node.module.split(".")[0])
    third = imported - set(sys.stdlib_module_names) - {"sooc_ros"} - extras
    missing = sorted(m for m in third if keys.get(m, m) not in declared)
    assert not missing, f"imported but not in package.xml: {missing}"
    assert {"python3-hypothesis", "python3-rosbags-pip", "python3-pytest"} <= declared  # the tests'



def test_every_rosdep_key_exists(repo_root):
    """Every dependency key in package.xml is a rosdep key (rosdistro's rosdep/base.yaml or
    rosdep/python.yaml), a package released into Jazzy (jazzy/distribution.yaml) or a package of
    this workspace: a copy of those key lists is in test/data/rosdep_keys.json (its source named
    there). rosdep install fails on any other key; python3-zstandard was one."""
    import json
    import xml.etree.ElementTree as ET

    lists = json.loads((repo_root / "test" / "data" / "rosdep_keys.json").read_text())
    known = set(lists["base.yaml"]) | set(lists["python.yaml"]) | set(lists["jazzy"])
    assert {"python3-numpy", "rclpy", "liburdfdom-tools"} <= known and "python3-zstandard" not in known
    manifests = [repo_root / "package.xml", repo_root / "interfaces" / "sooc_interfaces" / "package.xml"]
    workspace = {ET.parse(p).getroot().findtext("name") for p in manifests}
    keys = [e.text.strip() for p in manifests for e in ET.parse(p).getroot()
            if e.tag.endswith("depend")]
    unknown = sorted(k for k in keys if k not in known and k not in workspace)
    assert not unknown, f"not rosdep keys: {unknown}"


def test_the_rviz_config_and_foxglove_layout_show_the_contracts_marker_topics():
    """rviz/sooc.rviz (YAML) and foxglove/sooc_layout.json (JSON) are installed with the package,
    parse, and subscribe to the contract's marker topics with the QoS they are published with
    (latched: RViz needs Transient Local to get the last plan)."""
    import json
    import yaml

    from sooc_ros import contract as T

    share = share_dir()
    rviz = yaml.safe_load((share / "rviz" / "sooc.rviz").read_text())
    displays = {d["Topic"]["Value"]: d["Topic"] for d in rviz["Visualization Manager"]["Displays"] if "Topic" in d}
    assert set(displays) == {"/" + T.PLAN_MARKERS, "/" + T.SIM_MARKERS}
    for name, topic in displays.items():
        q = T.TOPICS[name[1:]][1]
        assert q.transient_local and topic["Durability Policy"] == "Transient Local"
        assert topic["Reliability Policy"] == "Reliable" and topic["Depth"] >= q.depth
    assert rviz["Visualization Manager"]["Global Options"]["Fixed Frame"] == "shoulder"
    layout = json.loads((share / "foxglove" / "sooc_layout.json").read_text())
    panels = layout["configById"]
    assert set(panels["3D!sooc"]["topics"]) == {"/" + T.PLAN_MARKERS, "/" + T.SIM_MARKERS}
    topics = {p["value"].split(".")[0] for p in panels["Plot!costs"]["paths"]}
    topics |= {panels[k]["topicPath"] for k in panels if k.startswith("RawMessages")}
    assert topics <= {"/" + t for t in T.TOPICS}, topics


def test_a_colcon_workspace_builds_both_packages_and_runs_from_its_install(repo_root, tmp_path):
    """The tracked files as a workspace's src/sooc_ros: `colcon build --base-paths src
    src/sooc_ros/interfaces` builds sooc_interfaces (ament_cmake) and sooc_ros (ament_python);
    with install/setup.bash sourced, Python imports both from the install, `sooc` and the planner
    node run from install/sooc_ros/lib/sooc_ros (what `ros2 run sooc_ros ...` starts), and
    `colcon test` runs the documented subset there, passing."""
    import shutil

    if package_prefix() != Path(sys.prefix):  # (under colcon test itself: not a workspace in a workspace)
        pytest.skip("run by make test: builds a workspace over the venv's prefix")

    files = subprocess.run(["git", "-C", str(repo_root), "ls-files"], capture_output=True, text=True,
                           check=True).stdout.split()
    src = tmp_path / "ws" / "src" / "sooc_ros"
    for f in files:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(repo_root / f, src / f)
    ws, prefix = tmp_path / "ws", Path(sys.prefix)
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix), CMAKE_PREFIX_PATH=str(prefix),
               PATH=f"{prefix / 'bin'}:{os.environ['PATH']}")
    r = subprocess.run([str(prefix / "bin" / "colcon"), "build", "--base-paths", "src", "src/sooc_ros/interfaces",
                        "--cmake-args", f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF"],
                       cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    assert "2 packages finished" in r.stdout, r.stdout[-2000:]
    lib = ws / "install" / "sooc_ros" / "lib" / "sooc_ros"
    script = (f"source {ws / 'install' / 'setup.bash'} && "
              "python3 -c 'import sooc_interfaces.action, sooc_ros; print(sooc_interfaces.__file__); print(sooc_ros.__file__)' && "
              f"{lib / 'sooc'} models --json && "
              f"timeout -s INT 8 {lib / 'planner_node'} --ros-args -p task.N:=12; true")
    r = subprocess.run(["bash", "-c", script], cwd=ws, env=env, capture_output=True, text=True, timeout=120)
    lines = r.stdout.splitlines()
    assert all(line.startswith(str(ws / "install")) for line in lines[:2]), r.stdout[-2000:] + r.stderr[-2000:]
    assert '"name": "arm6"' in r.stdout, r.stdout[-2000:]
    assert "sooc_planner ready" in r.stderr + r.stdout and "Traceback" not in r.stderr, r.stderr[-2000:]
    # colcon test, the README's subset: the installed package's tests from the workspace
    script = (f"source {ws / 'install' / 'setup.bash'} && {prefix / 'bin' / 'colcon'} test --packages-select sooc_ros "
              f"--pytest-args {' '.join(COLCON_TEST_SUBSET)} && {prefix / 'bin' / 'colcon'} test-result --verbose")
    r = subprocess.run(["bash", "-c", script], cwd=ws, env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and " 0 errors, 0 failures" in r.stdout, (r.stdout + r.stderr)[-3000:]
    tests = int(r.stdout.split("Summary: ")[-1].split(" tests")[0])
    assert tests >= 10, r.stdout[-2000:]
