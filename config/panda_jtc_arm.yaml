# jtc_arm for the Franka Emika Panda (pip install '.[robots]'): a simulated ros2_control arm
# behind a Jazzy joint_trajectory_controller named as in franka_ros2 (panda_arm_controller).
# Use with the task configuration:
#   jtc_arm --ros-args --params-file config/panda.yaml --params-file config/panda_jtc_arm.yaml
# The arm has the rotor inertia of a real Panda: armature 0.1 kg m^2 on every joint (as the
# MuJoCo Menagerie's franka_emika_panda model). Without it, poses where the axes of joints 1
# and 3 align leave a mode of their opposite motion with ~0.03 kg m^2 of inertia, and the
# diagonal gains below give it h * max eig(M^-1 D) = 4 at a 2 ms update: the arm oscillated
# at 23 Hz there (3.5 rad/s, GOAL_TOLERANCE_VIOLATED) once the encoder noise's velocity filter
# added its lag. With it, at most 1.0 over q0 +- 0.6 rad (2000 poses), 0.5 at 1 kHz.
# Effort gains (Franka's torque interface, gravity compensated by the arm with a 5 % model
# error): joints 1-4 p = M_jj w^2, d = 2 M_jj w with w = 2 pi 6 Hz and M_jj the inertia at
# q0 with the armature [0.63, 1.65, 1.08, 1.06] kg m^2; the wrist (M_jj [0.143, 0.154,
# 0.107]) at Franka's joint impedance example stiffness [250, 150, 50] N m/rad, critically
# damped, so that a 0.5 N m friction leaves at most 0.01 rad; rounded.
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
    armature: 0.1   # [kg m^2] the rotors' reflected inertia, every joint
    allow_nonzero_velocity_at_trajectory_end: false
    constraints:
      goal_time: 0.0
      stopped_velocity_tolerance: 0.01
    gains:
      panda_joint1: {p: 900.0, d: 48.0}
      panda_joint2: {p: 2350.0, d: 125.0}
      panda_joint3: {p: 1540.0, d: 82.0}
      panda_joint4: {p: 1500.0, d: 80.0}
      panda_joint5: {p: 250.0, d: 12.0}
      panda_joint6: {p: 150.0, d: 9.6}
      panda_joint7: {p: 50.0, d: 4.6}
    gravity_compensation: true
    gravity_model_error: 0.05
