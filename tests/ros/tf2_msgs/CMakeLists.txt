# tf2_msgs/TFMessage alone, for the rclpy harness: the Jazzy wheels on PyPI have no tf2_msgs.
# The definition is Jazzy's, field for field, so the type and its hash are the real ones.
cmake_minimum_required(VERSION 3.8...3.31)
project(tf2_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/TFMessage.msg"
  DEPENDENCIES geometry_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
