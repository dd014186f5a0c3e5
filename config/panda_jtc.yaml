# Franka Emika Panda (example-robot-data, pip install '.[robots]') learned on a ros2_control
# joint_trajectory_controller, as franka_ros2 names it (panda_arm_controller): the learner and
# the store only; the arm is a running JTC (`paramlearn up --arm jtc --config
# config/panda_jtc.yaml` starts our jtc_arm with config/panda_jtc_arm.yaml, Franka's torque
# interface). A JTC stops at the last point, so the structure is rest to rest
# (structure_family resttorest: qd(T) = qdd(T) = 0 for every theta, qd0 = 0). The two gripper
# fingers are not the task's: the learner matches the seven arm joints by name in
# /joint_states and never commands the fingers.
/**:
  ros__parameters:
    robot_name: panda
    urdf: example-robot-data://panda_description/urdf/panda.urdf
    tip_frame: panda_hand_tcp
    base_frame: panda_link0
    task_axes: ['x', 'y', 'z']  # quoted: rcl's YAML reads a bare y as a boolean
    locked_joints: [panda_finger_joint1, panda_finger_joint2]
    locked_positions: [0.0, 0.0]
    joint_names: [panda_joint1, panda_joint2, panda_joint3, panda_joint4, panda_joint5,
                  panda_joint6, panda_joint7]
    q0: [0.0, -0.785398163397, 0.0, -2.356194490192, 0.0, 1.570796326795, 0.785398163397]
    qd0: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    structure_family: resttorest
    structure_size: 3
    final_time: 1.5
    cost_weighting: inertia
    cost_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]

/**/knowledge_store:
  ros__parameters:
    database: paramlearn_panda_jtc.db
    weighting: idw
    neighbours: 8

/**/learner:
  ros__parameters:
    method: ours
    endpoint_tolerance: 1.0e-4
    max_trials: 30
    trial_timeout: 20.0
    query_timeout: 1.0
    cold_start: feedback
    random_starts: 16
    queue_size: 16
    trial_backend: joint_trajectory
    # What 'ours' learns of the arm's closed loop (the joint error against the reference,
    # validated on held-out goals) is kept across restarts in this file; '' keeps it in
    # memory only. It is refused when the robot, structure or q0 differ.
    robot_memory_file: ''
    controller: /panda_arm_controller
    joint_states_topic: /joint_states
    trajectory_period: 0.01
    goal_time_tolerance: 0.5
    goal_position_tolerance: 0.05
    path_position_tolerance: 0.5
    endpoint_source: joint_states
    endpoint_time: settled
    settle_velocity: 1.0e-4
    settle_window: 0.1
    settle_timeout: 3.0
    reset_duration: 3.0
    # Franka's smallest joint acceleration limit (panda_joint2, 7.5 rad/s^2; the URDF has
    # none): every trajectory sent, trial or reset, keeps every |qdd| below it.
    acceleration_limit: 7.5
    # The TCP's box in panda_link0 [m]: in front of the robot, above the table (z > 5 cm).
    workspace_bounds: [-0.2, 0.9, -0.7, 0.7, 0.05, 1.1]
    dry_run: false
