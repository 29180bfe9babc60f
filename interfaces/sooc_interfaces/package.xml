<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>sooc_interfaces</name>
  <version>0.1.0</version>
  <description>Messages and the planning action of sooc_ros: a typed plan (controls, predicted
    mean and covariance, the model's output series, cost and solver report), a typed plan status,
    PlanMotion (a plan request with feedback and cancel) and GetPlan (a one-shot plan call).</description>
  <maintainer email="sooc@example.org">sooc_ros maintainers</maintainer>
  <license>Apache-2.0</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>
  <depend>builtin_interfaces</depend>
  <depend>std_msgs</depend>
  <depend>sensor_msgs</depend>
  <depend>action_msgs</depend>
  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
