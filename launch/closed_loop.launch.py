"""The closed loop in one launch: planner + plant simulator + recorder, or a recorded bag's plans
replayed into the simulator instead of the live planner (real ROS 2 installs: `ros2 launch`).

    ros2 launch sooc_ros closed_loop.launch.py
    ros2 launch sooc_ros closed_loop.launch.py namespace:=arm1 bag:=out/arm1
    ros2 launch sooc_ros closed_loop.launch.py replay_bag:=out/run record:=false
    ros2 launch sooc_ros closed_loop.launch.py model:=<a model>
    ros2 launch sooc_ros closed_loop.launch.py autostart:=false   (then `ros2 lifecycle set`)
    ros2 launch sooc_ros closed_loop.launch.py robot:=true rviz:=true

Both nodes start from the model's task file; planner_params / simulator_params (default
config/model_nodes.yaml: only settings every model has) go over it, then model:=.
config/planner.yaml and config/simulator.yaml are the default model's full tables.

robot:=true plays the predicted mean as joint states (plan_player_node) into robot_state_publisher
with the model's URDF (`sooc urdf`), and a static transform world_frame -> the model's frame
(tf2_ros); rviz:=true opens share/sooc_ros/rviz/sooc.rviz. Each starts where its package is
installed, else the launch says which is missing and goes on.
"""
import os
import sys

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, GroupAction, LogInfo, OpaqueFunction
from launch.conditions import IfCondition, UnlessCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution, PythonExpression
from launch_ros.actions import Node, PushRosNamespace
from sooc_ros.models.base import DEFAULT

CONFIG = os.path.join(get_package_share_directory("sooc_ros"), "config")

ARGUMENTS = [  # name, default, description
    ("namespace", "", "namespace of the three nodes and their topics (e.g. arm1)"),
    ("model", DEFAULT, "the model planned and simulated: a built-in one (`sooc models`), an "
                       "installed model's name or package.module:attribute"),
    ("planner_params", os.path.join(CONFIG, "model_nodes.yaml"), "planner parameter file (over the "
                                                                 "model's task file; planner.yaml: the arm's full table)"),
    ("simulator_params", os.path.join(CONFIG, "model_nodes.yaml"), "plant simulator parameter file "
                                                                   "(simulator.yaml: the arm's full table)"),
    ("autostart", "true", "configure and activate the planner and the simulator at start; false: "
                          "managed nodes, brought up with `ros2 lifecycle set <node> configure` and `activate`"),
    ("record", "true", "record every planner and simulator topic into `bag`"),
    ("bag", "out/run", "the bag the recorder writes: a rosbag2 folder, or NAME.mcap for one file (replaced)"),
    ("replay_bag", "", "a recorded bag whose plans (muscle_commands, predicted_mean, "
                       "predicted_covariance) are replayed into the simulator instead of running "
                       "the planner; empty = live planner"),
    ("replay_rate", "1.0", "replay speed factor (with replay_bag)"),
    ("robot", "false", "play the predicted mean into robot_state_publisher with the model's URDF, "
                       "and publish world_frame -> the model's frame (needs robot_state_publisher, tf2_ros)"),
    ("world_frame", "world", "the parent frame of the model's frame (with robot)"),
    ("rviz", "false", "open RViz with share/sooc_ros/rviz/sooc.rviz (needs rviz2)"),
]


def _installed(package: str) -> bool:
    try:
        get_package_share_directory(package)
        return True
    except Exception:  # noqa: BLE001 - PackageNotFoundError and kin: not installed
        return False


def _missing(what: str, package: str) -> LogInfo:
    return LogInfo(msg=f"sooc closed loop: {what} skipped: ROS package {package} is not installed")


def _robot_and_rviz(context):
    """robot:=true / rviz:=true (see the module docstring)."""
    from sooc_ros.models.base import get_model
    from sooc_ros.models.description import describe

    out = []
    if context.perform_substitution(LaunchConfiguration("robot")).lower() == "true":
        model = get_model(context.perform_substitution(LaunchConfiguration("model")))
        world = context.perform_substitution(LaunchConfiguration("world_frame"))
        out.append(Node(package="sooc_ros", executable="plan_player_node", name="sooc_plan_player", output="screen"))
        if model.urdf is None:
            out.append(LogInfo(msg=f"sooc closed loop: model {model.name} has no URDF: no robot_state_publisher"))
        elif _installed("robot_state_publisher"):
            out.append(Node(package="robot_state_publisher", executable="robot_state_publisher", output="screen",
                            parameters=[{"robot_description": describe(model)}],
                            remappings=[("joint_states", "predicted/joint_states")]))
        else:
            out.append(_missing("robot_state_publisher", "robot_state_publisher"))
        if _installed("tf2_ros"):
            out.append(Node(package="tf2_ros", executable="static_transform_publisher", output="screen",
                            arguments=["--frame-id", world, "--child-frame-id", model.frame or model.name]))
        else:
            out.append(_missing(f"the static transform {world} -> {model.frame or model.name}", "tf2_ros"))
    if context.perform_substitution(LaunchConfiguration("rviz")).lower() == "true":
        if _installed("rviz2"):
            rviz = os.path.join(get_package_share_directory("sooc_ros"), "rviz", "sooc.rviz")
            out.append(Node(package="rviz2", executable="rviz2", arguments=["-d", rviz], output="screen"))
        else:
            out.append(_missing("RViz", "rviz2"))
    return [GroupAction([PushRosNamespace(LaunchConfiguration("namespace")), *out])] if out else []


def generate_launch_description():
    ns = LaunchConfiguration("namespace")
    model = LaunchConfiguration("model")
    autostart = LaunchConfiguration("autostart")
    replaying = PythonExpression(["'", LaunchConfiguration("replay_bag"), "' != ''"])
    plan_topics = [PathJoinSubstitution(["/", ns, t]) for t in
                   ("muscle_commands", "predicted_mean", "predicted_covariance")]
    return LaunchDescription([
        *[DeclareLaunchArgument(name, default_value=default, description=desc)
          for name, default, desc in ARGUMENTS],
        GroupAction([
            PushRosNamespace(ns),
            Node(package="sooc_ros", executable="planner_node", name="sooc_planner",
                 parameters=[LaunchConfiguration("planner_params"), {"model": model, "autostart": autostart}], output="screen",
                 condition=UnlessCondition(replaying)),
            Node(package="sooc_ros", executable="plant_simulator_node", name="sooc_plant_simulator",
                 parameters=[LaunchConfiguration("simulator_params"), {"model": model, "autostart": autostart}], output="screen"),
            Node(package="sooc_ros", executable="recorder_node", name="sooc_recorder",
                 parameters=[{"output": LaunchConfiguration("bag")}], output="screen",
                 condition=IfCondition(LaunchConfiguration("record"))),
        ]),
        ExecuteProcess(cmd=[sys.executable, "-m", "sooc_ros.cli", "replay", LaunchConfiguration("replay_bag"),
                            "--rate", LaunchConfiguration("replay_rate"), "--topics", *plan_topics],
                       output="screen", condition=IfCondition(replaying)),
        OpaqueFunction(function=_robot_and_rviz),
        LogInfo(msg=["sooc closed loop: namespace '", ns, "', recording ", LaunchConfiguration("record")]),
    ])
