"""The robot and its task: the kinematic and dynamic model, the point-to-point problem and
its criteria."""
