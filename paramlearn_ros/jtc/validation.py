"""A trajectory checked as a Jazzy joint_trajectory_controller checks it at the goal response.

Source: ros-controls/ros2_controllers, branch ``jazzy`` (4.42.1),
``joint_trajectory_controller/src/joint_trajectory_controller.cpp``
``validate_trajectory_msg`` (l. 1671-1816) and ``validate_trajectory_point_field``
(l. 1652-1669). The JTC runs it on every action goal (``goal_received_callback``,
l. 1401-1421: a failure is a REJECT at the goal response, with no result and no error code,
the reason in the controller's log only) and on every message of its ``joint_trajectory``
topic (l. 1385-1399: a failure drops the message). Pure Python and numpy, no ROS.

Public API:

- :func:`validate_trajectory(joint_names, time_from_start, positions, velocities=None,
  accelerations=None, effort=None, *, controller_joints, stamp=0.0, now=None,
  allow_partial_joints_goal=False, allow_nonzero_velocity_at_trajectory_end=False,
  effort_command_interface=False, strict=True)` -> ``None`` when the JTC would accept
  the trajectory, else the reason (a str, the first failed check, in the JTC's order and
  words). ``positions``, ``velocities``, ``accelerations``, ``effort``: per point, a
  sequence of values (empty: that field absent at that point), as a 2-D array (one row per
  point) or None (absent at every point); ``time_from_start`` [s] per point;
  ``stamp`` [s] the ``header.stamp`` (0: start now), ``now`` [s] the controller's clock.
- :data:`FINAL_VELOCITY_TOLERANCE` [rad/s]: the largest |velocity| of the last point the
  JTC takes as zero (``std::numeric_limits<float>::epsilon()``, 1.19e-7).

The checks, in order: the number of joint names equals the controller's (unless partial
goals are allowed); joint names not empty; points not empty; every name a controller
joint; the last point's velocities within FINAL_VELOCITY_TOLERANCE of 0 (unless
``allow_nonzero_velocity_at_trajectory_end``); a nonzero stamp: ``stamp + last
time_from_start`` not before ``now``; per point: ``time_from_start`` strictly increasing
(compared in nanoseconds, as Durations), positions one per joint name, velocities and
accelerations empty or one per name, no effort unless the command interface is effort.
``strict`` adds, after the JTC's own checks, three it does not make (it accepts such
trajectories and then commands garbage): no joint name twice, every value finite, an
effort field empty or one value per name.
"""

import numpy as np

FINAL_VELOCITY_TOLERANCE = float(np.finfo(np.float32).eps)  # [rad/s] float epsilon, l. 1721
NS = 1_000_000_000


def _points(values, count, name):
    """A list of ``count`` 1-D float arrays (one per point) of a field; ValueError if the
    field does not give one entry per point."""
    if values is None:
        return [np.zeros(0) for _ in range(count)]
    rows = [np.asarray(v, dtype=float).reshape(-1) for v in values]
    if len(rows) != count:
        raise ValueError(f'{name} gives {len(rows)} points for {count} times')
    return rows


def validate_trajectory(joint_names, time_from_start, positions, velocities=None,
                        accelerations=None, effort=None, *, controller_joints, stamp=0.0,
                        now=None, allow_partial_joints_goal=False,
                        allow_nonzero_velocity_at_trajectory_end=False,
                        effort_command_interface=False, strict=True):
    """None if a Jazzy JTC with joints ``controller_joints`` accepts this trajectory, else
    the reason it rejects it (module docstring: the checks and their order)."""
    joint_names = [str(name) for name in joint_names]
    controller_joints = [str(name) for name in controller_joints]
    times = np.asarray(time_from_start, dtype=float).reshape(-1)
    count = len(times)
    try:
        fields = {name: _points(values, count, name) for name, values in
                  (('positions', positions), ('velocities', velocities),
                   ('accelerations', accelerations), ('effort', effort))}
    except ValueError as error:
        return str(error)
    if not allow_partial_joints_goal and len(joint_names) != len(controller_joints):
        return ("Joints on incoming trajectory don't match the controller joints "
                f'({len(joint_names)} names for {len(controller_joints)} joints).')
    if not joint_names:
        return 'Empty joint names on incoming trajectory.'
    if count == 0:
        return 'Empty trajectory received.'
    for name in joint_names:
        if name not in controller_joints:
            return f"Incoming joint {name} doesn't match the controller's joints."
    if not allow_nonzero_velocity_at_trajectory_end:
        last = fields['velocities'][-1]
        for i, value in enumerate(last):
            if abs(value) > FINAL_VELOCITY_TOLERANCE:
                joint = joint_names[i] if i < len(joint_names) else f'#{i}'
                return (f'Velocity of last trajectory point of joint {joint} is not zero: '
                        f'{value:.15f}')
    if float(stamp) != 0.0:
        if now is None:
            raise ValueError('a trajectory with a nonzero stamp needs now to be checked')
        end_ns = int(round(float(stamp) * NS)) + int(round(times[-1] * NS))
        if end_ns < int(round(float(now) * NS)):
            return (f'Received trajectory with non-zero start time ({float(stamp):f}) that '
                    f'ends in the past ({end_ns / NS:f})')
    times_ns = np.rint(times * NS).astype(np.int64)
    size = len(joint_names)
    for i in range(count):
        if i > 0 and times_ns[i] <= times_ns[i - 1]:
            return (f'Time between points {i - 1} and {i} is not strictly increasing, it is '
                    f'{times_ns[i - 1] / NS:f} and {times_ns[i] / NS:f} respectively')
        for name, allow_empty in (('positions', False), ('velocities', True),
                                  ('accelerations', True)):
            values = fields[name][i]
            if not (allow_empty and len(values) == 0) and len(values) != size:
                return (f'Mismatch between joint_names size ({size}) and {name} '
                        f'({len(values)}) at point #{i}.')
        if not effort_command_interface and len(fields['effort'][i]):
            return ("Trajectories with effort fields are only supported for controllers "
                    "using the 'effort' command interface.")
    if strict:
        repeated = sorted({name for name in joint_names if joint_names.count(name) > 1})
        if repeated:
            return f'joint names {repeated} appear more than once'
        if not np.all(np.isfinite(times)):
            return 'time_from_start must be finite'
        for name, rows in fields.items():
            for i, values in enumerate(rows):
                if not np.all(np.isfinite(values)):
                    return f'{name} at point #{i} are not all finite'
        if effort_command_interface:
            for i, values in enumerate(fields['effort']):
                if len(values) not in (0, size):
                    return (f'Mismatch between joint_names size ({size}) and effort '
                            f'({len(values)}) at point #{i}.')
    return None
