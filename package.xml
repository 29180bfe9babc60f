<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>sooc_ros</name>
  <version>0.1.0</version>
  <description>Stochastic optimal open-loop control (SOOC) planning for ROS 2: mean and covariance
    planning with CasADi + Ipopt, a stochastic plant simulator, mcap recording and analysis.</description>
  <maintainer email="sooc_ros@example.com">sooc_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>action_msgs</exec_depend>
  <exec_depend>sooc_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the launch files -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>ros2launch</exec_depend>
  <!-- closed_loop.launch.py robot:=true / rviz:=true start these where installed -->
  <exec_depend>robot_state_publisher</exec_depend>
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>rviz2</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- zstd compression of bags: zstandard, which mcap requires (no rosdep key exists for it) -->
  <!-- pip keys of rosdistro's python.yaml (rosdep installs them with pip) -->
  <exec_depend>casadi-pip</exec_depend>
  <!-- mcap-ros2-support brings the mcap reader and writer with it -->
  <exec_depend>mcap-ros2-support</exec_depend>
  <!-- sweeps on Ray and the Parquet table are the "sweep" extra of setup.py
       (pip install ".[sweep]"): ray and pyarrow, not needed to plan -->
  <!-- the urdf model's adam-robotics and example-robot-data are the "robots" extra of setup.py
       (pip install ".[robots]"; no rosdep key exists for them), not needed by the other models -->

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>
  <test_depend>python3-rosbags-pip</test_depend>
  <test_depend>liburdfdom-tools</test_depend>  <!-- check_urdf; yourdfpy comes from the test extra (pip) -->

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
