"""Safety checks of a trajectory before it is sent to an arm: joint limits and workspace.

A Jazzy joint_trajectory_controller checks none of these (it reads the URDF's velocity
limits only to decelerate on cancel): the sender must. Pure numpy, no ROS.

Public API:

- :func:`check_joint_limits(positions, velocities=None, accelerations=None, *,
  joint_names, lower, upper, velocity_limit=None, acceleration_limit=None)` -> None if
  every sample is within the limits, else the first violation (a str naming the joint,
  the sample, the value and the limit). ``positions`` etc. (N, n), one row per sample;
  ``lower``, ``upper`` [rad] (n,) (non-finite: no bound); ``velocity_limit`` [rad/s],
  ``acceleration_limit`` [rad/s^2]: (n,) or a scalar, > 0 (0, inf or None: no bound).
- :func:`check_workspace(tip_positions, bounds)` -> None if every tip (N, 3) [m] lies in
  the box ``bounds = [x_min, x_max, y_min, y_max, z_min, z_max]`` (empty: no box), else
  the first sample outside it.
"""

import numpy as np


def _bound(value, n, name):
    if value is None:
        return np.full(n, np.inf)
    value = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if np.any(np.isnan(value)) or np.any(value < 0):
        raise ValueError(f'{name} must be >= 0 (0: none)')
    value[value == 0] = np.inf
    return value


def _first_beyond(values, low, high, joint_names, what, unit):
    """The first row, joint where ``values`` (N, n) leave [low, high], as a message."""
    outside = (values < low) | (values > high)
    if not np.any(outside):
        return None
    k, j = np.argwhere(outside)[0]
    return (f'{joint_names[j]}: {what} {values[k, j]:.6g} {unit} at sample {k} outside '
            f'[{low[j]:.6g}, {high[j]:.6g}] {unit}')


def check_joint_limits(positions, velocities=None, accelerations=None, *, joint_names,
                       lower, upper, velocity_limit=None, acceleration_limit=None):
    """None, or the first sample beyond a position, velocity or acceleration limit."""
    positions = np.atleast_2d(np.asarray(positions, dtype=float))
    n = positions.shape[1]
    if len(joint_names) != n:
        raise ValueError(f'{len(joint_names)} joint names for {n} columns')
    for name, values in (('positions', positions), ('velocities', velocities),
                         ('accelerations', accelerations)):
        if values is not None and not np.all(np.isfinite(values)):
            return f'{name} are not all finite'
    lower = np.where(np.isfinite(lower), np.asarray(lower, dtype=float), -np.inf)
    upper = np.where(np.isfinite(upper), np.asarray(upper, dtype=float), np.inf)
    reason = _first_beyond(positions, lower, upper, joint_names, 'position', 'rad')
    if reason:
        return reason
    for values, limit, what, unit in ((velocities, velocity_limit, 'velocity', 'rad/s'),
                                      (accelerations, acceleration_limit, 'acceleration',
                                       'rad/s^2')):
        if values is None:
            continue
        bound = _bound(limit, n, f'{what} limit')
        reason = _first_beyond(np.atleast_2d(np.asarray(values, dtype=float)), -bound, bound,
                               joint_names, what, unit)
        if reason:
            return reason
    return None


def check_workspace(tip_positions, bounds):
    """None, or the first tip position [m] outside the box ``bounds`` (6 values, or empty)."""
    bounds = np.asarray(bounds, dtype=float).reshape(-1)
    if bounds.size == 0:
        return None
    if bounds.size != 6 or np.any(bounds[0::2] > bounds[1::2]):
        raise ValueError('workspace bounds must be [x_min, x_max, y_min, y_max, z_min, z_max]'
                         ' with each min <= max')
    tips = np.atleast_2d(np.asarray(tip_positions, dtype=float))
    outside = (tips < bounds[0::2]) | (tips > bounds[1::2]) | ~np.isfinite(tips)
    if not np.any(outside):
        return None
    k, axis = np.argwhere(outside)[0]
    return (f'the tip leaves the workspace at sample {k}: {"xyz"[axis]} = '
            f'{tips[k, axis]:.6g} m outside [{bounds[2 * axis]:.6g}, '
            f'{bounds[2 * axis + 1]:.6g}] m')
