"""Start the SOOC planner with the package's parameter file (real ROS 2 installs only)."""
import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def generate_launch_description():
    params = os.path.join(get_package_share_directory("sooc_ros"), "config", "planner.yaml")
    return LaunchDescription([
        DeclareLaunchArgument("namespace", default_value="", description="namespace of the planner and its topics"),
        DeclareLaunchArgument("params_file", default_value=params, description="planner parameter file"),
        DeclareLaunchArgument("autostart", default_value="true",
                              description="configure and activate at start; false: a managed node, brought up "
                                          "with `ros2 lifecycle set <node> configure`, then `activate`"),
        Node(package="sooc_ros", executable="planner_node", name="sooc_planner",
             namespace=LaunchConfiguration("namespace"),
             parameters=[LaunchConfiguration("params_file"), {"autostart": LaunchConfiguration("autostart")}],
             output="screen"),
    ])
