# The paper's example (Lunde & Balchen 1989, §5): 4-link planar arm, unit links, T = 1 s,
# q0 = [0.45, -0.90, 0.90, -0.90] pi, monomial degree 2 per joint, Q = diag(4, 3, 2, 1).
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
    structure_family: monomial
    structure_size: 3
    final_time: 1.0
    cost_weighting: constant
    cost_weights: [4.0, 3.0, 2.0, 1.0]
    # The simulator's controller: both the simulator and the learner (whose adaptive
    # method predicts trials with it) read these.
    step: 0.001
    kp: 0.0
    kd: 0.0

/**/knowledge_store:
  ros__parameters:
    database: paramlearn_knowledge.db
    weighting: idw
    neighbours: 8

/**/learner:
  ros__parameters:
    method: ours
    feasible_method: gradient
    endpoint_tolerance: 1.0e-4
    max_trials: 30
    trial_timeout: 5.0
    query_timeout: 1.0
    initial_theta: [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0, -1.0, -1.0, -1.0, 1.0, 1.0, 1.0]
    cold_start: feedback
    random_starts: 32
    queue_size: 16
    feedforward_period: 0.01

/**/simulator:
  ros__parameters:
    mass_scale: 1.0
    tip_payload: 0.0
    viscous_friction: 0.0
    real_time: false
