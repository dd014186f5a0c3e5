# planar4 (the paper's arm) learned on a ros2_control joint_trajectory_controller: the
# learner and the store only; the arm is a running JTC (`paramlearn up --arm jtc` starts our
# jtc_arm with config/planar4_jtc_arm.yaml). A JTC stops at the last point, so the structure is
# rest to rest (structure_family resttorest: qd(T) = qdd(T) = 0 for every theta, qd0 = 0).
/**:
  ros__parameters:
    robot_name: planar4
    urdf: planar4.urdf
    tip_frame: tip
    base_frame: base_link
    task_axes: ['x', 'y']  # quoted: rcl's YAML reads a bare y as a boolean
    joint_names: [joint1, joint2, joint3, joint4]
    q0: [1.413716694115407, -2.827433388230814, 2.827433388230814, -2.827433388230814]
    qd0: [0.0, 0.0, 0.0, 0.0]
    structure_family: resttorest
    structure_size: 3
    final_time: 1.0
    cost_weighting: constant
    cost_weights: [4.0, 3.0, 2.0, 1.0]

/**/knowledge_store:
  ros__parameters:
    database: paramlearn_planar4_jtc.db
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
    random_starts: 32
    queue_size: 16
    trial_backend: joint_trajectory
    # What 'ours' learns of the arm's closed loop (the joint error against the reference,
    # validated on held-out goals) is kept across restarts in this file; '' keeps it in
    # memory only. It is refused when the robot, structure or q0 differ.
    robot_memory_file: ''
    controller: /arm_controller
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
    reset_duration: 2.0
    acceleration_limit: 0.0
    dry_run: false
    reset_early: true
