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

# The PyPI wheels export imported targets (e.g. geometry_msgs::*__rosidl_generator_py) whose
# Python and NumPy include directories are those of the machine the wheels were built on;
# replace them by this machine's Python3_INCLUDE_DIRS and Python3_NumPy_INCLUDE_DIRS.
find_package(Python3 REQUIRED COMPONENTS Interpreter Development NumPy)
get_property(imported_targets DIRECTORY PROPERTY IMPORTED_TARGETS)
foreach(target IN LISTS imported_targets)
  get_target_property(include_dirs ${target} INTERFACE_INCLUDE_DIRECTORIES)
  if(NOT include_dirs)
    continue()
  endif()
  set(kept "")
  set(foreign FALSE)
  foreach(dir IN LISTS include_dirs)
    if(dir MATCHES "(python3\\.[0-9]+|numpy.*include)$" AND NOT EXISTS "${dir}")
      set(foreign TRUE)
    else()
      list(APPEND kept "${dir}")
    endif()
  endforeach()
  if(foreign)
    set_target_properties(${target} PROPERTIES INTERFACE_INCLUDE_DIRECTORIES
      "${kept};${Python3_INCLUDE_DIRS};${Python3_NumPy_INCLUDE_DIRS}")
  endif()
endforeach()

ament_export_dependencies(rosidl_default_runtime)
ament_package()
