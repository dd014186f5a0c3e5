"""The math of parameterized-control-space learning: pure numerics, no ROS.

By role: :mod:`.model` (the robot model, kinematics and dynamics; the point-to-point
problem and its criteria), :mod:`.structure` (basis functions and structures, eqn 6; P_AB),
:mod:`.sim` (the simulated trial: its step, the closed loop and its tangent, the true
robot), :mod:`.learning` (the paper's algorithms, eqns 24-27; plain; ours; the methods by
name), :mod:`.identification`, :mod:`.knowledge` (knowledge transfer, eqns 11-13, and the
store), :mod:`.evaluation` (yardsticks: the paper's figures, baselines, true optima) and
:mod:`.config` (the parameters as a task setup). The rule of this layer: nothing here
imports rclpy or a message package, directly or through another module; ``nodes``, ``cli``
and ``bench`` build on it.
"""
