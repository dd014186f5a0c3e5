# jtc_arm for the Franka Emika Panda (pip install '.[robots]'): a simulated ros2_control arm
# behind a Jazzy joint_trajectory_controller named as in franka_ros2 (panda_arm_controller).
# Use with the task configuration:
#   jtc_arm --ros-args --params-file config/panda.yaml --params-file config/panda_jtc_arm.yaml
# Effort gains (Franka's torque interface, gravity compensated by the arm with a 5 % model
# error): joints 1-4 p = M_jj w^2, d = 2 M_jj w with w = 2 pi 6 Hz and M_jj the inertia at
# q0 [0.53, 1.55, 0.98, 0.96] kg m^2; the wrist (M_jj [0.043, 0.054, 0.0067]) at Franka's
# joint impedance example stiffness [250, 150, 50] N m/rad, critically damped, so that a
# 0.5 N m friction leaves at most 0.01 rad; rounded; stable at 1 kHz, also with 1e-4 rad
# encoder noise.
/**/jtc_arm:
  ros__parameters:
    controller_name: panda_arm_controller
    joint_states_topic: /joint_states
    command_interface: effort   # or position
    update_rate: 1000.0
    physics_step: 0.001
    joint_states_rate: 500.0
    real_time_factor: 1.0
    engine: mujoco
    allow_nonzero_velocity_at_trajectory_end: false
    constraints:
      goal_time: 0.0
      stopped_velocity_tolerance: 0.01
    gains:
      panda_joint1: {p: 750.0, d: 40.0}
      panda_joint2: {p: 2200.0, d: 117.0}
      panda_joint3: {p: 1400.0, d: 74.0}
      panda_joint4: {p: 1360.0, d: 72.0}
      panda_joint5: {p: 250.0, d: 6.5}
      panda_joint6: {p: 150.0, d: 5.7}
      panda_joint7: {p: 50.0, d: 1.16}
    gravity_compensation: true
    gravity_model_error: 0.05
