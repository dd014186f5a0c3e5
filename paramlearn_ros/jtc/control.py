"""The command a Jazzy joint_trajectory_controller writes on an effort interface.

Source: ros-controls/ros2_controllers, branch ``jazzy`` (4.42.1),
``joint_trajectory_controller/src/joint_trajectory_controller.cpp`` ``update`` l. 409-427
(effort command = ``ff_velocity_scale * v_next + effort_next + PID(e, e_dot, period)``,
``v_next``, ``effort_next`` the trajectory sampled one update period ahead, ``e``,
``e_dot`` the position and velocity errors desired - measured now), and
ros-controls/control_toolbox, branch ``jazzy`` (4.11.0), ``src/pid.cpp``
``compute_command`` with the default 'legacy' anti-windup: ``i_term += i dt e`` and the
command ``p e + clamp(i_term, i_clamp_min, i_clamp_max) + d e_dot``, clamped to
``[u_clamp_min, u_clamp_max]`` (the error deadband, default 0, is not modelled). Pure
numpy, no ROS.

Public API:

- :class:`PidGains` (frozen): per joint (n,) ``p``, ``i``, ``d``, ``i_clamp_min``,
  ``i_clamp_max``, ``u_clamp_min``, ``u_clamp_max``, ``ff_velocity_scale``;
  ``PidGains.of(n, **values)`` broadcasts scalars and checks them.
- :func:`pid_command(gains, i_term, error, error_dot, dt)` -> ``(command, i_term)``
  [N m], the new integral state (n,).
- :func:`effort_command(gains, i_term, error, error_dot, dt, velocity_next,
  effort_next)` -> ``(command, i_term)``: the JTC's effort command.
"""

from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class PidGains:
    """Per-joint PID gains [N m/rad, N m/(rad s), N m s/rad], integral and output clamps
    [N m], velocity feed-forward scale [N m s/rad] (the JTC's ``gains.<joint>.*``)."""

    p: np.ndarray
    i: np.ndarray
    d: np.ndarray
    i_clamp_min: np.ndarray
    i_clamp_max: np.ndarray
    u_clamp_min: np.ndarray
    u_clamp_max: np.ndarray
    ff_velocity_scale: np.ndarray

    @classmethod
    def of(cls, n, p=0.0, i=0.0, d=0.0, i_clamp_min=-np.inf, i_clamp_max=np.inf,
           u_clamp_min=-np.inf, u_clamp_max=np.inf, ff_velocity_scale=0.0):
        """Gains for ``n`` joints (scalars broadcast); ValueError on NaN, infinite
        p, i, d or feed-forward, or a clamp whose min exceeds its max."""
        values = {name: np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
                  for name, value in dict(p=p, i=i, d=d, i_clamp_min=i_clamp_min,
                                          i_clamp_max=i_clamp_max, u_clamp_min=u_clamp_min,
                                          u_clamp_max=u_clamp_max,
                                          ff_velocity_scale=ff_velocity_scale).items()}
        for name, value in values.items():
            if np.any(np.isnan(value)):
                raise ValueError(f'gain {name} must not be NaN')
        for name in ('p', 'i', 'd', 'ff_velocity_scale'):
            if not np.all(np.isfinite(values[name])):
                raise ValueError(f'gain {name} must be finite')
        if np.any(values['i_clamp_min'] > values['i_clamp_max']) or np.any(
                values['u_clamp_min'] > values['u_clamp_max']):
            raise ValueError('a clamp has min > max')
        return cls(**values)

    def __post_init__(self):
        for item in fields(self):
            getattr(self, item.name).flags.writeable = False


def pid_command(gains, i_term, error, error_dot, dt):
    """(command [N m], i_term) of control_toolbox's Pid with legacy anti-windup; dt [s] 0
    returns the command of the integral alone (the Pid then changes nothing)."""
    error, error_dot = np.asarray(error, float), np.asarray(error_dot, float)
    i_term = np.asarray(i_term, dtype=float)
    if dt < 0:
        raise ValueError('dt must be >= 0')
    if dt > 0:
        i_term = i_term + gains.i * dt * error
    command = (gains.p * error + np.clip(i_term, gains.i_clamp_min, gains.i_clamp_max)
               + gains.d * error_dot)
    return np.clip(command, gains.u_clamp_min, gains.u_clamp_max), i_term


def effort_command(gains, i_term, error, error_dot, dt, velocity_next, effort_next):
    """(effort command [N m], i_term): ``ff_velocity_scale * velocity_next + effort_next
    + PID`` (joint_trajectory_controller.cpp l. 417-425)."""
    pid, i_term = pid_command(gains, i_term, error, error_dot, dt)
    return (gains.ff_velocity_scale * np.asarray(velocity_next, float)
            + np.asarray(effort_next, float) + pid), i_term
