cmake_minimum_required(VERSION 3.16)
project(paramlearn_interfaces)

find_package(ament_cmake REQUIRED)
find_package(rosidl_default_generators REQUIRED)
find_package(geometry_msgs REQUIRED)
find_package(action_msgs REQUIRED)
find_package(builtin_interfaces REQUIRED)

rosidl_generate_interfaces(${PROJECT_NAME}
  srv/QueryKnowledge.srv
  srv/StoreTask.srv
  srv/CancelGoal.srv
  action/LearnGoal.action
  DEPENDENCIES builtin_interfaces geometry_msgs action_msgs
)

# The PyPI rosidl wheels' include directories (cmake/wheel_include_dirs.cmake, control_msgs's
# module, linked here: a copy of the package gets the file)
include(cmake/wheel_include_dirs.cmake)
replace_wheel_include_dirs()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
