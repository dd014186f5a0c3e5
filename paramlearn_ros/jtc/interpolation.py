"""A joint trajectory sampled as a Jazzy joint_trajectory_controller samples it.

Source: ros-controls/ros2_controllers, branch ``jazzy`` (4.42.1),
``joint_trajectory_controller/src/trajectory.cpp``: ``Trajectory::sample`` (l. 109-254),
``interpolate_between_points`` (l. 256-407), ``set_point_before_trajectory_msg``
(l. 50-76). Pure numpy, no ROS; times are integer nanoseconds (as ``rclcpp::Time``), joint
values in the controller's joint order.

Public API:

- :class:`TrajectoryPoints` (frozen): the points of one trajectory, one row per point;
  ``TrajectoryPoints.from_fields(time_from_start, positions, velocities, accelerations,
  effort)`` builds it from per-point sequences (a field may be empty at a point, or
  ``None``: empty at every point) or 2-D arrays, times in seconds. ``reordered(names,
  joints)`` puts the columns of joints ``names`` into the order ``joints``.
- :func:`interpolate(duration, elapsed, a, b)` -> ``(positions, velocities,
  accelerations, effort)`` between two :class:`Waypoint` s: linear when either end lacks
  velocities, cubic with velocities at both ends, quintic with velocities and
  accelerations at both ends; the effort linear; ``elapsed`` clamped to ``[0, duration]``
  (then linear, as the JTC does).
- :class:`Trajectory` (frozen): ``Trajectory.start(points, stamp_ns, now_ns, state)``
  fixes the start (``stamp_ns`` 0: start at ``now_ns``) and the point before the
  trajectory (the current state, from which the first segment runs to the first point);
  ``sample(time_ns)`` -> :class:`Sample` (the desired positions, velocities,
  accelerations and effort, and the segment: ``start_index``, ``end_index``, with
  ``end_index == len(points)`` once past the last point, where the last point is held).

Interpolation degree per segment follows the fields both of its ends carry (positions
only: linear, ``+ velocities``: cubic, ``+ accelerations``: quintic). The point before
the trajectory carries the measured positions and velocities; where the first point has
accelerations and the state has none they are taken as 0 (``set_point_before_...``), so
the first segment uses the same degree as the rest.
"""

from dataclasses import dataclass

import numpy as np

NS = 1_000_000_000  # nanoseconds per second


def seconds_to_ns(seconds):
    """Integer nanoseconds of ``seconds`` (rounded), as a Duration message carries them."""
    return np.rint(np.asarray(seconds, dtype=float) * NS).astype(np.int64)


@dataclass(frozen=True)
class Waypoint:
    """One state: positions (n,), and velocities, accelerations, effort (n,) or None."""

    positions: np.ndarray
    velocities: np.ndarray = None
    accelerations: np.ndarray = None
    effort: np.ndarray = None


def interpolate(duration, elapsed, a, b):
    """(positions, velocities, accelerations, effort) at ``elapsed`` [s] into a segment of
    ``duration`` [s] from Waypoint ``a`` to Waypoint ``b`` (trajectory.cpp l. 256-407).

    Linear unless both ends have velocities (cubic) or velocities and accelerations
    (quintic); an ``elapsed`` outside ``[0, duration]`` is clamped and then linear; the
    effort is linear where both ends have one, else 0; a zero ``duration`` gives the start
    position (linear: the slope 0).
    """
    qa, qb = np.asarray(a.positions, float), np.asarray(b.positions, float)
    has_velocity = a.velocities is not None and b.velocities is not None
    has_accel = a.accelerations is not None and b.accelerations is not None
    s = float(elapsed)
    T = float(duration)
    if s < 0.0:
        s, has_velocity, has_accel = 0.0, False, False
    if s > T:
        s, has_velocity, has_accel = T, False, False
    zero = np.zeros_like(qa)
    effort = zero
    if a.effort is not None and b.effort is not None:
        ea, eb = np.asarray(a.effort, float), np.asarray(b.effort, float)
        effort = ea + (s * (eb - ea) / T if T != 0.0 else zero)
    if not has_velocity and not has_accel:
        slope = (qb - qa) / T if T != 0.0 else zero
        return qa + s * slope, slope, zero.copy(), effort
    va, vb = np.asarray(a.velocities, float), np.asarray(b.velocities, float)
    if has_velocity and not has_accel:
        c2 = c3 = zero
        if T != 0.0:
            c2 = (-3.0 * qa + 3.0 * qb - 2.0 * va * T - vb * T) / T ** 2
            c3 = (2.0 * qa - 2.0 * qb + va * T + vb * T) / T ** 3
        return (qa + va * s + c2 * s ** 2 + c3 * s ** 3,
                va + 2.0 * c2 * s + 3.0 * c3 * s ** 2,
                2.0 * c2 + 6.0 * c3 * s, effort)
    if not has_velocity:  # accelerations without velocities: no branch of the JTC's
        return zero.copy(), zero.copy(), zero.copy(), effort  # applies, all stay 0
    aa, ab = np.asarray(a.accelerations, float), np.asarray(b.accelerations, float)
    c3 = c4 = c5 = zero
    if T != 0.0:
        c3 = (-20.0 * qa + 20.0 * qb - 3.0 * aa * T ** 2 + ab * T ** 2 - 12.0 * va * T
              - 8.0 * vb * T) / (2.0 * T ** 3)
        c4 = (30.0 * qa - 30.0 * qb + 3.0 * aa * T ** 2 - 2.0 * ab * T ** 2 + 16.0 * va * T
              + 14.0 * vb * T) / (2.0 * T ** 4)
        c5 = (-12.0 * qa + 12.0 * qb - aa * T ** 2 + ab * T ** 2 - 6.0 * va * T
              - 6.0 * vb * T) / (2.0 * T ** 5)
    c2 = 0.5 * aa
    return (qa + va * s + c2 * s ** 2 + c3 * s ** 3 + c4 * s ** 4 + c5 * s ** 5,
            va + 2.0 * c2 * s + 3.0 * c3 * s ** 2 + 4.0 * c4 * s ** 3 + 5.0 * c5 * s ** 4,
            2.0 * c2 + 6.0 * c3 * s + 12.0 * c4 * s ** 2 + 20.0 * c5 * s ** 3, effort)


def _per_point(values, count, name):
    """(rows (count, n) float, present (count,) bool) of a field given per point."""
    if values is None:
        return None, np.zeros(count, dtype=bool)
    rows = [np.asarray(v, dtype=float).reshape(-1) for v in values]
    if len(rows) != count:
        raise ValueError(f'{name} has {len(rows)} points, expected {count}')
    return rows, np.array([len(r) > 0 for r in rows], dtype=bool)


@dataclass(frozen=True)
class TrajectoryPoints:
    """The points of one trajectory: ``time_from_start`` (N,) int64 [ns], ``positions``
    (N, n), ``velocities``, ``accelerations``, ``effort`` (N, n) with 0 where a point
    lacks that field, and ``has_velocities``, ``has_accelerations``, ``has_effort`` (N,)
    bool saying which points carry it. Built by :meth:`from_fields` from checked input
    (:func:`~paramlearn_ros.jtc.validation.validate_trajectory` first)."""

    time_from_start: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    effort: np.ndarray
    has_velocities: np.ndarray
    has_accelerations: np.ndarray
    has_effort: np.ndarray

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            getattr(self, name).flags.writeable = False

    @classmethod
    def from_fields(cls, time_from_start, positions, velocities=None, accelerations=None,
                    effort=None, time_in_ns=False):
        """Points from per-point fields (each a sequence of per-point sequences, a 2-D
        array, or None); ``time_from_start`` in seconds (or ns with ``time_in_ns``).
        Every point needs all positions; a non-empty field must have one value per
        joint (ValueError otherwise)."""
        times = np.asarray(time_from_start)
        times = (times.astype(np.int64) if time_in_ns else seconds_to_ns(times)).reshape(-1)
        count = len(times)
        rows, present = _per_point(positions, count, 'positions')
        if rows is None or not np.all(present):
            raise ValueError('every point needs positions')
        n = len(rows[0])
        fields = {}
        for name, values in (('positions', positions), ('velocities', velocities),
                             ('accelerations', accelerations), ('effort', effort)):
            rows, present = _per_point(values, count, name)
            table = np.zeros((count, n))
            if rows is not None:
                for k, row in enumerate(rows):
                    if len(row) and len(row) != n:
                        raise ValueError(f'{name} at point {k} has {len(row)} values, '
                                         f'expected {n}')
                    if len(row):
                        table[k] = row
            fields[name] = table
            if name != 'positions':
                fields['has_' + name] = present
        return cls(time_from_start=times, **fields)

    def __len__(self):
        return len(self.time_from_start)

    @property
    def dof(self):
        return self.positions.shape[1]

    def waypoint(self, k):
        """Point ``k`` as a :class:`Waypoint` (fields it lacks are None)."""
        return Waypoint(self.positions[k],
                        self.velocities[k] if self.has_velocities[k] else None,
                        self.accelerations[k] if self.has_accelerations[k] else None,
                        self.effort[k] if self.has_effort[k] else None)

    def reordered(self, names, joints, hold=None):
        """These points with columns named ``names`` put in the order of ``joints``.

        Joints of ``joints`` missing from ``names`` (a partial goal) take the positions
        ``hold`` [rad] (n,) and velocity, acceleration and effort 0 at every point
        (joint_trajectory_controller.cpp ``fill_partial_goal``, l. 1522-1601); ValueError
        if a name is not a joint, or joints are missing and ``hold`` is None."""
        names, joints = list(names), list(joints)
        unknown = [name for name in names if name not in joints]
        if unknown:
            raise ValueError(f'joints {unknown} are not the controller joints {joints}')
        missing = [j for j in joints if j not in names]
        if missing and hold is None:
            raise ValueError(f'joints {missing} missing and no hold positions')
        count = len(self)
        columns = {}
        for field in ('positions', 'velocities', 'accelerations', 'effort'):
            table = np.zeros((count, len(joints)))
            for index, joint in enumerate(joints):
                if joint in names:
                    table[:, index] = getattr(self, field)[:, names.index(joint)]
                elif field == 'positions':
                    table[:, index] = np.asarray(hold, dtype=float)[index]
            columns[field] = table
        return TrajectoryPoints(self.time_from_start, columns['positions'],
                                columns['velocities'], columns['accelerations'],
                                columns['effort'], self.has_velocities,
                                self.has_accelerations, self.has_effort)

    def last_point(self):
        """The trajectory of its last point alone at time_from_start 0 (what the JTC holds
        after a success, ``set_success_trajectory_point``, l. 1939-1951)."""
        k = len(self) - 1
        return TrajectoryPoints(*(np.zeros(1, dtype=np.int64),) + tuple(
            getattr(self, name)[k:k + 1].copy() for name in
            ('positions', 'velocities', 'accelerations', 'effort', 'has_velocities',
             'has_accelerations', 'has_effort')))


def hold_points(positions, effort=False):
    """A one-point trajectory holding ``positions`` [rad] (the JTC's hold message,
    ``init_hold_position_msg`` / ``set_hold_position``, l. 1839-1849, 2063-2087: no
    velocities on position and effort interfaces, effort 0 on an effort interface)."""
    positions = np.asarray(positions, dtype=float).reshape(1, -1)
    n = positions.shape[1]
    zeros = np.zeros((1, n))
    return TrajectoryPoints(np.zeros(1, dtype=np.int64), positions, zeros, zeros.copy(),
                            zeros.copy(), np.zeros(1, bool), np.zeros(1, bool),
                            np.array([bool(effort)]))


@dataclass(frozen=True)
class Sample:
    """A sampled state: ``positions``, ``velocities``, ``accelerations``, ``effort`` (n,),
    and the segment it fell in: ``start_index``, ``end_index`` (both 0 before the first
    point; ``i, i + 1`` in segment i; ``N - 1, N`` past the last point, N the count)."""

    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    effort: np.ndarray
    start_index: int
    end_index: int


@dataclass(frozen=True)
class Trajectory:
    """A trajectory being executed: its ``points``, its start ``start_ns`` (the time its
    time_from_start counts from) and the state before it (``before``, at ``before_ns``)."""

    points: TrajectoryPoints
    start_ns: int
    before_ns: int
    before: Waypoint

    @classmethod
    def start(cls, points, stamp_ns, now_ns, state):
        """The trajectory of ``points`` first sampled at ``now_ns`` from the current
        ``state`` (a Waypoint: measured positions, velocities, and the commanded effort
        or None); ``stamp_ns`` 0 starts it at ``now_ns`` (trajectory.cpp l. 125-134).
        Velocities and accelerations the state lacks but the first point has are 0."""
        first = points.waypoint(0)
        velocities, accelerations = state.velocities, state.accelerations
        if velocities is None and first.velocities is not None:
            velocities = np.zeros(points.dof)
        if accelerations is None and first.accelerations is not None:
            accelerations = np.zeros(points.dof)
        before = Waypoint(np.asarray(state.positions, float), velocities, accelerations,
                          state.effort)
        start = int(now_ns) if int(stamp_ns) == 0 else int(stamp_ns)
        return cls(points, start, int(now_ns), before)

    @property
    def end_ns(self):
        """When the last point is reached [ns]."""
        return self.start_ns + int(self.points.time_from_start[-1])

    def point_time_ns(self, k):
        """When point ``k`` is reached [ns]."""
        return self.start_ns + int(self.points.time_from_start[k])

    def sample(self, time_ns):
        """The desired state at ``time_ns`` (trajectory.cpp ``sample``, l. 109-254), or
        None before the state the trajectory starts from."""
        time_ns = int(time_ns)
        points = self.points
        if time_ns < self.before_ns:
            return None
        first_ns = self.point_time_ns(0)
        if time_ns < first_ns:  # from the state before the trajectory to its first point
            before = self.before
            if before.effort is None:
                before = Waypoint(before.positions, before.velocities, before.accelerations,
                                  np.zeros(points.dof))
            first = points.waypoint(0)
            if first.effort is None:
                first = Waypoint(first.positions, first.velocities, first.accelerations,
                                 np.zeros(points.dof))
            values = interpolate((first_ns - self.before_ns) / NS,
                                 (time_ns - self.before_ns) / NS, before, first)
            return Sample(*values, 0, 0)
        last = len(points) - 1
        times = points.time_from_start
        # the segment [t_i, t_{i+1}) holding time_ns
        i = int(np.searchsorted(times, time_ns - self.start_ns, side='right')) - 1
        if i < last:
            a, b = points.waypoint(i), points.waypoint(i + 1)
            zeros = np.zeros(points.dof)  # deduce_from_derivatives: effort 0 where absent
            a = Waypoint(a.positions, a.velocities, a.accelerations,
                         zeros if a.effort is None else a.effort)
            b = Waypoint(b.positions, b.velocities, b.accelerations,
                         zeros if b.effort is None else b.effort)
            t0, t1 = self.point_time_ns(i), self.point_time_ns(i + 1)
            values = interpolate((t1 - t0) / NS, (time_ns - t0) / NS, a, b)
            return Sample(*values, i, i + 1)
        return Sample(points.positions[last].copy(), points.velocities[last].copy(),
                      points.accelerations[last].copy(), points.effort[last].copy(),
                      last, last + 1)
