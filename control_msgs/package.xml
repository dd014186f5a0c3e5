<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>control_msgs</name>
  <version>5.8.0</version>
  <description>
    The joint trajectory controller's interfaces of control_msgs (FollowJointTrajectory,
    JointTolerance, JointComponentTolerance, JointTrajectoryControllerState,
    QueryTrajectoryState), built for the venv of paramlearn_ros where no control_msgs package
    exists. The interface files are upstream's, unchanged: ros-controls/control_msgs, branch
    jazzy, release 5.8.0 (commit f901df2662f22a39a06aa04a85a34602c47e3cc0), BSD-3-Clause,
    Copyright ros2_control Development Team (see LICENSE). Not built where a sourced ROS 2
    already provides control_msgs (see README.md).
  </description>
  <maintainer email="dev@paramlearn.invalid">paramlearn_ros developers</maintainer>

  <license>BSD-3-Clause</license>

  <url type="website">https://control.ros.org</url>
  <url type="repository">https://github.com/ros-controls/control_msgs</url>
  <author email="sglaser@willowgarage.com">Stuart Glaser</author>
  <author email="bence.magyar.robotics@gmail.com">Bence Magyar</author>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>action_msgs</depend>
  <depend>builtin_interfaces</depend>
  <depend>geometry_msgs</depend>
  <depend>std_msgs</depend>
  <depend>trajectory_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>

  <member_of_group>rosidl_interface_packages</member_of_group>
  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
