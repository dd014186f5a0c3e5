# Franka Emika Panda (example-robot-data, pip install '.[robots]'): 7 arm joints, the two
# gripper fingers locked (a reduced model), 3-D point goals for the TCP. Start in the
# "ready" posture, well inside the limits; Q = diag M(q(t)) ("energy", §4.2.1).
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
    structure_family: monomial
    structure_size: 3
    final_time: 1.5
    cost_weighting: inertia
    cost_weights: [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    # The simulator's controller: both the simulator and the learner (whose adaptive
    # method predicts trials with it) read these. PD feedback on the reference: without
    # it an arm whose gravity the model underestimates (scenario mild) falls away.
    step: 0.001
    kp: 100.0
    kd: 20.0

/**/knowledge_store:
  ros__parameters:
    database: paramlearn_panda.db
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
    initial_theta: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                    0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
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
