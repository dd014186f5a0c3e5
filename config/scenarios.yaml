# Plant mismatch scenarios (issue 4), applied to the simulator's plant only, never to the
# learner's model: RobotModel.perturbed(mass_scale, tip_payload, viscous_friction), i.e. the
# simulator parameters of the same names. Link masses and inertias are scaled by mass_scale,
# tip_payload [kg] is a point mass at the tip frame, viscous_friction [N m s/rad] acts on
# every joint.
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
