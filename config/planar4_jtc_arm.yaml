# jtc_arm for planar4: a simulated ros2_control arm behind a Jazzy joint_trajectory_controller.
# Use with the task configuration:
#   jtc_arm --ros-args --params-file config/planar4.yaml --params-file config/planar4_jtc_arm.yaml
# Effort gains: p = M_jj w^2, d = 2 M_jj w (critically damped joint by joint) with w = 2 pi 6 Hz
# and M_jj the inertia at q0 [1.82, 1.20, 0.72, 0.33] kg m^2, rounded; stable at 500 Hz.
/**/jtc_arm:
  ros__parameters:
    controller_name: arm_controller
    joint_states_topic: /joint_states
    command_interface: position   # or effort
    update_rate: 500.0
    physics_step: 0.001
    joint_states_rate: 500.0
    real_time_factor: 1.0
    engine: mujoco
    allow_nonzero_velocity_at_trajectory_end: false
    constraints:
      goal_time: 0.0
      stopped_velocity_tolerance: 0.01
    gains:
      joint1: {p: 2600.0, d: 137.0}
      joint2: {p: 1700.0, d: 90.0}
      joint3: {p: 1000.0, d: 54.0}
      joint4: {p: 470.0, d: 25.0}
    gravity_compensation: true
    gravity_model_error: 0.05
