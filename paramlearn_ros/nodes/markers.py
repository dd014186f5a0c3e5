"""``learner/markers`` and ``robot_description``: what RViz (and ``paramlearn view``) draws.

Pure conversions from a trial to a visualization_msgs/MarkerArray in the base frame, one
array per trial:

- ``goal`` (id 0): a sphere of diameter :data:`GOAL_DIAMETER` at the goal;
- ``tolerance`` (id 0): a translucent sphere of diameter 2 * endpoint tolerance at the goal;
- ``planned`` (id = trial): LINE_STRIP of the tip on the model for the trial's theta;
- ``measured`` (id = trial): LINE_STRIP of the tip along the measured joint record (absent
  when the arm reported no record);
- ``endpoint`` (id = trial): a sphere at the measured endpoint.

The first trial of a goal starts with a DELETEALL marker, so the paths of earlier goals go.
:class:`LearnerMarkers` holds the two publishers the learner uses; the rest is numpy in,
messages out.
"""

import numpy as np
from geometry_msgs.msg import Point
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA, String
from visualization_msgs.msg import Marker, MarkerArray

from ..core.model.robot import AXES

GOAL_DIAMETER = 0.05  # [m] the goal's sphere: visible next to 1 m links, smaller than a link
ENDPOINT_DIAMETER = 0.03  # [m] the measured endpoint's sphere, smaller than the goal's
LINE_WIDTH = 0.01  # [m] tip paths
PLANNED_SAMPLES = 101  # points of a planned tip path: 10 ms apart for T = 1 s
COLORS = {  # RGBA in [0, 1]; the view (paramlearn view) uses the same
    'goal': (0.16, 0.78, 0.24, 1.0),
    'tolerance': (0.16, 0.78, 0.24, 0.25),
    'planned': (0.20, 0.43, 0.90, 1.0),
    'measured': (0.86, 0.16, 0.71, 1.0),
    'endpoint': (0.10, 0.10, 0.10, 1.0),
}
# robot_description is latched as by robot_state_publisher: a late subscriber gets it
DESCRIPTION_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
MARKERS_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def task_to_base(point, axes):
    """A task point [m] along ``axes`` as a 3-D point of the base frame (other axes 0)."""
    point = np.asarray(point, dtype=float)
    if point.shape != (len(axes),):
        raise ValueError(f'a task point needs {len(axes)} coordinates, got {point.shape}')
    full = np.zeros(3)
    for axis, value in zip(axes, point):
        full[AXES[axis]] = value
    return full


def tip_path(robot, q_rows):
    """Tip positions [m] (k, 3) in the base frame along joint rows ``q_rows`` (k, nq)."""
    q_rows = np.asarray(q_rows, dtype=float)
    if q_rows.ndim != 2 or q_rows.shape[1] != robot.nq:
        raise ValueError(f'joint rows must be (k, {robot.nq}), got {q_rows.shape}')
    return np.array([robot.tip_position(q) for q in q_rows]).reshape(-1, 3)


def planned_tip_path(problem, theta, samples=PLANNED_SAMPLES):
    """The tip [m] (samples, 3) on the model over [0, T] for ``theta``."""
    t = np.linspace(0.0, problem.structure.T, samples)
    q, _, _ = problem.trajectory(np.asarray(theta, dtype=float), t)
    return tip_path(problem.robot, q)


def _color(name):
    r, g, b, a = COLORS[name]
    return ColorRGBA(r=r, g=g, b=b, a=a)


def _marker(frame, stamp, namespace, marker_id, kind):
    marker = Marker()
    marker.header.frame_id, marker.header.stamp = frame, stamp
    marker.ns, marker.id, marker.type, marker.action = namespace, marker_id, kind, Marker.ADD
    marker.pose.orientation.w = 1.0
    marker.color = _color(namespace)
    return marker


def _sphere(frame, stamp, namespace, marker_id, position, diameter):
    marker = _marker(frame, stamp, namespace, marker_id, Marker.SPHERE)
    marker.pose.position.x, marker.pose.position.y, marker.pose.position.z = map(
        float, position)
    marker.scale.x = marker.scale.y = marker.scale.z = float(diameter)
    return marker


def _strip(frame, stamp, namespace, marker_id, points):
    marker = _marker(frame, stamp, namespace, marker_id, Marker.LINE_STRIP)
    marker.scale.x = LINE_WIDTH
    marker.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in points]
    return marker


def trial_markers(frame, stamp, trial, goal, tolerance, planned, measured, endpoint):
    """The MarkerArray of trial number ``trial`` (1 for a goal's first) of a goal.

    ``goal``, ``endpoint``: 3-D points [m] of the base frame ``frame``; ``tolerance`` [m]
    the endpoint tolerance; ``planned``, ``measured``: tip paths (k, 3) [m], ``measured``
    None when no record came back. ``stamp``: builtin_interfaces/Time of the markers."""
    if int(trial) < 1:
        raise ValueError(f'trials count from 1, got {trial}')
    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f'the tolerance must be positive, got {tolerance}')
    markers = []
    if int(trial) == 1:
        clear = Marker()
        clear.header.frame_id, clear.header.stamp = frame, stamp
        clear.action = Marker.DELETEALL
        markers.append(clear)
    markers += [_sphere(frame, stamp, 'goal', 0, goal, GOAL_DIAMETER),
                _sphere(frame, stamp, 'tolerance', 0, goal, 2.0 * tolerance),
                _strip(frame, stamp, 'planned', int(trial), planned)]
    if measured is not None:
        markers.append(_strip(frame, stamp, 'measured', int(trial), measured))
    markers.append(_sphere(frame, stamp, 'endpoint', int(trial), endpoint, ENDPOINT_DIAMETER))
    return MarkerArray(markers=markers)


def measured_rows(result):
    """The measured joint rows (k, nq) of a TrialResult: its record's, else None."""
    record = getattr(result, 'record', None)
    q = getattr(record, 'q', None)
    return None if q is None or len(q) == 0 else np.asarray(q, dtype=float)


class LearnerMarkers:
    """The learner's ``robot_description`` (latched URDF text) and ``learner/markers``.

    :meth:`recording` wraps a trial executor to keep the last TrialResult (its measured
    record); :meth:`trial` publishes the markers of a learning curve's entry. A failure
    here is logged and never reaches the learning."""

    def __init__(self, node, setup, urdf_path, tolerance):
        self.node, self.setup, self.tolerance = node, setup, float(tolerance)
        self.publisher = node.create_publisher(MarkerArray, 'learner/markers', MARKERS_QOS)
        self.description = node.create_publisher(String, 'robot_description', DESCRIPTION_QOS)
        with open(urdf_path, encoding='utf-8') as stream:
            self.description.publish(String(data=stream.read()))
        self._last = None

    def recording(self, execute):
        """``execute`` that keeps its last TrialResult for :meth:`trial`."""
        def kept(theta):
            self._last = execute(theta)
            return self._last
        return kept

    def trial(self, problem, goal, trial, entry):
        """Publish the markers of ``entry`` (a TrialEntry), trial number ``trial``."""
        try:
            s, last = self.setup, self._last
            axes = s.robot.task_axes
            rows = None
            if last is not None and np.array_equal(last.theta, entry.theta):
                rows = measured_rows(last)
            measured = None if rows is None else tip_path(s.robot, rows)
            self.publisher.publish(trial_markers(
                s.base_frame, self.node.get_clock().now().to_msg(), trial,
                task_to_base(goal, axes), self.tolerance,
                planned_tip_path(problem, entry.theta), measured,
                task_to_base(entry.endpoint, axes)))
        except Exception as error:  # drawing must never fail a goal
            self.node.get_logger().error(f'markers of trial {trial} not sent: {error!r}')
