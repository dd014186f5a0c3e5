"""Path and goal tolerances of a Jazzy joint_trajectory_controller, and its result codes.

Source: ros-controls/ros2_controllers, branch ``jazzy`` (4.42.1),
``joint_trajectory_controller/include/joint_trajectory_controller/tolerances.hpp``
(``get_segment_tolerances`` from parameters l. 95-127 and from a goal l. 165-288,
``resolve_tolerance_source`` l. 129-154, ``check_state_tolerance_per_joint`` l. 297-344)
and ``src/joint_trajectory_controller.cpp`` ``update`` (l. 371-407: which check applies
when; l. 456-577: what follows). Pure numpy, no ROS.

Public API:

- Result codes (control_msgs/action/FollowJointTrajectory): :data:`SUCCESSFUL` 0,
  :data:`INVALID_GOAL` -1 (a Jazzy JTC sends it only for a goal preempted by a new one or
  cut by a deactivation), :data:`INVALID_JOINTS` -2 and :data:`OLD_HEADER_TIMESTAMP` -3
  (ROS 1; never sent), :data:`PATH_TOLERANCE_VIOLATED` -4, :data:`GOAL_TOLERANCE_VIOLATED`
  -5; :data:`ERROR_NAMES` maps each to its name.
- :class:`StateTolerance` (position, velocity, acceleration; 0: not checked) and
  :class:`SegmentTolerances` (``state``: per joint during the motion, ``goal``: per joint
  at the end, ``goal_time`` [s]: how long after the last point's time the goal may take
  to be reached; 0: not checked, the goal may wait forever).
- :func:`default_tolerances(joints, trajectory, goal, goal_time,
  stopped_velocity_tolerance)` -> SegmentTolerances from the controller's parameters
  (``constraints.<joint>.trajectory``, ``.goal``, ``constraints.goal_time``,
  ``constraints.stopped_velocity_tolerance``; the last is every joint's goal velocity
  tolerance).
- :func:`resolve_tolerance(default, value)` -> the tolerance a goal's value gives: > 0
  itself, 0 the default, -1 (within float epsilon) 0 = "erased", not checked; any other
  negative value raises ValueError.
- :func:`goal_tolerances(defaults, joints, goal_time_tolerance, path_tolerance,
  goal_tolerance)` -> ``(SegmentTolerances, problem)``: a goal's tolerances over the
  defaults (``path_tolerance``, ``goal_tolerance``: sequences of ``(name, position,
  velocity, acceleration)``); ``problem`` None, or why the goal's tolerances were dropped
  for the defaults (an illegal value, an unknown joint: the JTC logs it and runs the goal
  on the defaults; an illegal ``goal_time_tolerance`` drops all of them).
- :func:`within(error_positions, error_velocities, error_accelerations, tolerances)` ->
  (n,) bool, each joint within its StateTolerance (check_state_tolerance_per_joint).
- :func:`update_outcome(...)` -> :class:`Outcome`, the JTC's per-cycle verdict.
"""

from dataclasses import dataclass, field

import numpy as np

SUCCESSFUL = 0
INVALID_GOAL = -1
INVALID_JOINTS = -2
OLD_HEADER_TIMESTAMP = -3
PATH_TOLERANCE_VIOLATED = -4
GOAL_TOLERANCE_VIOLATED = -5
ERROR_NAMES = {SUCCESSFUL: 'SUCCESSFUL', INVALID_GOAL: 'INVALID_GOAL',
               INVALID_JOINTS: 'INVALID_JOINTS', OLD_HEADER_TIMESTAMP: 'OLD_HEADER_TIMESTAMP',
               PATH_TOLERANCE_VIOLATED: 'PATH_TOLERANCE_VIOLATED',
               GOAL_TOLERANCE_VIOLATED: 'GOAL_TOLERANCE_VIOLATED'}
ERASE_VALUE = -1.0  # a goal's tolerance of -1: no tolerance (JointTolerance.msg)
_FLOAT_EPSILON = float(np.finfo(np.float32).eps)
DEFAULT_STOPPED_VELOCITY_TOLERANCE = 0.01  # [rad/s] the parameter's default


@dataclass(frozen=True)
class StateTolerance:
    """|error| bounds of one joint [rad, rad/s, rad/s^2]; 0: that one is not checked."""

    position: float = 0.0
    velocity: float = 0.0
    acceleration: float = 0.0


@dataclass(frozen=True)
class SegmentTolerances:
    """Per joint: ``state`` during the motion, ``goal`` at the end (tuples of
    StateTolerance); ``goal_time`` [s] the time after the last point's that the goal may
    take (0: unlimited)."""

    state: tuple
    goal: tuple
    goal_time: float = 0.0
    state_bounds: np.ndarray = field(init=False, repr=False, compare=False)
    goal_bounds: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        for name, entries in (('state_bounds', self.state), ('goal_bounds', self.goal)):
            bounds = _bounds(entries)
            bounds.flags.writeable = False
            object.__setattr__(self, name, bounds)


def _bounds(tolerances):
    """(n, 3) [position, velocity, acceleration] bounds of StateTolerances."""
    return np.array([[t.position, t.velocity, t.acceleration] for t in tolerances],
                    dtype=float).reshape(-1, 3)


def default_tolerances(joints, trajectory=None, goal=None, goal_time=0.0,
                       stopped_velocity_tolerance=DEFAULT_STOPPED_VELOCITY_TOLERANCE):
    """The controller's tolerances from its parameters: ``trajectory``, ``goal`` {joint:
    position tolerance [rad]} (missing: 0), ``goal_time`` [s] >= 0, and
    ``stopped_velocity_tolerance`` [rad/s], every joint's goal velocity tolerance."""
    trajectory, goal = dict(trajectory or {}), dict(goal or {})
    unknown = sorted((set(trajectory) | set(goal)) - set(joints))
    if unknown:
        raise ValueError(f'tolerances for unknown joints {unknown}')
    if not goal_time >= 0:
        raise ValueError(f'constraints.goal_time must be >= 0, got {goal_time!r}')
    return SegmentTolerances(
        tuple(StateTolerance(float(trajectory.get(j, 0.0))) for j in joints),
        tuple(StateTolerance(float(goal.get(j, 0.0)), float(stopped_velocity_tolerance))
              for j in joints),
        float(goal_time))


def resolve_tolerance(default, value):
    """The tolerance of a goal's ``value`` over ``default`` (resolve_tolerance_source)."""
    value = float(value)
    if value > 0.0:
        return value
    if abs(value - ERASE_VALUE) < _FLOAT_EPSILON:
        return 0.0
    if value < 0.0:
        raise ValueError(f'illegal tolerance value {value:g}')
    return float(default)


def _resolved(default, entry):
    _, position, velocity, acceleration = entry
    return StateTolerance(resolve_tolerance(default.position, position),
                          resolve_tolerance(default.velocity, velocity),
                          resolve_tolerance(default.acceleration, acceleration))


def goal_tolerances(defaults, joints, goal_time_tolerance=0.0, path_tolerance=(),
                    goal_tolerance=()):
    """(tolerances, problem) of a goal over ``defaults`` (module docstring)."""
    joints = list(joints)
    try:
        goal_time = resolve_tolerance(defaults.goal_time, goal_time_tolerance)
    except ValueError:
        return defaults, (f'Specified illegal goal_time_tolerance: {float(goal_time_tolerance):f}.'
                          ' Using default tolerances')
    state, goal = list(defaults.state), list(defaults.goal)
    for kind, entries, table in (('path_tolerance', path_tolerance, state),
                                 ('goal_tolerance', goal_tolerance, goal)):
        for entry in entries:
            name = entry[0]
            if name not in joints:
                return defaults, (f"joint '{name}' specified in goal.{kind} does not exist. "
                                  'Using default tolerances.')
            index = joints.index(name)
            try:
                table[index] = _resolved(table[index], entry)
            except ValueError:
                return defaults, (f"joint '{name}' specified in goal.{kind} has a invalid "
                                  'tolerance. Using default tolerances.')
    return SegmentTolerances(tuple(state), tuple(goal), goal_time), None


def within(error_positions, error_velocities, error_accelerations, tolerances):
    """(n,) bool: each joint's |error| within its StateTolerance of ``tolerances`` (a
    sequence, one per joint, or their (n, 3) bounds); errors [rad, rad/s, rad/s^2],
    None: 0."""
    bounds = tolerances if isinstance(tolerances, np.ndarray) else _bounds(tolerances)
    ok = ~((bounds[:, 0] > 0.0) & (np.abs(error_positions) > bounds[:, 0]))
    for column, errors in ((1, error_velocities), (2, error_accelerations)):
        if errors is not None:
            ok &= ~((bounds[:, column] > 0.0) & (np.abs(errors) > bounds[:, column]))
    return ok


@dataclass(frozen=True)
class Outcome:
    """One control cycle's verdict: ``path_violated`` (a joint left its path tolerance),
    ``outside_goal`` (past the end, a joint outside its goal tolerance),
    ``within_goal_time`` (False once outside the goal longer than goal_time after the
    last point's time), ``at_end`` (past the last point). ``result`` is the goal's end:
    PATH_TOLERANCE_VIOLATED, SUCCESSFUL, GOAL_TOLERANCE_VIOLATED or None (running);
    ``commands`` False when the JTC writes no new command this cycle."""

    path_violated: bool
    outside_goal: bool
    within_goal_time: bool
    at_end: bool

    @property
    def result(self):
        if self.path_violated:
            return PATH_TOLERANCE_VIOLATED
        if self.at_end and not self.outside_goal:
            return SUCCESSFUL
        if self.at_end and not self.within_goal_time:
            return GOAL_TOLERANCE_VIOLATED
        return None

    @property
    def commands(self):
        return not self.path_violated and self.within_goal_time


def update_outcome(error_positions, error_velocities, tolerances, *, before_last_point,
                   first_sample, holding, time_difference, error_accelerations=None):
    """The verdict of one cycle (joint_trajectory_controller.cpp l. 371-407): the path
    tolerance is checked before the last point and on a trajectory's first sample, the
    goal tolerance past the last point, neither while holding; ``time_difference`` [s] is
    the time since the current segment's start point (past the end: since the last
    point's time), compared with ``tolerances.goal_time`` when that is nonzero."""
    checked = not holding
    path_violated = bool(checked and (before_last_point or first_sample) and not np.all(
        within(error_positions, error_velocities, error_accelerations,
               tolerances.state_bounds)))
    outside_goal = bool(checked and not before_last_point and not np.all(
        within(error_positions, error_velocities, error_accelerations,
               tolerances.goal_bounds)))
    within_goal_time = not (outside_goal and tolerances.goal_time != 0.0
                            and time_difference > tolerances.goal_time)
    return Outcome(path_violated, outside_goal, within_goal_time, not before_last_point)
