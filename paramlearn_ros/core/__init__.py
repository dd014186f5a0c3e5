"""The math of parameterized-control-space learning: pure numerics, no ROS.

Basis functions and structures (eqn 6), the point-to-point problem and its criteria, the
paper's learning algorithms (eqns 24-27), knowledge transfer (eqns 11-13), the simulator's
plant, identification and adaptation. The rule of this layer: nothing here imports rclpy
or a message package, directly or through another module; ``nodes`` and ``cli`` build on it.
"""
