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

import queue
import threading

import numpy as np
import pinocchio as pin
from geometry_msgs.msg import Point
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA, String
from visualization_msgs.msg import Marker, MarkerArray

from ..core.model.robot import AXES

GOAL_DIAMETER = 0.05  # [m] the goal's sphere: visible next to 1 m links, smaller than a link
ENDPOINT_DIAMETER = 0.03  # [m] the measured endpoint's sphere, smaller than the goal's
LINE_WIDTH = 0.01  # [m] tip paths
PLANNED_SAMPLES = 51  # points of a planned tip path: 20 ms apart for T = 1 s, a smooth line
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
MARKER_BACKLOG = 100  # trials whose markers may wait to be built (a goal's max_trials or so)


def task_to_base(point, axes):
    """A task point [m] along ``axes`` as a 3-D point of the base frame (other axes 0)."""
    point = np.asarray(point, dtype=float)
    if point.shape != (len(axes),):
        raise ValueError(f'a task point needs {len(axes)} coordinates, got {point.shape}')
    full = np.zeros(3)
    for axis, value in zip(axes, point):
        full[AXES[axis]] = value
    return full


def tip_path(robot, q_rows, data=None):
    """Tip positions [m] (k, 3) in the base frame along joint rows ``q_rows`` (k, nq), by
    Pinocchio's forward kinematics in ``data`` (default the robot's; a thread of its own needs
    its own, ``robot.model.createData()``); the rows are checked once, not per row."""
    q_rows = np.asarray(q_rows, dtype=float)
    if q_rows.ndim != 2 or q_rows.shape[1] != robot.nq or not np.all(np.isfinite(q_rows)):
        raise ValueError(f'joint rows must be finite, (k, {robot.nq}), got {q_rows.shape}')
    data = robot.data if data is None else data
    frame = robot.model.getFrameId(robot.tip_frame)
    path = np.empty((len(q_rows), 3))
    for k, q in enumerate(q_rows):
        pin.framesForwardKinematics(robot.model, data, q)
        path[k] = data.oMf[frame].translation
    return path


def planned_tip_path(problem, theta, samples=PLANNED_SAMPLES, data=None):
    """The tip [m] (samples, 3) on the model over [0, T] for ``theta`` (``data``: as for
    :func:`tip_path`)."""
    t = np.linspace(0.0, problem.structure.T, samples)
    q, _, _ = problem.trajectory(np.asarray(theta, dtype=float), t)
    return tip_path(problem.robot, q, data)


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
    marker.points = [Point(x=x, y=y, z=z) for x, y, z in np.asarray(points, float).tolist()]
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
    record); :meth:`trial` queues the markers of a learning curve's entry, which a thread of
    their own builds (with its own Pinocchio data) and publishes: the learner's worker does
    not wait for them (about 5 ms a trial of planar4). A failure here is logged and never
    reaches the learning; beyond MARKER_BACKLOG trials waiting, a trial's markers are
    dropped."""

    def __init__(self, node, setup, urdf_path, tolerance):
        self.node, self.setup, self.tolerance = node, setup, float(tolerance)
        self.publisher = node.create_publisher(MarkerArray, 'learner/markers', MARKERS_QOS)
        self.description = node.create_publisher(String, 'robot_description', DESCRIPTION_QOS)
        with open(urdf_path, encoding='utf-8') as stream:
            self.description.publish(String(data=stream.read()))
        self._last = None
        self._data = setup.robot.model.createData()  # the worker uses the robot's own
        self._queue = queue.Queue(maxsize=MARKER_BACKLOG)
        self._thread = threading.Thread(target=self._publish_queued, name='learner-markers',
                                        daemon=True)
        self._thread.start()

    def recording(self, execute):
        """``execute`` that keeps its last TrialResult for :meth:`trial`."""
        def kept(theta):
            self._last = execute(theta)
            return self._last
        return kept

    def trial(self, problem, goal, trial, entry):
        """Queue the markers of ``entry`` (a TrialEntry), trial number ``trial``."""
        last, rows = self._last, None
        if last is not None and np.array_equal(last.theta, entry.theta):
            rows = measured_rows(last)
        try:
            self._queue.put_nowait((problem, np.array(goal, float), int(trial),
                                    np.array(entry.theta, float),
                                    np.array(entry.endpoint, float), rows))
        except queue.Full:
            self.node.get_logger().warning(f'markers of trial {trial} dropped: '
                                           f'{MARKER_BACKLOG} trials wait for theirs')

    def _publish_queued(self):
        while self.node.context.ok():
            try:
                item = self._queue.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self.publisher.publish(self._markers(*item))
            except Exception as error:  # drawing must never fail a goal
                if self.node.context.ok():
                    self.node.get_logger().error(f'markers of trial {item[2]} not sent: '
                                                 f'{error!r}')

    def _markers(self, problem, goal, trial, theta, endpoint, rows):
        s = self.setup
        axes = s.robot.task_axes
        measured = None if rows is None else tip_path(s.robot, rows, self._data)
        return trial_markers(s.base_frame, self.node.get_clock().now().to_msg(), trial,
                             task_to_base(goal, axes), self.tolerance,
                             planned_tip_path(problem, theta, data=self._data), measured,
                             task_to_base(endpoint, axes))
