"""view: the browser page of ``paramlearn view`` (viser), fed from the running system.

Only subscribes and calls: ``robot_description`` (std_msgs/String, transient local: the
robot drawn from its URDF), ``learner/status`` (states, learning curve, trials per goal),
``learner/markers`` (goal, tolerance, planned and measured tip paths, endpoint per trial),
``trial_record`` (the simulator's measured motion of a trial, played back) and
``joint_states`` (the arm's live motion: shown, and a trial's motion where no record
comes); the ``learn_goal`` action (a goal from the page, cancel) and the services
``knowledge_store/goals`` (the learned goals, coloured by cost) and the learner's
``get_parameters`` (its method). The learner never waits for it: every subscription is a
reader more on topics the learner publishes anyway, and the page is served from viser's
own threads. Parameters: ``port``, ``host``.
"""

import functools
import json
import math
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from paramlearn_interfaces.action import LearnGoal
from rclpy.action import ActionClient
from rclpy.parameter_client import AsyncParameterClient
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from ..view.scene import Motion, ViewScene
from .markers import DESCRIPTION_QOS, MARKERS_QOS
from .ros_common import TRIAL_REPLY_QOS, declare, run_node
from .ros_messages import FINAL_STATES, STATUS_QOS, StampSequence, point_message, status_fields

GOALS_PERIOD_S = 2.0  # [s] the learned goals are asked for this often while none is pending
KEPT_JOINT_STATES = 20_000  # joint_states kept for a trial's motion (~3 min at 100 Hz)
# [s] a goal from the page that no learner has answered this long is reported on the page:
# its request went to a learn_goal server that is gone (a killed learner's is listed until
# its lease ends, ~20 s, and a request sent to it is lost) or none took it. 10 s: what
# LearnerClient.learn waits for an answer by default; checked every GOALS_PERIOD_S.
GOAL_ANSWER_S = 10.0


def guarded(callback):
    """A subscription callback whose failure on a malformed message is logged: the view
    carries on."""
    @functools.wraps(callback)
    def run(self, message):
        try:
            callback(self, message)
        except Exception as error:  # any malformed input: never take the view down
            self.get_logger().error(f'{callback.__name__}: message ignored: {error!r}')
    return run


def marker_paths(array):
    """{ns: [(id, points (k, 3) or position (3,), scale.x)]} of a MarkerArray; 'clear' True
    when it starts with DELETEALL (a goal's first trial)."""
    found = {'clear': any(m.action == Marker.DELETEALL for m in array.markers)}
    for m in array.markers:
        if m.action != Marker.ADD:
            continue
        if m.type == Marker.LINE_STRIP:
            value = np.array([[p.x, p.y, p.z] for p in m.points]).reshape(-1, 3)
        else:
            value = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z])
        found.setdefault(m.ns, []).append((m.id, value, m.scale.x))
    return found


def motion_of_record(message):
    """A Motion of a trial_record JointTrajectory (time_from_start, positions)."""
    t = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in message.points]
    return Motion(message.joint_names, t, [list(p.positions) for p in message.points])


def status_text(status, robot, method):
    """The panel's status (markdown) of a learner/status dict."""
    error, cost = status.get('endpoint_error'), status.get('cost')
    lines = [f"**{status.get('state', '?')}** goal {status.get('goal')}",
             f"trials {status.get('trials', 0)}, endpoint error "
             f"{_number(error, '.2e')} m, J_c {_number(cost, '.4f')}"]
    if status.get('reason'):
        lines.append(f"reason: {status['reason']}")
    lines.append(f'robot {robot or "?"}, method {method or "?"}')
    return '  \n'.join(lines)


def _number(value, spec):
    return format(value, spec) if isinstance(value, (int, float)) and math.isfinite(
        value) else '-'


class ViewNode(Node):
    """Serves the page and keeps it in step with the system."""

    def __init__(self, **kwargs):
        super().__init__('view', **kwargs)
        self.port = declare(self, 'port', 8080, 'TCP port of the page (http://host:port).')
        self.host = declare(self, 'host', '127.0.0.1',
                            'Address the page is served on (127.0.0.1: this machine only).')
        if not 0 < self.port < 65536:
            raise ValueError(f'port must be in 1 .. 65535, got {self.port}')
        self.scene = ViewScene(self.port, self.host, self._send_goal, self._cancel)
        self.robot, self.method = None, None
        self._lock = threading.Lock()
        self._goal_id = None
        self._markers, self._statuses = {}, {}  # trial number -> of the current goal
        self._record, self._joint_states = None, []
        self._handle = None
        self._unanswered = None  # (future, monotonic time) of the goal sent from the page
        self.latencies = []  # [s] from the learner's report of a trial to its drawing
        self.ids = StampSequence(self.get_clock())
        self.create_subscription(String, 'robot_description', self.on_description,
                                 DESCRIPTION_QOS)
        self.create_subscription(DiagnosticArray, 'learner/status', self.on_status,
                                 STATUS_QOS)
        self.create_subscription(MarkerArray, 'learner/markers', self.on_markers, MARKERS_QOS)
        self.create_subscription(JointTrajectory, 'trial_record', self.on_record,
                                 TRIAL_REPLY_QOS)
        self.create_subscription(JointState, 'joint_states', self.on_joint_states, 10)
        self.action = ActionClient(self, LearnGoal, 'learn_goal')
        self.goals_client = self.create_client(Trigger, 'knowledge_store/goals')
        self._goals_future = None
        self._parameters = AsyncParameterClient(self, 'learner')
        self._method_future = None
        self.create_timer(GOALS_PERIOD_S, self._ask)
        self.get_logger().info(f'the view is on http://{self.host}:{self.port}')

    # ---------------------------------------------------------------- inputs
    @guarded
    def on_description(self, message):
        try:
            self.scene.set_robot(message.data)
        except ValueError as error:
            self.get_logger().error(str(error))
            self.scene.set_status(f'**no robot**: {error}')

    @guarded
    def on_record(self, message):
        try:
            record = motion_of_record(message)
        except ValueError as error:
            self.get_logger().warning(f'a trial_record not shown: {error}')
            return
        with self._lock:
            self._record = record

    @guarded
    def on_joint_states(self, message):
        if len(message.name) != len(message.position):
            return
        now = time.monotonic()
        with self._lock:
            self._joint_states.append((now, list(message.name), list(message.position)))
            del self._joint_states[:-KEPT_JOINT_STATES]
        self.scene.show_joints(message.name, message.position)

    @guarded
    def on_status(self, message):
        status = status_fields(message)
        if message.status and message.status[0].hardware_id:
            self.robot = message.status[0].hardware_id
        state, trials = status.get('state'), status.get('trials')
        self.scene.set_status(status_text(status, self.robot, self.method))
        if state in FINAL_STATES:
            self._goals_future = None  # a converged goal: ask the store at once
            self._ask()
            if status.get('goal_id') == self._goal_id or trials:
                self.scene.finish_goal(self._goal_point(status), state, trials or 0,
                                       _float(status.get('cost')))
            if self._handle is not None and status.get('goal_id') == self._action_goal_id():
                self._handle = None
            return
        if not isinstance(trials, int) or trials < 1:
            return
        with self._lock:
            if status.get('goal_id') != self._goal_id:
                self._goal_id = status.get('goal_id')
                self._statuses = {}
                self._markers = {k: v for k, v in self._markers.items() if k <= trials}
            stamp = message.header.stamp  # the learner's clock when it reported the trial
            self._statuses[trials] = (status, stamp.sec + 1e-9 * stamp.nanosec)
        self._show(trials)

    @guarded
    def on_markers(self, message):
        found = marker_paths(message)
        planned = found.get('planned', [])
        if not planned:
            return
        trial = planned[0][0]
        with self._lock:
            if found['clear']:
                self._markers = {}
            self._markers[trial] = found
        self._show(trial)

    # ---------------------------------------------------------------- drawing
    def _show(self, trial):
        """Draw trial ``trial`` once its status and its markers are both in."""
        with self._lock:
            if trial not in self._statuses or trial not in self._markers:
                return
            (status, arrived), found = self._statuses.pop(trial), self._markers.pop(trial)
            motion, self._record = self._record, None
            if motion is None:
                motion = self._joint_motion()
            self._joint_states = []
        goal = found.get('goal', [(0, None, 0.0)])[0][1]
        tolerance = found.get('tolerance', [(0, None, 0.0)])[0][2] / 2.0
        if trial == 1 and goal is not None:
            self.scene.new_goal(goal, tolerance)
        measured = found.get('measured', [(0, None, 0.0)])[0][1]
        endpoint = found.get('endpoint', [(0, goal, 0.0)])[0][1]
        self.scene.add_trial({'trial': trial, 'phase': status['state'],
                              'error': _float(status.get('endpoint_error')),
                              'cost': _float(status.get('cost')),
                              'planned': found['planned'][0][1], 'measured': measured,
                              'endpoint': endpoint, 'motion': motion})
        self.latencies.append(self.get_clock().now().nanoseconds * 1e-9 - arrived)
        self.get_logger().info(f'trial {trial} drawn {1e3 * self.latencies[-1]:.1f} ms after '
                               'the learner reported it')

    def _joint_motion(self):
        """The motion of the joint_states since the last trial was drawn (None: too few)."""
        if len(self._joint_states) < 2:
            return None
        names = self._joint_states[-1][1]
        rows = [(t, q) for t, n, q in self._joint_states if n == names]
        try:
            return Motion(names, [t for t, _ in rows], [q for _, q in rows])
        except ValueError:
            return None

    def _goal_point(self, status):
        """The 3-D goal of a final status: the markers' goal of that goal, else the task
        coordinates on the first axes."""
        goal = status.get('goal')
        if not isinstance(goal, list) or not all(isinstance(v, (int, float)) for v in goal):
            return np.zeros(3)
        if self.scene.goal is not None and status.get('goal_id') == self._goal_id:
            return self.scene.goal
        return np.array((list(map(float, goal)) + [0.0, 0.0, 0.0])[:3])

    # ---------------------------------------------------------------- services
    def _ask(self):
        """The store's learned goals and the learner's method, without waiting; a goal
        from the page unanswered for GOAL_ANSWER_S reported."""
        self._check_answer()
        if self._goals_future is None and self.goals_client.service_is_ready():
            self._goals_future = self.goals_client.call_async(Trigger.Request())
            self._goals_future.add_done_callback(self._on_goals)
        if self.method is None and self._method_future is None and \
                self._parameters.services_are_ready():
            self._method_future = self._parameters.get_parameters(['method'])
            self._method_future.add_done_callback(self._on_method)

    def _on_goals(self, future):
        answer = future.result()
        if answer is None or not answer.success:
            return
        try:
            listing = json.loads(answer.message)
            axes = listing['axes']
            goals = np.zeros((len(listing['goals']), 3))
            for k, axis in enumerate(axes):
                goals[:, 'xyz'.index(axis)] = [g[k] for g in listing['goals']]
            self.scene.set_learned(goals, np.array(listing['costs'], dtype=float))
        except (ValueError, KeyError, IndexError, TypeError) as error:
            self.get_logger().warning(f'knowledge_store/goals not understood: {error}')
        finally:
            self._goals_future = None if self._goals_future is future else self._goals_future

    def _on_method(self, future):
        answer = future.result()
        if answer is not None and answer.values:
            self.method = answer.values[0].string_value or None

    # ---------------------------------------------------------------- action
    def _send_goal(self, point):
        """A goal from the page (3-D, base frame [m]) on learn_goal; False when no learner
        serves it."""
        if not self.action.server_is_ready():
            self.scene.set_status('**no learner** serves learn_goal')
            return False
        request = LearnGoal.Goal()
        request.goal = point_message([float(v) for v in point], '', self.ids.next())
        sent = self.action.send_goal_async(request)
        with self._lock:
            self._unanswered = (sent, time.monotonic())
        sent.add_done_callback(self._on_goal_response)
        return True

    def _check_answer(self):
        """Say on the page when the goal sent from it has had no answer for GOAL_ANSWER_S
        (the user can send it again)."""
        with self._lock:
            pending = self._unanswered
            late = (pending is not None and not pending[0].done()
                    and time.monotonic() - pending[1] > GOAL_ANSWER_S)
            if late:
                self._unanswered = None
        if late:
            self.scene.set_status(f'**no answer**: no learner took the goal within '
                                  f'{GOAL_ANSWER_S:g} s (one restarting?): send it again')

    def _on_goal_response(self, future):
        with self._lock:
            if self._unanswered is not None and self._unanswered[0] is future:
                self._unanswered = None
        handle = future.result()
        if handle is None or not handle.accepted:
            self.scene.set_status('**rejected**: the learner refused the goal')
            return
        self._handle = handle

    def _action_goal_id(self):
        return None if self._handle is None else bytes(self._handle.goal_id.uuid).hex()

    def _cancel(self):
        """Cancel the goal sent from the page (after the trial in flight)."""
        if self._handle is not None:
            self._handle.cancel_goal_async()

    def destroy_node(self):
        self.scene.close()
        if self.latencies:
            self.get_logger().info(
                f'{len(self.latencies)} trials drawn, report to drawing median '
                f'{1e3 * float(np.median(self.latencies)):.1f} ms, max '
                f'{1e3 * max(self.latencies):.1f} ms')
        self.action.destroy()
        return super().destroy_node()


def _float(value):
    return float(value) if isinstance(value, (int, float)) else float('nan')


def main(args=None):
    run_node(ViewNode, args)


if __name__ == '__main__':
    main()
