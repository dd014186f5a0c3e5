"""learner: learns the feedforward for every goal by trials on the arm (§4).

Goals come on the ``goal`` topic (PointStamped in the base frame, its stamp the goal id) and
on the ``learn_goal`` action (paramlearn_interfaces/LearnGoal: feedback every trial); both
feed one queue. A cancel (the action's, or ``learner/cancel`` by goal id for either kind) ends
a queued goal at once and the goal being learned after the trial in flight. Each process
beats on ``learner/instance`` every HEARTBEAT_S (its instance id, start time, the beat's send
time and its goal subscription's GID), so that clients see the learner that accepted their
goal die or be replaced, and send a topic goal only once it can reach the learner;
every ``learner/status`` names the instance too (which process has the goal). Per goal: asks the
knowledge store for a first theta (``knowledge_store/query`` service), runs trials through
its trial channel (:mod:`.trial_channel`; the simulator's: ``feedforward`` -> ``endpoint``,
``trial_state``, ``trial_record``, ``simulator/status``), optimizes, and stores the learned
task by the ``knowledge_store/store`` service. Its parameters are one :class:`LearnerConfig`.
``learner/status`` (DiagnosticArray) reports every trial and, exactly once per goal, its final
state: ``converged``, ``failed``, ``canceled`` or ``rejected`` (with the reason).
"""

import collections
import os
import sqlite3
import threading
import time
import uuid

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from paramlearn_interfaces.action import LearnGoal
from paramlearn_interfaces.srv import CancelGoal, QueryKnowledge, StoreTask
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.node import Node

from ..core.knowledge.idw import EXACT_HIT
from ..core.knowledge.outbox import (ACKNOWLEDGED, LATE, REFUSED, STORAGE_UNAVAILABLE,
                                     UNANSWERED, Outbox, OutboxSender)
from ..core.learning.cold_start import feedback_theta
from ..core.learning.memory import RobotMemory
from ..core.learning.methods import inside_limits, run_method
from ..core.learning.timing import PHASES, GoalTimes
from ..core.model.robot import AXES
from ..core.config import resolve_urdf
from .learner_config import declare_learner
from .markers import LearnerMarkers
from .ros_common import (StampSequence, declare_task_setup, diagnostic, point_message,
                         run_node, stamp_id, stamp_key, task_point, theta_labels)
from .ros_messages import (ACTION_SERVER_QOS, DUPLICATE, GOAL_QOS, HEARTBEAT_S, INSTANCE_QOS,
                           SERVICE_QOS, STATUS_QOS, goal_coordinates, goal_request_topic,
                           phase_field)
from .joint_trajectory_channel import JointTrajectoryChannel
from .simulator_channel import SimulatorChannel
from .trial_channel import GoalCanceled, TrialFailure

SHUTDOWN_JOIN_S = 3.0  # a stopping node waits this long for its worker [s]
REMEMBERED_IDS = 100_000  # goal ids kept to refuse duplicates
STORE_GRACE_S = 0.5  # a store reply is awaited this long past the request's deadline [s]
# An action goal's result stays with the action server this long after the goal ended [s]:
# clients ask for it as soon as the goal is accepted (rclpy's ActionClient, LearnerClient), so
# this is for one whose request came late (a burst of 1000 goals queues the requests for
# seconds). rclpy's 900 s kept every goal of a burst in each status message for 15 min.
RESULT_KEEP_S = 120.0
# [s] the longest a canceled action goal's result waits for rclpy to mark it canceling (a
# step of microseconds, on another executor thread); never waited on a single thread
CANCELING_WAIT_S = 0.05


class Goal:
    """A goal of the queue: its id, task point [m] and, from the action, its goal handle."""

    def __init__(self, goal_id, handle=None):
        self.goal_id, self.handle = goal_id, handle
        self.point = None
        self.cancel_requested = False
        self.action_cancel = False  # canceled by the action's own cancel
        self.result = None  # LearnGoal.Result, once final


class GoalQueue:
    """The goals waiting, first in first out, at most ``maxsize``; a waiting goal can be
    taken out (its cancel). Thread-safe."""

    def __init__(self, maxsize):
        self.maxsize = maxsize
        self._items = collections.deque()
        self._ready = threading.Condition()

    def put(self, item):
        """Queue ``item``; False when the queue is full."""
        with self._ready:
            if len(self._items) >= self.maxsize:
                return False
            self._items.append(item)
            self._ready.notify()
            return True

    def get(self, timeout):
        """The first goal, waiting up to ``timeout`` [s] for one; None if none came."""
        with self._ready:
            if not self._items:
                self._ready.wait(timeout)
            return self._items.popleft() if self._items else None

    def remove(self, item):
        """Take ``item`` out; False if it is not waiting (taken to be learned, or never
        queued)."""
        with self._ready:
            try:
                self._items.remove(item)
            except ValueError:
                return False
            return True


class LearnerNode(Node):
    """Turns goals into learned feedforward motions."""

    def __init__(self, **kwargs):
        super().__init__('learner', **kwargs)
        # before anything can take a goal: every goal this process accepts comes after it
        self.started_ns = time.time_ns()
        self.setup = declare_task_setup(self)
        s = self.setup
        self.config = declare_learner(self, s.structure.dim)
        self._labels = theta_labels(s.robot.joint_names, s.structure)
        self._centre, self._reach = self._workspace()
        self.ids = StampSequence(self.get_clock())
        self._stopping = threading.Event()
        self.channel = self._trial_channel()
        self._current = None  # the goal being learned
        self.memory = self._robot_memory()  # what the robot taught 'ours', all goals
        self.goals = GoalQueue(self.config.queue_size)
        self._goal_lock = threading.Lock()
        self._goal_ids = set()
        self._goal_order = collections.deque()  # the REMEMBERED_IDS most recent ids
        self._actions = {}  # uuid bytes -> Goal of the learn_goal action, until its result
        self._open = {}  # goal id -> Goal queued or being learned (the ids cancel takes)
        self.status_pub = self.create_publisher(DiagnosticArray, 'learner/status', STATUS_QOS)
        self.instance = uuid.uuid4().hex  # this process's id in learner/instance
        self.instance_pub = self.create_publisher(DiagnosticArray, 'learner/instance',
                                                  INSTANCE_QOS)
        self.markers = LearnerMarkers(  # learner/markers per trial; robot_description, latched
            self, s, resolve_urdf(self.get_parameter('urdf').value),
            self.config.endpoint_tolerance)
        self.goal_reader = None  # the GID (hex) of the goal subscription, in every beat
        self._subscribe_goals()
        self.query_client = self.create_client(QueryKnowledge, 'knowledge_store/query',
                                               qos_profile=SERVICE_QOS)
        self.store_client = self.create_client(StoreTask, 'knowledge_store/store',
                                               qos_profile=SERVICE_QOS)
        # the GID (hex) of the learn_goal action's goal request reader, in every beat
        self.action_reader = None
        self._serve_actions()
        self.create_service(CancelGoal, 'learner/cancel', self.on_cancel,
                            qos_profile=SERVICE_QOS)
        self.outbox = None if not self.config.outbox_file else OutboxSender(
            Outbox(self.config.outbox_file), self._send_task, self._on_sent).start()
        self._worker = threading.Thread(target=self._work, name='learner', daemon=True)
        self._running = True
        self._worker.start()
        self._heart = threading.Thread(target=self._beat, name='heartbeat', daemon=True)
        self._heart.start()
        self.get_logger().info(f'learning {s.robot_name} goals with {self.config.method}; '
                               f'{s.structure.key}, reach {self._reach:.3f} m')

    def _subscribe_goals(self):
        """The subscription to ``goal``, and its endpoint GID as the graph lists it
        (:attr:`goal_reader`; None when it cannot be told from another's): a volatile writer
        delivers only to the readers it has matched when it publishes, so a client sends a
        goal once its writer has matched this reader, not any reader of the topic (a
        supervisor's, a dead learner's still listed until its lease ends)."""
        self.goal_reader = self._own_reader(
            self.resolve_topic_name('goal'), False,
            lambda: self.create_subscription(PointStamped, 'goal', self.on_goal, GOAL_QOS))

    def _serve_actions(self):
        """The learn_goal action server, and the GID of its goal requests' reader as the
        graph lists it (:attr:`action_reader`; None when it cannot be told from another's):
        the DDS topic ``rq<action>/_action/send_goalRequest`` of the ``send_goal`` service.
        Requests are volatile too (GOAL_QOS): one sent before the client's request writer
        matched this reader never reaches it, and a dead learner's server, listed and
        matched until its lease ends, makes ``server_is_ready`` true meanwhile."""
        def serve():
            self.action_server = ActionServer(
                self, LearnGoal, 'learn_goal', execute_callback=self._action_result,
                goal_callback=self._on_action_request, cancel_callback=self._on_action_cancel,
                handle_accepted_callback=self.on_action_goal,
                result_timeout=int(RESULT_KEEP_S), **ACTION_SERVER_QOS)
        self.action_reader = self._own_reader(
            goal_request_topic(self.resolve_topic_name('learn_goal')), True, serve)

    def _own_reader(self, topic, no_mangle, create):
        """The GID (hex) of the one reader on ``topic`` (a DDS name with ``no_mangle``) of
        this node that ``create()`` made, as the node's own graph lists it right after;
        None when not exactly one new reader of this node is listed."""
        def listed():
            return self.get_subscriptions_info_by_topic(topic, no_mangle=no_mangle)
        before = {bytes(e.endpoint_gid) for e in listed()}
        create()
        mine = [bytes(e.endpoint_gid) for e in listed()
                if bytes(e.endpoint_gid) not in before and e.node_name == self.get_name()
                and e.node_namespace == self.get_namespace()]
        return mine[0].hex() if len(mine) == 1 else None

    def _beat(self):
        """The heartbeat on learner/instance, every HEARTBEAT_S until the node stops: a
        thread of its own, so that neither a burst on the executor nor a long plan on the
        worker delays it (a stopped process, SIGSTOP, beats no more). Each beat carries when
        it was sent (``beat_ns``, the wall clock of ``started_ns``): a client tells a beat
        that waited unread from a fresh one, and a learner alive after another started. It
        names the goal subscription (``goal_reader``: its GID; left out when the learner
        cannot tell its own), which a client's goal writer must have matched before a goal it
        publishes can reach it, and the learn_goal action's goal request reader
        (``action_reader``, likewise) that a client's request writer must have matched
        before a goal it sends on the action can."""
        beat = 0
        while True:
            values = {'instance': self.instance, 'started_ns': self.started_ns, 'beat': beat,
                      'beat_ns': time.time_ns(), 'period_s': HEARTBEAT_S, 'pid': os.getpid()}
            if self.goal_reader is not None:
                values['goal_reader'] = self.goal_reader
            if self.action_reader is not None:
                values['action_reader'] = self.action_reader
            try:
                self.instance_pub.publish(diagnostic(
                    'learner', 'ok', 'alive', values, self.get_clock().now().to_msg(),
                    self.setup.robot_name))
            except RuntimeError as error:  # rclpy's RCLError, InvalidHandle
                if self.context.ok() and not self._stopping.is_set():  # not a shutdown
                    self.get_logger().error(f'heartbeat stopped: {error!r}')
                return
            beat += 1
            if self._stopping.wait(HEARTBEAT_S):
                return

    def _trial_channel(self):
        """The trial channel of ``trial_backend`` (ValueError when the task cannot run on
        it)."""
        c, s = self.config, self.setup
        if c.trial_backend == 'joint_trajectory':
            return JointTrajectoryChannel(self, s, c.joint_trajectory, c.trial_timeout,
                                          c.endpoint_noise)
        return SimulatorChannel(self, s, c.simulator, c.feedforward_period, c.trial_timeout,
                                self.ids, self._reach)

    def _robot_memory(self):
        """The RobotMemory of robot_memory_file when it exists (ValueError when it is not
        this robot's and controller's), else a new one."""
        path, closed_loop = self.config.robot_memory_file, self.channel.closed_loop
        if not path or not os.path.exists(path):
            return RobotMemory(closed_loop)
        memory = RobotMemory.load(path, closed_loop,
                                  self.setup.problem(self.setup.robot.fk(self.setup.q0)))
        model = ('identified plant' if memory.plant else
                 'learned closed loop' if memory.closed_loop is not None else 'nominal model')
        self.get_logger().info(f'robot memory from {path}: {len(memory.learned)} goals '
                               f'learned, {model}' + (f' ({memory.note})' if memory.note else ''))
        return memory

    def _save_memory(self):
        """Keep the robot memory in robot_memory_file (if set); a failure is logged."""
        path = self.config.robot_memory_file
        if not path:
            return
        try:
            self.memory.save(path)
        except OSError as error:
            self.get_logger().error(f'robot memory not saved to {path}: {error}')

    def _workspace(self, samples=4000):
        """Centre (first joint axis) and sampled reach [m] of the tip in task coordinates."""
        robot = self.setup.robot
        rng = np.random.default_rng(0)
        lower = np.maximum(robot.lower, -np.pi)
        upper = np.minimum(robot.upper, np.pi)
        points = np.array([robot.fk(q) for q in rng.uniform(lower, upper, (samples, robot.nq))])
        robot.fk(self.setup.q0)
        first = robot.model.getJointId(robot.joint_names[0])
        origin = robot.data.oMi[first].translation[[AXES[a] for a in robot.task_axes]]
        return origin, 1.02 * float(np.max(np.linalg.norm(points - origin, axis=1)))

    # ---------------------------------------------------------- callbacks
    def on_goal(self, message):
        """A goal from the topic: its stamp is its id (not 0, not seen before)."""
        item = Goal(stamp_id(message.header.stamp))
        reason = None
        if stamp_key(message.header.stamp) == (0, 0):
            reason = 'a goal needs a non-zero header.stamp: it is the goal id'
        elif not self._remember(item.goal_id):
            reason = f'{DUPLICATE} {item.goal_id}'
        self._admit(item, message, reason)

    def _on_action_request(self, request):
        return GoalResponse.ACCEPT if self._running else GoalResponse.REJECT

    def on_action_goal(self, handle):
        """An accepted learn_goal goal: queued like a topic goal (its id: the goal's UUID)."""
        uuid = bytes(handle.goal_id.uuid)
        item = Goal(uuid.hex(), handle)
        with self._goal_lock:
            self._actions[uuid] = item
        self._admit(item, handle.request.goal)

    def _on_action_cancel(self, handle):
        item = self._actions.get(bytes(handle.goal_id.uuid))
        if item is not None:
            item.action_cancel = True  # rclpy marks the handle canceling after this returns
        accepted = item is not None and self._cancel(item) is None
        return CancelResponse.ACCEPT if accepted else CancelResponse.REJECT

    def on_cancel(self, request, response):
        """learner/cancel: the goal of ``request.goal_id`` (topic or action) canceled."""
        with self._goal_lock:
            item = self._open.get(request.goal_id)
        refused = (f'no goal {request.goal_id!r} is queued or being learned' if item is None
                   else self._cancel(item))
        response.accepted, response.reason = refused is None, refused or (
            'canceled' if item.result is not None else 'ends after the trial in flight')
        return response

    def _cancel(self, item):
        """Cancel ``item``: at once while it waits in the queue, after the trial in flight
        when it is being learned; None, or why not."""
        if item.result is not None:
            return f'goal {item.goal_id} is already {item.result.state}'
        item.cancel_requested = True
        if self.goals.remove(item):
            self._final(item, 'canceled', reason='canceled while queued, before its first trial')
        elif item is self._current:
            self.channel.stop_motion()
        return None

    def _action_result(self, handle):
        """The result of a finished action goal (run by the executor after :meth:`_final`)."""
        with self._goal_lock:
            item = self._actions.pop(bytes(handle.goal_id.uuid))
        if item.result.state == 'converged':
            handle.succeed()
        elif item.result.state == 'canceled' and self._canceling(item, handle):
            handle.canceled()
        else:
            handle.abort()
        return item.result

    @staticmethod
    def _canceling(item, handle):
        """True once rclpy marked ``handle`` canceling. A queued goal ends within its
        action cancel's callback, before rclpy marks it: on a multi-threaded executor its
        result may run in the microseconds between, so it waits up to CANCELING_WAIT_S."""
        deadline = time.monotonic() + (CANCELING_WAIT_S if item.action_cancel else 0.0)
        while not handle.is_cancel_requested and time.monotonic() < deadline:
            time.sleep(0.0005)
        return handle.is_cancel_requested

    def _remember(self, goal_id):
        """False if ``goal_id`` was seen among the last REMEMBERED_IDS goal ids."""
        with self._goal_lock:
            if goal_id in self._goal_ids:
                return False
            self._goal_ids.add(goal_id)
            self._goal_order.append(goal_id)
            if len(self._goal_order) > REMEMBERED_IDS:
                self._goal_ids.discard(self._goal_order.popleft())
            return True

    def _admit(self, item, message, reason=None):
        """Queue ``item`` unless ``reason`` or its point ``message`` is refused: a goal off
        the task axes, outside the workspace, or beyond a full queue is rejected."""
        s = self.setup
        item.point = task_point(message, s.robot.task_axes)
        if reason is None:
            try:
                item.point = np.array(goal_coordinates(message, s.robot.task_axes,
                                                       s.base_frame))
                if np.linalg.norm(item.point - self._centre) > self._reach:
                    reason = (f'goal {item.point.tolist()} is outside the reachable '
                              f'workspace (reach {self._reach:.3f} m)')
            except ValueError as error:
                reason = str(error)
        if reason is None:
            with self._goal_lock:
                self._open[item.goal_id] = item
            if self.goals.put(item):
                return
            reason = f'goal queue is full ({self.goals.maxsize} waiting)'
        self.get_logger().warning(f'goal {item.goal_id} rejected: {reason}')
        self._final(item, 'rejected', reason=reason)

    def _work(self):
        while self._running:
            item = self.goals.get(timeout=0.2)
            if item is None:
                continue
            if item.cancel_requested:
                self._final(item, 'canceled', reason='canceled before its first trial')
                continue
            self._current = item
            try:
                self._learn(item)
            except Exception as error:  # a goal must never take the learner down
                self.get_logger().error(f'goal {item.goal_id} failed: {error!r}')
                self._final(item, 'failed', reason=f'internal error: {error}')

    def _learn(self, item):
        goal_id, goal = item.goal_id, item.point
        s = self.setup
        started = time.perf_counter()
        problem = s.problem(goal)
        criterion = s.criterion(problem)
        timings = GoalTimes(started=started)  # the goal's compute, in every status of it
        with timings.phase('knowledge_query'):
            estimate = self._query(goal)

        seen = []

        def on_trial(entry):
            seen.append(entry)
            self.markers.trial(problem, goal, len(seen), entry)
            self._status(goal_id, goal, entry.phase, trials=len(seen),
                         endpoint_error=entry.endpoint_error, cost=entry.cost,
                         theta=entry.theta, **_phase_fields(timings))
            if item.handle is not None:
                item.handle.publish_feedback(LearnGoal.Feedback(
                    trial=len(seen), phase=entry.phase,
                    endpoint_error=float(entry.endpoint_error), cost=float(entry.cost)))

        execute = timings.trials(self.markers.recording(
            _unless_canceled(item, self.channel.executor(problem))))
        used = {'knowledge': [] if estimate is None else estimate['ids']}
        try:
            result = self._run_method(problem, criterion, execute, estimate, on_trial,
                                      timings)
        except TrialFailure as error:
            state = 'canceled' if isinstance(error, GoalCanceled) else 'failed'
            self.get_logger().error(f'goal {goal_id} {state}: {error}')
            last = {'endpoint_error': seen[-1].endpoint_error, 'cost': seen[-1].cost,
                    'theta': seen[-1].theta} if seen else {}
            self._final(item, state, trials=len(seen), reason=str(error),
                        wall_s=time.perf_counter() - started, **used, **last,
                        **_phase_fields(timings))
            return
        knowledge = {**used, 'model_iterations': result.model_iterations,
                     'compute_s': result.compute_s, 'wall_s': time.perf_counter() - started}
        if not result.converged:
            state = 'rejected' if 'not reachable' in result.reason else 'failed'
            self._final(item, state, trials=result.trials, reason=result.reason,
                        endpoint_error=result.endpoint_error, cost=result.cost,
                        theta=result.theta, **knowledge, **_phase_fields(timings))
            return
        with timings.phase('store'):
            stored, not_stored = self._store(goal, result)
        self._final(item, 'converged', trials=result.trials,
                    endpoint_error=result.endpoint_error, cost=result.cost, theta=result.theta,
                    stored=stored, reason='; '.join(r for r in (result.reason, not_stored) if r),
                    **knowledge, **_phase_fields(timings))

    def _run_method(self, problem, criterion, execute, estimate, on_trial, timings=None):
        c = self.config
        warm = estimate is not None
        cold = None if c.method == 'plain' or warm else self._cold_theta(problem)
        try:  # what the robot taught 'ours' is kept, whatever became of the goal
            return run_method(
                c.method, problem, criterion, execute, tolerance=c.endpoint_tolerance,
                max_trials=c.max_trials, on_trial=on_trial,
                theta_start=estimate['theta'] if warm else cold,
                knowledge=estimate['neighbours'] if warm else (),
                random_starts=c.warm_random_starts if warm else c.random_starts,
                endpoint_noise=self.channel.endpoint_sigma(c.endpoint_noise),
                settings=self.channel.closed_loop,
                memory=self.memory, start_learned=warm and estimate['learned'],
                feasible_method=c.feasible_method, guard=_inside_limits, timings=timings)
        finally:
            if c.method == 'ours':
                self._save_memory()

    def _cold_theta(self, problem):
        if self.config.cold_start == 'feedback':
            return feedback_theta(problem)
        return self.config.initial_theta

    def _query(self, goal):
        """The store's estimate: {'theta', 'neighbours', 'ids', 'learned'} (learned: this very
        goal is stored); None without knowledge."""
        request = QueryKnowledge.Request()
        request.goal = point_message(goal, self.setup.base_frame, self.ids.next())
        answer = self._call(self.query_client, request, self.config.query_timeout, 'cold start')
        if answer is None or not answer.known:
            if answer is not None and not answer.success:
                self.get_logger().error(f'the store refused the query: {answer.reason}')
            return None
        try:
            if list(answer.theta_names) != self._labels:
                raise ValueError(f'theta names {list(answer.theta_names)[:2]}... are not '
                                 f'those of {self.setup.structure.key}')
            theta = np.array(answer.theta)
            ids = [int(i) for i in answer.neighbour_ids]
            distances = np.array(answer.neighbour_distances)
            neighbours = np.array(answer.neighbour_thetas).reshape(len(ids), len(theta))
            if len(distances) != len(ids) or not all(
                    np.all(np.isfinite(v)) for v in (theta, distances, neighbours)):
                raise ValueError('neighbours and distances differ in number or are not finite')
        except ValueError as error:
            self.get_logger().error(f'malformed estimate ignored: {error}')
            return None
        return {'theta': theta, 'ids': ids, 'neighbours': list(neighbours),
                'learned': bool(ids) and float(distances.min()) <= EXACT_HIT}

    def _call(self, client, request, timeout, fallback):
        """The reply of ``client`` to ``request``; None (logged with ``fallback``, what
        happens instead) when no reply came within ``timeout`` [s] or the node stops."""
        deadline = time.monotonic() + timeout
        if not self._poll(client.service_is_ready, deadline, 0.01):
            self.get_logger().warning(f'no knowledge store serves {client.srv_name}; '
                                      f'{fallback}')
            return None
        future = client.call_async(request)
        if not self._poll(future.done, deadline, 0.001):
            client.remove_pending_request(future)
            self.get_logger().warning(f'{client.srv_name} did not answer within '
                                      f'{timeout:g} s; {fallback}')
            return None
        return future.result()

    def _poll(self, condition, deadline, period):
        """Until ``condition()`` holds, every ``period`` [s]; False at the monotonic
        ``deadline`` [s] or when the node stops."""
        while not condition():
            if time.monotonic() > deadline or self._stopping.is_set():
                return False
            time.sleep(period)
        return True

    def _store(self, goal, result):
        """Store the learned task by the StoreTask service: (True once it is committed, or
        False, or 'pending'; why not, '' when stored), e.g. (False, 'not stored: storage
        unavailable: ... database or disk is full').

        The request's deadline is ``query_timeout`` from now: a store that takes it later
        (paused, overloaded) refuses it, so False here means the task is not stored. With
        an outbox the task is queued durably first; unanswered (or refused as late or for
        want of storage) it stays queued and this says 'pending': the outbox's sender
        sends it again and publishes the goal's status with the final ``stored``."""
        s = self.setup
        fields = dict(
            knowledge_key=s.knowledge_key, theta_names=self._labels,
            theta=[float(v) for v in result.theta], goal=[float(v) for v in goal],
            q0=[float(v) for v in s.q0], qd0=[float(v) for v in s.qd0],
            final_time=float(s.structure.T), cost=float(result.cost),
            trials=int(result.trials), compute_s=float(result.compute_s))
        learned_at_ns = time.time_ns()  # kept with the queued task: the store keeps the later
        if self.outbox is None:
            return _stored(*self._send_task({'request': fields, 'learned_at_ns': learned_at_ns}))
        item = self._current
        entry = {'request': fields, 'learned_at_ns': learned_at_ns, 'goal_id': item.goal_id,
                 'status': {'trials': int(result.trials),
                            'endpoint_error': float(result.endpoint_error),
                            'cost': float(result.cost),
                            'theta': [float(v) for v in result.theta]}}
        try:
            entry_id = self.outbox.outbox.put(entry, delay=self.config.query_timeout + 1.0)
        except sqlite3.Error as error:  # a full disk: the task is sent once, as without one
            self.get_logger().error(f'outbox {self.config.outbox_file}: {error}; the learned '
                                    'task is sent once')
            return _stored(*self._send_task(entry))
        outcome, detail = self._send_task(entry)
        if outcome == UNANSWERED:
            self.outbox.outbox.failed(entry_id, detail)
            return 'pending', f'not stored yet, queued in the outbox: {detail}'
        self.outbox.outbox.done(entry_id)
        return _stored(outcome, detail)

    def _send_task(self, entry):
        """One StoreTask call of ``entry['request']`` (fields): (ACKNOWLEDGED, task id),
        (REFUSED, reason) or (UNANSWERED, why)."""
        request = StoreTask.Request(**entry['request'])
        deadline = time.time_ns() + int(self.config.query_timeout * 1e9)
        request.deadline = Time(sec=deadline // 1_000_000_000, nanosec=deadline % 1_000_000_000)
        learned = entry.get('learned_at_ns', 0)  # 0 (queued without it): the store's time
        request.learned_at = Time(sec=learned // 1_000_000_000, nanosec=learned % 1_000_000_000)
        answer = self._call(self.store_client, request, self.config.query_timeout + STORE_GRACE_S,
                            'the learned task is not stored')
        if answer is None:
            return UNANSWERED, 'the store did not answer'
        if answer.stored:
            return ACKNOWLEDGED, int(answer.task_id)
        self.get_logger().warning(f'the store refused the learned task: {answer.reason}')
        if answer.reason.startswith((STORAGE_UNAVAILABLE, LATE)):
            return UNANSWERED, answer.reason
        return REFUSED, answer.reason

    def _on_sent(self, entry, outcome, detail):
        """The outbox's sender delivered a queued task: the goal's status again, with the
        final ``stored``."""
        self.get_logger().info(f'queued learned task of goal {entry["goal_id"]}: {outcome} '
                               f'({detail}); {self.outbox.outbox.pending()} still queued')
        self._status(entry['goal_id'], entry['request']['goal'], 'converged',
                     stored=outcome == ACKNOWLEDGED, **entry['status'])

    def _final(self, item, state, **values):
        """The one final status of a goal; an action goal also gets its result."""
        with self._goal_lock:
            if item.result is not None:
                return
            item.result = LearnGoal.Result()
            if self._open.get(item.goal_id) is item:  # not a duplicate's: the original's
                del self._open[item.goal_id]
        fields = self._status(item.goal_id, item.point, state, **values)
        result = item.result
        result.goal_id, result.state, result.reason = item.goal_id, state, fields['reason']
        result.trials = int(fields['trials'])
        result.theta = [float(v) for v in fields['theta']]
        result.theta_names = self._labels if len(result.theta) == len(self._labels) else []
        result.cost, result.endpoint_error = fields['cost'], fields['endpoint_error']
        result.knowledge = [int(i) for i in fields.get('knowledge', [])]
        result.stored = fields.get('stored', False) is True
        if item.handle is not None and self.executor is not None:  # None: shutting down
            item.handle.execute(self._action_result)  # the executor then answers the client

    def _status(self, goal_id, goal, state, **values):
        level = {'rejected': 'warn', 'failed': 'error'}.get(state, 'ok')
        fields = {'goal_id': goal_id, 'goal': list(goal), 'state': state, 'trials': 0,
                  'endpoint_error': float('nan'), 'cost': float('nan'), 'theta': [],
                  'reason': ''}
        fields.update(values)
        fields['instance'] = self.instance  # who has the goal: clients judge it by this
        try:
            self.status_pub.publish(diagnostic('learner', level, state, fields,
                                               self.get_clock().now().to_msg(),
                                               self.setup.robot_name))
        except RuntimeError as error:  # rclpy's RCLError, InvalidHandle: the context went down
            if self._running:
                self.get_logger().error(f'status of goal {goal_id} not sent: {error}')
        return fields

    def destroy_node(self):
        """Stop the worker first: waits end at once, the goal in hand ends ``failed``."""
        self._running = False
        self._stopping.set()
        if self.outbox is not None:
            self.outbox.stop()
        self.channel.close()
        if self._worker.is_alive():  # a plan in progress is not interrupted: bounded wait
            self._worker.join(timeout=SHUTDOWN_JOIN_S)
        self._heart.join(timeout=SHUTDOWN_JOIN_S)
        while True:  # goals still queued get their final status too
            item = self.goals.get(timeout=0.0)
            if item is None:
                break
            self._final(item, 'failed', reason='the learner shut down before this goal')
        self.action_server.destroy()
        return super().destroy_node()


def _phase_fields(timings):
    """A goal's status fields of its compute so far [s, wall]: ``learner_s`` in all (the
    goal's time less its trials'), ``phase_<name>_s`` for each of
    :data:`~..core.learning.timing.PHASES`."""
    seconds = timings.snapshot()
    return {'learner_s': timings.compute_s(),
            **{phase_field(name): float(seconds.get(name, 0.0)) for name in PHASES}}


def _stored(outcome, detail):
    """(stored, why not) of a StoreTask attempt's (outcome, detail)."""
    if outcome == ACKNOWLEDGED:
        return True, ''
    return False, f'not stored: {detail}'


def _unless_canceled(item, execute):
    """``execute`` that sends no trial once the goal's cancel was accepted."""
    def unless(theta):
        if item.cancel_requested:
            raise GoalCanceled('canceled; the trial in flight was the last')
        return execute(theta)
    return unless


def _inside_limits(problem, execute):
    """``execute`` that refuses a theta whose model path leaves the joint limits."""
    return inside_limits(problem, execute, TrialFailure)


def main(args=None):
    run_node(LearnerNode, args)


if __name__ == '__main__':
    main()
