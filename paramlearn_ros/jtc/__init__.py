"""A Jazzy joint_trajectory_controller's semantics as pure functions (numpy, no ROS).

Read from ros-controls/ros2_controllers, branch ``jazzy`` (4.42.1), and
ros-controls/control_toolbox, branch ``jazzy`` (4.11.0); each module names the source
lines it follows. The ``jtc_arm`` node serves them; a client checks with them what a JTC
would do before it sends anything:

- :mod:`.validation`: ``validate_trajectory(...)`` -> None or the reason a JTC rejects a
  trajectory at the goal response (``FINAL_VELOCITY_TOLERANCE``).
- :mod:`.limits`: ``check_joint_limits(...)``, ``check_workspace(...)`` -> None or the
  first violation (checks a JTC does not make).
- :mod:`.tolerances`: result codes (``SUCCESSFUL``, ``INVALID_GOAL``,
  ``PATH_TOLERANCE_VIOLATED``, ``GOAL_TOLERANCE_VIOLATED`` ...), ``default_tolerances``,
  ``goal_tolerances`` (a goal's tolerances over the defaults, -1 / 0 / negative values),
  ``within``, ``update_outcome`` (one control cycle's verdict).
- :mod:`.interpolation`: ``TrajectoryPoints``, ``Trajectory`` (``start``, ``sample``),
  ``interpolate`` (linear / cubic / quintic by the fields given), ``hold_points``.
- :mod:`.control`: ``PidGains``, ``pid_command``, ``effort_command`` (the effort
  interface's command).
"""
