# Universal Robots UR5 (example-robot-data, pip install '.[robots]'): 6 revolute joints,
# 3-D point goals for tool0, so 3 redundant degrees of freedom. Start in an elbow-up
# posture well inside the limits; Q = diag M(q(t)) ("energy", §4.2.1).
/**:
  ros__parameters:
    robot_name: ur5
    urdf: example-robot-data://ur_description/urdf/ur5_robot.urdf
    tip_frame: tool0
    base_frame: base_link
    task_axes: ['x', 'y', 'z']  # quoted: rcl's YAML reads a bare y as a boolean
    joint_names: [shoulder_pan_joint, shoulder_lift_joint, elbow_joint, wrist_1_joint,
                  wrist_2_joint, wrist_3_joint]
    q0: [0.0, -1.570796326795, 1.570796326795, -1.570796326795, -1.570796326795, 0.0]
    qd0: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    structure_family: monomial
    structure_size: 3
    final_time: 1.5
    cost_weighting: inertia
    cost_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # The simulator's controller: both the simulator and the learner (whose adaptive
    # method predicts trials with it) read these. PD feedback on the reference: without
    # it an arm whose gravity the model underestimates (scenario mild) falls away.
    step: 0.001
    kp: 100.0
    kd: 20.0

/**/knowledge_store:
  ros__parameters:
    database: paramlearn_ur5.db
    weighting: idw
    neighbours: 8

/**/learner:
  ros__parameters:
    method: ours
    feasible_method: gradient
    endpoint_tolerance: 1.0e-4
    max_trials: 30
    trial_timeout: 10.0
    query_timeout: 1.0
    initial_theta: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    cold_start: feedback
    random_starts: 16
    queue_size: 16
    feedforward_period: 0.01

/**/simulator:
  ros__parameters:
    mass_scale: 1.0
    tip_payload: 0.0
    viscous_friction: 0.0
    real_time: false
