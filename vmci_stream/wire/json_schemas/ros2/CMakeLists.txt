cmake_minimum_required(VERSION 3.8)
project(vmci_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(std_msgs REQUIRED)

# msg/ is written by `python -m vmci_stream.wire.ros2_types schemas/ros2/msg` (tests/test_ros2_types.py keeps it
# fresh): the RIHS01 hashes vmci serve puts in its keys are computed from the same definitions.
rosidl_generate_interfaces(${PROJECT_NAME}
  "msg/SegmentEvent.msg"
  "msg/RigStatus.msg"
  DEPENDENCIES std_msgs
)

ament_export_dependencies(rosidl_default_runtime)
ament_package()
