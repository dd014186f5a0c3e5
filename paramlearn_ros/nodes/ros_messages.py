"""Message helpers that need neither Pinocchio nor the numerical core: ids, points, status
values and the QoS of the goal and status topics (the client imports only these)."""

import io
import json
import math

from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile,
                       ReliabilityPolicy, qos_profile_action_status_default)

try:  # rclpy's C++ executor (experimental in Jazzy's rclpy 7.1)
    from rclpy.experimental import EventsExecutor
except ImportError:  # an older rclpy
    EventsExecutor = None

AXIS_FIELDS = ('x', 'y', 'z')

# ``goal`` and ``learner/status``: reliable, and a history of 1000 on both ends, so a burst of
# 1000 goals (or of their 1000 final statuses) is neither overwritten in the writer's history
# before it is acknowledged nor in the reader's before its callback takes it.
GOAL_QOS = QoSProfile(depth=1000, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE)
STATUS_QOS = GOAL_QOS
# The store's services, on both ends: the default service QoS keeps 10 requests, so a burst
# of calls would lose all but the first few.
SERVICE_QOS = GOAL_QOS
# The learn_goal action, on both ends (ActionServer and ActionClient keyword arguments):
# rclpy's defaults keep 10 goal, cancel and result requests (and responses) and 10 feedback
# messages, so a burst of goals from several clients lost all but the first few. The status
# topic keeps rclpy's (transient local, the latest only): each message is the whole list of
# the server's goals, superseding the one before; 1000 kept would be 1000 lists.
ACTION_SERVER_QOS = {'goal_service_qos_profile': GOAL_QOS,
                     'result_service_qos_profile': GOAL_QOS,
                     'cancel_service_qos_profile': GOAL_QOS,
                     'feedback_pub_qos_profile': GOAL_QOS,
                     'status_pub_qos_profile': qos_profile_action_status_default}
ACTION_CLIENT_QOS = {'goal_service_qos_profile': GOAL_QOS,
                     'result_service_qos_profile': GOAL_QOS,
                     'cancel_service_qos_profile': GOAL_QOS,
                     'feedback_sub_qos_profile': GOAL_QOS,
                     'status_sub_qos_profile': qos_profile_action_status_default}
# ``learner/instance``: the learner process's heartbeat, a message every HEARTBEAT_S from a
# thread of its own with its instance id (new with every process), its start time and a
# beat count; transient local (a late subscriber gets the latest beat at once). A client
# takes the learner started last as the one serving (the start times order them, whatever
# order beats arrive in) and gives a goal up when its learner is replaced by a later one or
# has sent no beat for LearnerClient's SILENT_S. 0.5 s: a client's verdict on a killed
# learner comes a few beats after the kill, well within the 10 s asked, at a cost of 2
# small messages a second.
HEARTBEAT_S = 0.5
INSTANCE_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)

FINAL_STATES = ('converged', 'failed', 'canceled', 'rejected')
DUPLICATE = 'duplicate goal id'  # the reason a goal under an id already seen is rejected
TEXT_KEYS = ('goal_id', 'state', 'reason')


def fast_executor(context=None):
    """An executor that hands a message to its callback in about 10 us: rclpy's
    EventsExecutor; a SingleThreadedExecutor (about 0.2 ms a callback, it rebuilds its wait
    set each time) where rclpy has none, or where stderr is no file (EventsExecutor enables
    faulthandler on it; pytest's capture is such a stderr)."""
    if EventsExecutor is not None:
        try:
            return EventsExecutor(context=context)
        except io.UnsupportedOperation:
            pass
    return SingleThreadedExecutor(context=context)


class StampSequence:
    """Unique, increasing stamps from a node's clock: the correlation ids of requests."""

    def __init__(self, clock):
        self._clock = clock
        self._last = 0

    def next(self):
        now = max(self._clock.now().nanoseconds, self._last + 1)
        self._last = now
        return Time(sec=now // 1_000_000_000, nanosec=now % 1_000_000_000)


def phase_field(phase):
    """The ``learner/status`` key of a goal's compute so far in ``phase`` [s, wall]."""
    return f'phase_{phase}_s'


def goal_request_topic(action):
    """The DDS topic of an action's goal requests (its ``send_goal`` service's request
    topic as rmw_fastrtps names it) for the fully resolved action name ``action``: a name
    for ``get_subscriptions_info_by_topic(..., no_mangle=True)``."""
    return f'rq{action}/_action/send_goalRequest'


def stamp_id(stamp):
    return f'{stamp.sec}.{stamp.nanosec:09d}'


def stamp_key(stamp):
    return (int(stamp.sec), int(stamp.nanosec))


def xyz(position):
    """x, y, z [m] of a task or 3-D position; missing axes are 0."""
    return (list(map(float, position)) + [0.0] * (3 - len(position)))[:3]


def point_message(position, frame_id, stamp):
    """PointStamped from a task or 3-D position [m] (:func:`xyz`)."""
    message = PointStamped()
    message.header.frame_id = frame_id
    message.header.stamp = stamp
    message.point.x, message.point.y, message.point.z = xyz(position)
    return message


def goal_coordinates(message, axes, base_frame):
    """The task coordinates [m] of a goal PointStamped along ``axes``; ValueError unless they
    are finite, the frame is empty or ``base_frame``, and every other coordinate is 0."""
    values = {a: getattr(message.point, a) for a in AXIS_FIELDS}
    if not all(math.isfinite(v) for v in values.values()):
        raise ValueError('goal is not finite')
    if message.header.frame_id not in ('', base_frame):
        raise ValueError(f'goal frame {message.header.frame_id!r} is not the base frame '
                         f'{base_frame!r}')
    off_axis = {a: v for a, v in values.items() if a not in axes and v != 0.0}
    if off_axis:
        raise ValueError(f'goal coordinates {off_axis} are off the task axes '
                         f'{"".join(axes)} and must be 0')
    return [values[a] for a in axes]


def diagnostic_values(array):
    """{key: value} of the first status of a DiagnosticArray."""
    if not array.status:
        return {}
    return {kv.key: kv.value for kv in array.status[0].values}


def parse_value(text):
    """A status value back to a number or list where it is one."""
    try:
        return json.loads(text.replace('nan', 'NaN'))
    except ValueError:
        return text


def status_fields(array):
    """The values of a ``learner/status`` message, numbers and lists parsed."""
    return {k: v if k in TEXT_KEYS else parse_value(v)
            for k, v in diagnostic_values(array).items()}
