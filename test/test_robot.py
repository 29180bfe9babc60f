"""Robot descriptions and the predicted mean as joint states: the models' URDFs parse with
urdfdom's check_urdf (the parser robot_state_publisher uses) and their kinematics, computed by
yourdfpy from the URDF alone, put the arm's hand and the chain's masses where the models do;
plan_player_node plays the newest predicted_mean on predicted/joint_states with the URDF's
joint names, along the plan's mean."""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from procutil import tool

from sooc_ros.models.base import get_model
from sooc_ros.models.tasks import load_arm
from sooc_ros.models.description import describe
from sooc_ros.models.urdf import movable_joints
from sooc_ros.playback import Playback, PlayerConfig

yourdfpy = pytest.importorskip("yourdfpy")


def _load(tmp_path, text: str, name: str):
    path = tmp_path / f"{name}.urdf"
    path.write_text(text)
    return path, yourdfpy.URDF.load(str(path), load_meshes=False, build_collision_scene_graph=False,
                                    load_collision_meshes=False)


def _check_urdf(path: Path) -> str:
    out = subprocess.run([tool("check_urdf"), str(path)], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def test_the_arms_urdf_is_its_kinematics(tmp_path):
    """check_urdf parses the chain shoulder -> upper_arm -> forearm -> hand; at 50 random joint
    angles the URDF's hand and elbow frames are the model's hand (arm.hand_np) and elbow."""
    from sooc_ros.models.arm6 import arm_points

    path, robot = _load(tmp_path, describe(get_model("arm6")), "arm6")
    out = _check_urdf(path)
    assert "root Link: shoulder has 1 child(ren)" in out and "child(1):  hand" in out
    assert robot.actuated_joint_names == ["shoulder", "elbow"]
    arm = load_arm("arm6.yaml")
    rng = np.random.default_rng(3)
    for q in rng.uniform(-np.pi, np.pi, (50, 2)):
        robot.update_cfg({"shoulder": q[0], "elbow": q[1]})
        hand, elbow = robot.get_transform("hand", "shoulder"), robot.get_transform("forearm", "shoulder")
        np.testing.assert_allclose(hand[:2, 3], arm.hand_np(q), atol=1e-12)
        np.testing.assert_allclose(elbow[:2, 3], arm_points(arm, q)[1], atol=1e-12)
        assert abs(hand[2, 3]) < 1e-15


def test_the_chains_urdf_moves_each_mass_by_its_state(tmp_path):
    """k = 5: five prismatic joints x1..x5 from the wall; mass i sits at its rest position plus
    x_i. The chain's velocities are JointState positions too, but no joints (left out)."""
    from sooc_ros.models.chain import SPACING

    path, robot = _load(tmp_path, describe(get_model("chain"), task={"k": 5}), "chain5")
    assert "root Link: wall has 5 child(ren)" in _check_urdf(path)
    assert robot.actuated_joint_names == [f"x{i}" for i in range(1, 6)]
    x = np.random.default_rng(4).uniform(-0.05, 0.05, 5)
    robot.update_cfg({f"x{i + 1}": v for i, v in enumerate(x)})
    for i in range(5):
        np.testing.assert_allclose(robot.get_transform(f"mass{i + 1}", "wall")[:3, 3],
                                   [SPACING * (i + 1) + x[i], 0, 0], atol=1e-12)


def test_a_model_without_a_urdf_and_a_bad_hook_are_refused(capsys):
    """`sooc urdf --model spider` exits 2 with one line; a hook whose joints are not the model's
    JointState names, or that is not XML, is a ModelError naming the model and the hook."""
    from dataclasses import replace

    from sooc_ros.cli import main
    from sooc_ros.models.base import ModelError

    assert main(["urdf", "--model", "spider"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'spider' has no robot description" in err[0]
    arm = get_model("arm6")
    text = describe(arm).replace('name="elbow"', 'name="wrist"')
    with pytest.raises(ModelError, match=r"arm6.*\['shoulder', 'wrist'\].*among its JointState positions"):
        describe(replace(arm, urdf=lambda task, ctx: text))
    with pytest.raises(ModelError, match="arm6.*urdf: not XML"):
        describe(replace(arm, urdf=lambda task, ctx: "<robot>"))
    with pytest.raises(ModelError, match="arm6.*urdf raised ZeroDivisionError"):
        describe(replace(arm, urdf=lambda task, ctx: 1 / 0))
    assert main(["urdf", "--model", "arm6"]) == 0
    assert movable_joints(capsys.readouterr().out) == ["shoulder", "elbow"]


def test_playback_interpolates_loops_and_holds():
    """Playback.at against numpy's interpolation of the mean: real-time factor 0.5, a 0.4 s hold
    after T = 0.6 s, velocities zero while the end pose is held; without loop it stays at the end."""
    t = np.linspace(0, 0.6, 7)
    q = np.stack([np.sin(t), t ** 2], 1)
    pb = Playback(("a", "b"), t, q, np.cos(q))
    cfg = PlayerConfig(real_time_factor=0.5, hold=0.4, loop=True)
    for wall in (0.0, 0.35, 1.0, 1.19, 1.25, 1.5, 2.1):
        tau = (wall * 0.5) % (0.6 + 0.2)
        pos, vel = pb.at(wall, cfg)
        want = min(tau, 0.6)
        np.testing.assert_allclose(pos, [np.interp(want, t, q[:, 0]), np.interp(want, t, q[:, 1])], atol=1e-15)
        assert (np.all(vel == 0) if tau >= 0.6 else np.all(vel != 0))
    once = PlayerConfig(real_time_factor=1.0, loop=False)
    np.testing.assert_allclose(pb.at(100.0, once)[0], q[-1])
    with pytest.raises(ValueError, match="increasing"):
        Playback(("a",), [0.0, 0.0], [[1.0], [2.0]])
    with pytest.raises(ValueError, match="2 positions for 1 names"):
        Playback(("a",), t, q)


def test_the_plan_player_plays_the_predicted_mean_with_the_urdfs_joints():
    """planner_node and plan_player_node: after a plan, predicted/joint_states carries the URDF's
    movable joints, and every position published lies on the plan's mean (the interpolation of
    predicted_mean at some time in [0, T]), covering its start and its end."""
    from rosutil import Client, start_executable, stop
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from sooc_ros import contract as T
    from sooc_ros.nodes import conversions as C
    from sooc_ros.nodes.qos import qos_latched, qos_reliable

    ns = "/player"
    planner = start_executable("planner_node", ros_args=["-r", f"__ns:={ns}", "-p", "task.N:=30"])
    player = start_executable("plan_player_node", ros_args=["-r", f"__ns:={ns}", "-p", "real_time_factor:=2.0",
                                                            "-p", "hold:=0.1", "-p", "publish_rate:=100.0"])
    c = Client("player_client")
    c.subscribe(JointTrajectory, f"{ns}/{T.PREDICTED_MEAN}", qos_latched(1))
    c.subscribe(JointState, f"{ns}/{T.PREDICTED_JOINT_STATES}", qos_reliable(1000))
    pub = c.node.create_publisher(JointState, f"{ns}/{T.INITIAL_STATE}", qos_reliable(10))
    try:
        assert c.wait_for_subscriber(pub)
        assert c.wait_for(lambda: c.node.count_subscribers(f"{ns}/{T.PREDICTED_MEAN}") >= 2, 30)  # us, the player
        req = JointState(name=["shoulder", "elbow"], position=load_arm("arm6.yaml").inverse_kinematics([0, 0.2]).tolist())
        req.header.stamp.sec = 3
        pub.publish(req)
        assert c.wait_for(lambda: bool(c.messages(f"{ns}/{T.PREDICTED_MEAN}")), 300)
        t, q, _ = C.trajectory_arrays(c.messages(f"{ns}/{T.PREDICTED_MEAN}")[-1])
        assert c.wait_for(lambda: len(c.messages(f"{ns}/{T.PREDICTED_JOINT_STATES}")) >= 120, 30)
        states = c.messages(f"{ns}/{T.PREDICTED_JOINT_STATES}")[-100:]
        assert all(list(s.name) == movable_joints(describe(get_model("arm6"))) for s in states)
        fine = np.linspace(0, t[-1], 6001)
        curve = np.stack([np.interp(fine, t, q[:, j]) for j in range(2)], 1)
        where = []
        for s in states:
            d = np.linalg.norm(curve - np.asarray(s.position), axis=1)
            assert d.min() < 1e-3, (s.position, d.min())
            where.append(fine[d.argmin()])
        assert min(where) < 0.1 * t[-1] and max(where) > 0.9 * t[-1]  # a whole loop in 100 states
    finally:
        c.close()
        out = stop(planner) + stop(player)
        assert "Traceback" not in out, out[-3000:]
