cmake_minimum_required(VERSION 3.16)
project(sooc_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(std_msgs REQUIRED)
find_package(sensor_msgs REQUIRED)
find_package(action_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/Plan.msg"
  "msg/PlanStatus.msg"
  "srv/GetPlan.srv"
  "action/PlanMotion.action"
  DEPENDENCIES builtin_interfaces std_msgs sensor_msgs action_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
