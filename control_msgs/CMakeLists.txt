# control_msgs: the part of ros-controls/control_msgs (branch jazzy, release 5.8.0) that
# ros2_control's joint_trajectory_controller speaks. The interface files are upstream's,
# unchanged, so their type hashes (RIHS01) are those of a Jazzy control_msgs.
cmake_minimum_required(VERSION 3.16)
project(control_msgs)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(action_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(std_msgs REQUIRED)
find_package(trajectory_msgs REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  action/FollowJointTrajectory.action
  msg/JointComponentTolerance.msg
  msg/JointTolerance.msg
  msg/JointTrajectoryControllerState.msg
  srv/QueryTrajectoryState.srv
  DEPENDENCIES action_msgs builtin_interfaces geometry_msgs std_msgs trajectory_msgs
)

include(cmake/wheel_include_dirs.cmake)
replace_wheel_include_dirs()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
