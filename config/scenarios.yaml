# True-robot scenarios (issues 4 and 7), applied to the simulator's true robot only, never
# to the learner's model; each key is also a simulator parameter of the same name, and an
# unknown key or a bad value is an error (paramlearn_ros/core/sim/true_robot.py validates them).
#   mass_scale        link masses and inertias times this factor (> 0)
#   tip_payload       point mass at the tip frame [kg]
#   viscous_friction  b qd on every joint [N m s/rad] (a scalar or one per joint)
#   coulomb_friction  c tanh(qd / 0.01 rad/s) [N m] (a scalar or one per joint)
#   link_scale        link lengths times this (a scalar or one per joint, the link it moves):
#                     joint placements, tip frame and centres of mass; inertias kept
#                     consistent (times the factor squared): a kinematic calibration error
#   torque_lag        first-order actuator lag [s]; torque_delay: pure delay [s], whole steps
#   encoder_noise     sigma of the measured joint positions [rad]; the controller then
#                     estimates velocities by backward differences of the encoder,
#                     low-passed at velocity_filter [Hz] (default 50, critically damped
#                     second order; 0 = raw differences; below 1 / (2 step)); the
#                     recorded qd and qdd stay the raw differences
#   endpoint_noise    sigma of the measured tip position per axis [m]
#   torque_noise      relative sigma of the recorded torques
#   noise_seed        the noise of trial k is drawn from (noise_seed, k)
#   engine            pinocchio (default) or mujoco: the same URDF integrated by MuJoCo,
#                     with joint damping [N m s/rad], armature [kg m^2], frictionloss
#                     [N m] and stiffness [N m/rad], a joint spring about q = 0 (mujoco only)
# Omitted keys keep the nominal value (1 for the scales, 0 otherwise).
nominal:
  mass_scale: 1.0
  tip_payload: 0.0
  viscous_friction: 0.0
mild:
  mass_scale: 1.1
  tip_payload: 0.2
  viscous_friction: 0.05
severe:
  mass_scale: 1.2
  tip_payload: 0.5
  viscous_friction: 0.3
# Effects outside the identification model of issue 4 (issue 7's table, bench robust).
coulomb_0.5:
  coulomb_friction: 0.5
coulomb_2:
  coulomb_friction: 2.0
links_2pct:
  link_scale: 1.02
lag_10ms:
  torque_lag: 0.01
mild_noisy:
  mass_scale: 1.1
  tip_payload: 0.2
  viscous_friction: 0.05
  encoder_noise: 1.0e-4
  endpoint_noise: 1.0e-4
  torque_noise: 0.01
mild_encoder_1e-6:
  mass_scale: 1.1
  tip_payload: 0.2
  viscous_friction: 0.05
  encoder_noise: 1.0e-6
severe_everything:
  mass_scale: 1.2
  tip_payload: 0.5
  viscous_friction: 0.3
  coulomb_friction: 0.5
  link_scale: 1.02
  torque_lag: 0.01
  encoder_noise: 1.0e-4
  endpoint_noise: 1.0e-4
  torque_noise: 0.01
# An independent physics engine as the true robot.
mujoco:
  engine: mujoco
  damping: 0.05
  armature: 0.01
  frictionloss: 0.1
# Effects no identification model of ours represents, on the independent engine: a joint
# spring (stiffness, N m/rad about the zero position) and heavier sensor noise; left to the
# measured-endpoint correction, which must never end worse than plain endpoint learning.
spring_10:
  engine: mujoco
  stiffness: 10.0
noisy_heavy:
  engine: mujoco
  encoder_noise: 2.0e-4
  endpoint_noise: 1.0e-4
  torque_noise: 0.05
