"""learner: learns the feedforward for every goal by trials on the simulator (§4).

Goals come on the ``goal`` topic (PointStamped in the base frame, its stamp the goal id) and
on the ``learn_goal`` action (paramlearn_interfaces/LearnGoal: feedback every trial, cancel
after the trial in flight); both feed one queue. Per goal: asks the knowledge store for a
first theta (``knowledge_store/query`` service), runs trials (``feedforward`` -> ``endpoint``,
``trial_state``, ``trial_record``, ``simulator/status``), optimizes, and stores the learned
task by the ``knowledge_store/store`` service. ``learner/status`` (DiagnosticArray) reports
every trial and, exactly once per goal, its final state: ``converged``, ``failed``,
``canceled`` or ``rejected`` (with the reason).
"""

import collections
import itertools
import os
import queue
import threading
import time

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy._rclpy_pybind11 import InvalidHandle, RCLError
from paramlearn_interfaces.action import LearnGoal
from paramlearn_interfaces.srv import QueryKnowledge, StoreTask
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from ..core.learning.closed_loop import ControllerSettings
from ..core.learning.memory import RobotMemory
from ..core.learning.ours import learn_adaptive
from ..core.knowledge import EXACT_HIT
from ..core.learning.paper import FEASIBLE_METHODS, find_feasible, optimize_projection
from ..core.learning.results import TrialResult
from ..core.learning.cold_start import feedback_theta
from ..core.learning.plain import learn_plain
from ..core.learning.planning import predicted_path_violation
from ..core.model.robot import AXES
from . import cdr
from .ros_common import (TRIAL_REPLY_QOS, StampSequence, declare, declare_task_setup, diagnostic,
                         diagnostic_values, joint_state_vectors, message_from_bytes,
                         point_message, record_from_bytes, run_node, stamp_id, stamp_key,
                         task_point, theta_labels, trajectory_bytes)
from .ros_messages import DUPLICATE, GOAL_QOS, SERVICE_QOS, STATUS_QOS, goal_coordinates
from ..core.sim.simulation import reference_from_theta
from .trial_auth import REPLY_KINDS, digest, trial_key, verified

METHODS = ('ours', 'plain', 'paper')
MAX_CANDIDATES = 64  # replies kept per kind and trial; more are dropped
SHUTDOWN_JOIN_S = 3.0  # a stopping node waits this long for its worker [s]
COLD_STARTS = ('feedback', 'initial_theta')
REMEMBERED_IDS = 100_000  # goal ids kept to refuse duplicates
STORE_GRACE_S = 0.5  # a store reply is awaited this long past the request's deadline [s]


class TrialFailure(RuntimeError):
    """A trial that did not come back: timeout, or rejected by the simulator."""


class GoalCanceled(TrialFailure):
    """The goal's cancel was accepted: no further trial is sent."""


class Goal:
    """A goal of the queue: its id, task point [m] and, from the action, its goal handle."""

    def __init__(self, goal_id, handle=None):
        self.goal_id, self.handle = goal_id, handle
        self.point = None
        self.cancel_requested = False
        self.result = None  # LearnGoal.Result, once final


class Replies:
    """Replies that arrive on several topics for one request id, awaited by a worker."""

    def __init__(self):
        self._lock = threading.Condition()
        self._waiting = {}
        self.cancelled = False

    def cancel(self):
        """End every wait now (shutdown): they return None."""
        with self._lock:
            self.cancelled = True
            self._lock.notify_all()

    def expect(self, key, kinds, check=None):
        """Await ``kinds`` for ``key``. With ``check``, every delivery is kept (a list per
        kind, at most MAX_CANDIDATES) and the wait ends when ``check(lists)`` returns
        something other than None, which is then its result."""
        with self._lock:
            self._waiting[key] = {'kinds': set(kinds), 'got': {}, 'check': check}

    def deliver(self, key, kind, value):
        with self._lock:
            slot = self._waiting.get(key)
            if slot is None:
                return
            if slot['check'] is None:
                slot['got'][kind] = value
            else:
                kept = slot['got'].setdefault(kind, [])
                if len(kept) < MAX_CANDIDATES:
                    kept.append(value)
            self._lock.notify_all()

    def wait(self, key, timeout, stop_kinds=(), keep=False):
        """The replies for ``key`` once all kinds arrived (or one of ``stop_kinds``);
        None on timeout. With ``keep`` a timeout leaves ``key`` expected (wait again)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            slot = self._waiting[key]
            done = True
            try:
                while not self.cancelled:
                    got = slot['got']
                    if slot['check'] is not None:
                        result = slot['check'](got)
                        if result is not None:
                            return result
                    elif slot['kinds'] <= set(got) or any(k in got for k in stop_kinds):
                        return dict(got)
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        done = not keep
                        return None
                    self._lock.wait(remaining)
                return None
            finally:
                if done:
                    del self._waiting[key]


class TrialCheck:
    """Picks a trial's replies among everything that arrived for its id (a ``check`` of
    :meth:`Replies.expect`): with the system's key, only those a correctly signed
    ``simulator/status`` vouches for (:mod:`.trial_auth`); and only a set that agrees with
    itself: the record ends in the reported final state, and the endpoint lies within
    ``tolerance`` [m] of the model's FK of the reported final joints (the true robot may
    differ from the model by a few % of its reach). Whatever is not taken is ignored with a
    warning. Returns None (keep waiting), {'rejected': reason} or the parsed replies."""

    def __init__(self, trial_id, key, robot, tolerance, logger):
        self.trial_id, self.key, self.robot = trial_id, key, robot
        self.tolerance, self.logger = tolerance, logger
        self.seen = set()  # ids of statuses and reply sets already judged
        self.digests = {}  # id of a reply -> its digest
        self.doubts = []  # why candidates were ignored, for a timeout's reason

    def __call__(self, got):
        for status in got.get('status', []):
            if id(status) in self.seen:
                continue
            self.seen.add(id(status))
            result = self._from_status(status, got)
            if result is not None:
                return result
        if self.key is None:
            for replies in itertools.product(*(got.get(k, []) for k in REPLY_KINDS)):
                result = self._consistent(replies)
                if result is not None:
                    return result
        return None

    def _from_status(self, status, got):
        """The trial's outcome if ``status`` is one the simulator signed, else None."""
        text = status.status[0].message if status.status else ''
        values = diagnostic_values(status)
        if self.key is None:
            return {'rejected': values.get('reason', 'rejected')} if text == 'rejected' else None
        digests = verified(self.key, self.trial_id, text, values)
        if digests is None:
            self._ignore(f'a simulator/status {text!r} without a valid signature')
            return None
        if text == 'rejected':
            return {'rejected': values.get('reason', 'rejected by the simulator')}
        if len(digests) != len(REPLY_KINDS):
            self._ignore('a signed simulator/status that names no replies')
            return None
        chosen = []
        for kind, wanted in zip(REPLY_KINDS, digests):
            match = [m for m in got.get(kind, []) if self._digest(m) == wanted]
            if not match:
                self.seen.discard(id(status))  # its replies may still be on their way
                return None
            chosen.append(match[0])
        extra = sum(len(got.get(k, [])) for k in REPLY_KINDS) - len(REPLY_KINDS)
        if extra:
            self._ignore(f'{extra} replies the simulator did not sign')
        return self._consistent(chosen)

    def _digest(self, data):
        if id(data) not in self.digests:
            self.digests[id(data)] = digest(data)
        return self.digests[id(data)]

    def _consistent(self, replies):
        """Parsed replies (serialized record, state, endpoint) if they agree with each
        other."""
        judged = tuple(id(data) for data in replies)
        if judged in self.seen:
            return None
        self.seen.add(judged)
        record, state, endpoint = replies
        names = self.robot.joint_names
        try:
            q_final, qd_final = joint_state_vectors(message_from_bytes(state, JointState), names)
            parsed = record_from_bytes(record, names)
            point = task_point(message_from_bytes(endpoint, PointStamped), self.robot.task_axes)
        except ValueError as error:
            self._ignore(f'malformed replies ({error})')
            return None
        model_tip = self.robot.fk(q_final)
        miss = float(np.linalg.norm(model_tip - point))
        if not (np.allclose(parsed.q[-1], q_final, rtol=0, atol=1e-9)
                and np.allclose(parsed.qd[-1], qd_final, rtol=0, atol=1e-9)):
            self._ignore('a trial_record that does not end in the reported trial_state')
        elif not miss <= self.tolerance:
            self._ignore(f'an endpoint {miss:.3g} m from the model FK of the reported final '
                         f'joints (reply_tolerance {self.tolerance:.3g} m)')
        else:
            return {'endpoint': point, 'q': q_final, 'qd': qd_final, 'record': parsed}
        return None

    def _ignore(self, what):
        self.doubts.append(what)
        self.logger.warning(f'trial {self.trial_id}: ignored {what}')


class LearnerNode(Node):
    """Turns goals into learned feedforward motions."""

    def __init__(self, **kwargs):
        super().__init__('learner', **kwargs)
        self.setup = declare_task_setup(self)
        s = self.setup
        d = s.structure.dim
        self.method = declare(self, 'method', 'ours',
                              "'ours' (global plan, measured corrections), 'plain' "
                              '(endpoint learning from the model optimum) or '
                              "'paper' (gradient feasibility, then gradient projection).")
        self.feasible_method = declare(self, 'feasible_method', 'gradient',
                                       f'Positional algorithm of the paper method: '
                                       f'{", ".join(FEASIBLE_METHODS)}.')
        self.tolerance = declare(self, 'endpoint_tolerance', 1e-4,
                                 'Converged when the measured endpoint error is below [m].')
        self.endpoint_noise = declare(
            self, 'endpoint_noise', 0.0,
            "Sigma per axis of the endpoint sensor [m]: 'ours' and 'plain' judge the "
            'endpoint error against it (README: endpoint_tolerance and sensor noise).')
        self.max_trials = declare(self, 'max_trials', 30, 'Trials allowed per goal.')
        self.trial_timeout = declare(self, 'trial_timeout', 5.0,
                                     'Wait for the simulator per trial [s].')
        self.query_timeout = declare(self, 'query_timeout', 1.0,
                                     'Wait for the knowledge store [s].')
        self.initial_theta = np.array(declare(
            self, 'initial_theta', [0.0] * d, 'theta0 for a cold start without knowledge.'))
        self.cold_start = declare(self, 'cold_start', 'feedback',
                                  "Without knowledge: 'feedback' (curve fit of a feedback "
                                  "controller, §3.2.2) or 'initial_theta'.")
        self.random_starts = declare(self, 'random_starts', 32,
                                     'Random seeds of the global plan on a cold start.')
        self.warm_random_starts = declare(
            self, 'warm_random_starts', 4,
            'Random seeds added when knowledge is available (the neighbours alone can seed '
            'a worse local optimum on a robot unlike its model).')
        queue_size = declare(self, 'queue_size', 16, 'Goals waiting beyond this are rejected.')
        self.period = declare(self, 'feedforward_period', 0.01,
                              'Knot spacing of the published feedforward [s].')
        self.controller = ControllerSettings(
            s.robot, declare(self, 'step', 0.001, "The simulator's control step [s]."),
            declare(self, 'kp', 0.0, "The simulator's PD stiffness [1/s^2]."),
            declare(self, 'kd', 0.0, "The simulator's PD damping [1/s]."), self.period)
        self.memory_file = declare(
            self, 'robot_memory_file', '',
            "Where 'ours' keeps what the robot taught it (identified plant, aim offsets) "
            'across restarts, saved after every goal; one file per robot and controller; '
            "'' keeps it in memory only.")
        self.memory = self._robot_memory()  # what the robot taught 'ours', all goals
        self.reply_tolerance = declare(
            self, 'reply_tolerance', 0.05,
            "A trial's endpoint may differ from the model FK of its reported final joints "
            'by this fraction of the reach (the true robot differs from the model).')
        self.key = trial_key()  # replies count only when the simulator signed them
        self._answered_readers = set()  # simulator endpoints on the graph at the last answer
        self._check_parameters(queue_size)
        self._labels = theta_labels(s.robot.joint_names, s.structure)
        self._centre, self._reach = self._workspace()
        self.ids = StampSequence(self.get_clock())
        self.replies = Replies()
        self.goals = queue.Queue(maxsize=queue_size)
        self._goal_lock = threading.Lock()
        self._goal_ids = set()
        self._goal_order = collections.deque()  # the REMEMBERED_IDS most recent ids
        self._actions = {}  # uuid bytes -> Goal of the learn_goal action, until its result
        self.feedforward_pub = self.create_publisher(JointTrajectory, 'feedforward', 10)
        self.status_pub = self.create_publisher(DiagnosticArray, 'learner/status', STATUS_QOS)
        self.create_subscription(PointStamped, 'goal', self.on_goal, GOAL_QOS)
        self.query_client = self.create_client(QueryKnowledge, 'knowledge_store/query',
                                               qos_profile=SERVICE_QOS)
        self.store_client = self.create_client(StoreTask, 'knowledge_store/store',
                                               qos_profile=SERVICE_QOS)
        self.action_server = ActionServer(
            self, LearnGoal, 'learn_goal', execute_callback=self._action_result,
            goal_callback=self._on_action_request, cancel_callback=self._on_action_cancel,
            handle_accepted_callback=self.on_action_goal)
        # A trial is sent once all of these hear the simulator. Transient-local like the
        # simulator's replies: a reply published before a (re)started simulator's publisher
        # was matched with us still arrives.
        self._trial_replies = [
            self.create_subscription(PointStamped, 'endpoint', self._reply('endpoint'),
                                     TRIAL_REPLY_QOS, raw=True),
            self.create_subscription(JointState, 'trial_state', self._reply('state'),
                                     TRIAL_REPLY_QOS, raw=True),
            self.create_subscription(JointTrajectory, 'trial_record', self._reply('record'),
                                     TRIAL_REPLY_QOS, raw=True)]  # serialized: digested as is
        self._simulator_sub = self.create_subscription(DiagnosticArray, 'simulator/status',
                                                       self.on_simulator, TRIAL_REPLY_QOS)
        self._worker = threading.Thread(target=self._work, name='learner', daemon=True)
        self._running = True
        self._worker.start()
        self.get_logger().info(f'learning {s.robot_name} goals with {self.method}; '
                               f'{s.structure.key}, reach {self._reach:.3f} m')
        if self.key is None:
            self.get_logger().warning('PARAMLEARN_TRIAL_KEY is not set: trial replies are '
                                      'checked for consistency only, not for their sender')

    def _robot_memory(self):
        """The RobotMemory of robot_memory_file when it exists (ValueError when it is not
        this robot's and controller's), else a new one."""
        if not self.memory_file or not os.path.exists(self.memory_file):
            return RobotMemory(self.controller)
        memory = RobotMemory.load(self.memory_file, self.controller,
                                  self.setup.problem(self.setup.robot.fk(self.setup.q0)))
        self.get_logger().info(f'robot memory from {self.memory_file}: {len(memory.learned)} '
                               f'goals learned, '
                               f'{"identified plant" if memory.plant else "nominal model"}')
        return memory

    def _save_memory(self):
        """Keep the robot memory in robot_memory_file (if set); a failure is logged."""
        if not self.memory_file:
            return
        try:
            self.memory.save(self.memory_file)
        except OSError as error:
            self.get_logger().error(f'robot memory not saved to {self.memory_file}: {error}')

    def _check_parameters(self, queue_size):
        if self.method not in METHODS:
            raise ValueError(f'method must be one of {METHODS}, got {self.method!r}')
        if self.feasible_method not in FEASIBLE_METHODS:
            raise ValueError(f'feasible_method must be one of {FEASIBLE_METHODS}')
        if self.cold_start not in COLD_STARTS:
            raise ValueError(f'cold_start must be one of {COLD_STARTS}')
        if self.cold_start == 'initial_theta' and len(self.initial_theta) != \
                self.setup.structure.dim:
            raise ValueError(f'initial_theta needs {self.setup.structure.dim} values')
        positive = {'endpoint_tolerance': self.tolerance, 'max_trials': self.max_trials,
                    'trial_timeout': self.trial_timeout, 'query_timeout': self.query_timeout,
                    'queue_size': queue_size, 'feedforward_period': self.period}
        positive['reply_tolerance'] = self.reply_tolerance
        bad = [name for name, value in positive.items() if not value > 0]
        if bad or self.random_starts < 0 or self.warm_random_starts < 0:
            raise ValueError(f'parameters must be positive: {bad or "random starts"}')
        if not (np.isfinite(self.endpoint_noise) and self.endpoint_noise >= 0):
            raise ValueError(f'endpoint_noise must be >= 0 [m], got {self.endpoint_noise!r}')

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
    def _reply(self, kind):
        def deliver(data):
            try:
                key = cdr.header_stamp(data)
            except ValueError as error:
                self.get_logger().warning(f'a {kind} reply without a trial id ignored: {error}')
                return
            self.replies.deliver(key, kind, data)
        return deliver

    def on_simulator(self, message):
        self.replies.deliver(stamp_key(message.header.stamp), 'status', message)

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
        if item is None or item.result is not None:
            return CancelResponse.REJECT
        item.cancel_requested = True
        return CancelResponse.ACCEPT

    def _action_result(self, handle):
        """The result of a finished action goal (run by the executor after :meth:`_final`)."""
        with self._goal_lock:
            item = self._actions.pop(bytes(handle.goal_id.uuid))
        if item.result.state == 'converged':
            handle.succeed()
        elif item.result.state == 'canceled' and handle.is_cancel_requested:
            handle.canceled()
        else:
            handle.abort()
        return item.result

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
            try:
                self.goals.put_nowait(item)
                return
            except queue.Full:
                reason = f'goal queue is full ({self.goals.maxsize} waiting)'
        self.get_logger().warning(f'goal {item.goal_id} rejected: {reason}')
        self._final(item, 'rejected', reason=reason)

    def _work(self):
        while self._running:
            try:
                item = self.goals.get(timeout=0.2)
            except queue.Empty:
                continue
            if item.cancel_requested:
                self._final(item, 'canceled', reason='canceled before its first trial')
                continue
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
        estimate = self._query(goal)

        seen = []

        def on_trial(entry):
            seen.append(entry)
            self._status(goal_id, goal, entry.phase, trials=len(seen),
                         endpoint_error=entry.endpoint_error, cost=entry.cost,
                         theta=entry.theta)
            if item.handle is not None:
                item.handle.publish_feedback(LearnGoal.Feedback(
                    trial=len(seen), phase=entry.phase,
                    endpoint_error=float(entry.endpoint_error), cost=float(entry.cost)))

        execute = _unless_canceled(item, self._trial_executor(problem))
        used = {'knowledge': [] if estimate is None else estimate['ids']}
        try:
            result = self._run_method(problem, criterion, execute, estimate, on_trial)
        except TrialFailure as error:
            state = 'canceled' if isinstance(error, GoalCanceled) else 'failed'
            self.get_logger().error(f'goal {goal_id} {state}: {error}')
            last = {'endpoint_error': seen[-1].endpoint_error, 'cost': seen[-1].cost,
                    'theta': seen[-1].theta} if seen else {}
            self._final(item, state, trials=len(seen), reason=str(error),
                        wall_s=time.perf_counter() - started, **used, **last)
            return
        knowledge = {**used, 'model_iterations': result.model_iterations,
                     'compute_s': result.compute_s, 'wall_s': time.perf_counter() - started}
        if not result.converged:
            state = 'rejected' if 'not reachable' in result.reason else 'failed'
            self._final(item, state, trials=result.trials, reason=result.reason,
                        endpoint_error=result.endpoint_error, cost=result.cost,
                        theta=result.theta, **knowledge)
            return
        stored = self._store(goal, result)
        self._final(item, 'converged', trials=result.trials,
                    endpoint_error=result.endpoint_error, cost=result.cost, theta=result.theta,
                    stored=stored, reason=result.reason, **knowledge)

    def _run_method(self, problem, criterion, execute, estimate, on_trial):
        warm = estimate is not None
        if self.method == 'ours':
            try:  # what the robot taught is kept, whatever became of the goal
                return learn_adaptive(
                    problem, criterion, execute, self.controller,
                    theta_start=estimate['theta'] if warm else self._cold_theta(problem),
                    knowledge=estimate['neighbours'] if warm else (),
                    random_starts=self.warm_random_starts if warm else self.random_starts,
                    tolerance=self.tolerance, max_trials=self.max_trials, on_trial=on_trial,
                    start_learned=warm and estimate['learned'], memory=self.memory,
                    endpoint_noise=self.endpoint_noise)
            finally:
                self._save_memory()
        execute = _inside_limits(problem, execute)
        if self.method == 'plain':
            return learn_plain(
                problem, criterion, execute, theta_start=estimate['theta'] if warm else None,
                knowledge=estimate['neighbours'] if warm else (),
                random_starts=self.warm_random_starts if warm else self.random_starts,
                tolerance=self.tolerance, max_trials=self.max_trials, on_trial=on_trial,
                endpoint_noise=self.endpoint_noise)
        theta = estimate['theta'] if warm else self._cold_theta(problem)
        feasible = find_feasible(problem, criterion, execute, theta, self.feasible_method,
                                 self.tolerance ** 2, self.max_trials, on_trial)
        if not feasible.converged:
            return feasible
        optimized = optimize_projection(problem, criterion, execute, feasible.theta,
                                        self.tolerance ** 2,
                                        max_trials=self.max_trials - feasible.trials,
                                        measured=feasible.last,
                                        on_trial=on_trial)
        optimized.history = feasible.history + optimized.history
        optimized.compute_s += feasible.compute_s
        optimized.model_iterations += feasible.model_iterations
        if not optimized.converged:  # keep what was learned rather than fail the goal
            optimized.keep_cheapest_within(self.tolerance, f'gradient projection stopped '
                                           f'({optimized.reason}); the cheapest trial within '
                                           f'tolerance is kept')
        return optimized

    def _cold_theta(self, problem):
        if self.cold_start == 'feedback':
            return feedback_theta(problem)
        return self.initial_theta

    def _query(self, goal):
        """The store's estimate: {'theta', 'neighbours', 'ids', 'learned'} (learned: this very
        goal is stored); None without knowledge."""
        request = QueryKnowledge.Request()
        request.goal = point_message(goal, self.setup.base_frame, self.ids.next())
        answer = self._call(self.query_client, request, self.query_timeout, 'cold start')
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
            if time.monotonic() > deadline or self.replies.cancelled:
                return False
            time.sleep(period)
        return True

    def _trial_executor(self, problem):
        names = self.setup.robot.joint_names

        def execute(theta):
            reference = reference_from_theta(problem, theta, self.period)
            stamp = self.ids.next()
            key = stamp_key(stamp)
            check = TrialCheck(stamp_id(stamp), self.key, self.setup.robot,
                               self.reply_tolerance * self._reach, self.get_logger())
            self.replies.expect(key, REPLY_KINDS + ('status',), check)
            if not self._wait_for_subscriber(self.feedforward_pub, self.trial_timeout,
                                             self._trial_replies, self._simulator_on_graph):
                self.replies.wait(key, 0.0)
                raise TrialFailure(f'no simulator node is subscribed to feedforward '
                                   f'after {self.trial_timeout:g} s')
            message = trajectory_bytes(names, reference.t, reference.q, reference.qd,
                                       reference.qdd, stamp)
            readers = self._simulator_readers()
            deadline = time.monotonic() + self.trial_timeout
            self.feedforward_pub.publish(message)
            if readers - self._answered_readers:  # a simulator that has not answered yet
                got = self._resend_if_replaced(key, message, stamp, readers, deadline)
            else:
                got = self.replies.wait(key, self.trial_timeout)
            if self.replies.cancelled:
                raise TrialFailure('the learner is shutting down')
            if got is None:
                self._answered_readers = set()  # suspect: the next trial may resend
                doubts = f' (ignored: {"; ".join(check.doubts[:3])})' if check.doubts else ''
                raise TrialFailure(f'the simulator did not answer trial {stamp_id(stamp)} '
                                   f'within {self.trial_timeout:g} s{doubts}')
            self._answered_readers = readers
            if 'rejected' in got:
                raise TrialFailure(f'the simulator rejected trial {stamp_id(stamp)}: '
                                   f'{got["rejected"]}')
            return TrialResult(np.asarray(theta, float), got['endpoint'], got['q'], got['qd'],
                               got['record'])
        return execute

    def _store(self, goal, result):
        """Store the learned task by the StoreTask service; True once it is committed.

        The request's deadline is ``query_timeout`` from now: a store that takes it later
        (paused, overloaded) refuses it, so False here means the task is not stored."""
        s = self.setup
        request = StoreTask.Request(
            knowledge_key=s.knowledge_key, theta_names=self._labels,
            theta=[float(v) for v in result.theta], goal=[float(v) for v in goal],
            q0=[float(v) for v in s.q0], qd0=[float(v) for v in s.qd0],
            final_time=float(s.structure.T), cost=float(result.cost),
            trials=int(result.trials), compute_s=float(result.compute_s))
        deadline = time.time_ns() + int(self.query_timeout * 1e9)
        request.deadline = Time(sec=deadline // 1_000_000_000, nanosec=deadline % 1_000_000_000)
        answer = self._call(self.store_client, request, self.query_timeout + STORE_GRACE_S,
                            'the learned task is not stored')
        if answer is None:
            return False
        if not answer.stored:
            self.get_logger().warning(f'the store refused the learned task: {answer.reason}')
        return bool(answer.stored)

    def _final(self, item, state, **values):
        """The one final status of a goal; an action goal also gets its result."""
        with self._goal_lock:
            if item.result is not None:
                return
            item.result = LearnGoal.Result()
        fields = self._status(item.goal_id, item.point, state, **values)
        result = item.result
        result.goal_id, result.state, result.reason = item.goal_id, state, fields['reason']
        result.trials = int(fields['trials'])
        result.theta = [float(v) for v in fields['theta']]
        result.theta_names = self._labels if len(result.theta) == len(self._labels) else []
        result.cost, result.endpoint_error = fields['cost'], fields['endpoint_error']
        result.knowledge = [int(i) for i in fields.get('knowledge', [])]
        result.stored = bool(fields.get('stored', False))
        if item.handle is not None and self.executor is not None:  # None: shutting down
            item.handle.execute(self._action_result)  # the executor then answers the client

    def _status(self, goal_id, goal, state, **values):
        level = {'rejected': 'warn', 'failed': 'error'}.get(state, 'ok')
        fields = {'goal_id': goal_id, 'goal': list(goal), 'state': state, 'trials': 0,
                  'endpoint_error': float('nan'), 'cost': float('nan'), 'theta': [],
                  'reason': ''}
        fields.update(values)
        try:
            self.status_pub.publish(diagnostic('learner', level, state, fields,
                                               self.get_clock().now().to_msg(),
                                               self.setup.robot_name))
        except (RCLError, InvalidHandle) as error:  # the context went down under the worker
            if self._running:
                self.get_logger().error(f'status of goal {goal_id} not sent: {error}')
        return fields

    def _resend_if_replaced(self, key, message, stamp, readers, deadline):
        """Wait for a trial sent to a simulator that has not answered yet (new, or after a
        timeout); without an answer by half of ``trial_timeout``, send it again once a
        simulator other than ``readers`` is on the graph and matched: a restarted simulator
        is seen by each node at its own time, and one matched after the send never got it.
        The replies (dict) or None at ``deadline``."""
        got = self.replies.wait(key, self.trial_timeout / 2, keep=True)
        if got is not None or self.replies.cancelled:
            return got
        replaced = self._wait_for_subscriber(
            self.feedforward_pub, deadline - time.monotonic() - self.trial_timeout / 4,
            self._trial_replies,
            lambda: self._simulator_readers() != readers and self._simulator_on_graph())
        if replaced:
            self.get_logger().warning(f'trial {stamp_id(stamp)}: no answer '
                                      'yet and the simulator was replaced; sent again')
            self.feedforward_pub.publish(message)
        return self.replies.wait(key, max(0.0, deadline - time.monotonic()))

    def _simulator_readers(self):
        """Endpoint ids of the ``feedforward`` subscriptions of this namespace's simulator
        on the graph (a dead one's stay until its lease ends)."""
        namespace = self.get_namespace()
        return {bytes(e.endpoint_gid) for e in self.get_subscriptions_info_by_topic(
            self.feedforward_pub.topic_name)
            if e.node_name == 'simulator' and e.node_namespace == namespace}

    def _simulator_on_graph(self):
        """The graph shows the node ``simulator`` of this namespace subscribed to
        ``feedforward`` and publishing ``simulator/status`` (not merely some node), and
        every endpoint the graph shows on the trial topics is matched with ours (a restarted
        simulator is discovered before it is matched; a trial sent between would be lost)."""
        namespace = self.get_namespace()

        def ours(endpoints):
            return any(e.node_name == 'simulator' and e.node_namespace == namespace
                       for e in endpoints)
        readers = self.get_subscriptions_info_by_topic(self.feedforward_pub.topic_name)
        if not ours(readers) or self.feedforward_pub.get_subscription_count() < len(readers):
            return False
        for subscription in [*self._trial_replies, self._simulator_sub]:
            writers = self.get_publishers_info_by_topic(subscription.topic_name)
            if subscription.get_publisher_count() < len(writers):
                return False
        return ours(self.get_publishers_info_by_topic(self._simulator_sub.topic_name))

    def _wait_for_subscriber(self, publisher, timeout, replies=(), ready=lambda: True):
        """Until ``publisher`` reaches a subscriber and each subscription of the ``replies``
        hears a publisher (right after a start, discovery can match one way first); False
        on timeout or shutdown."""
        return self._poll(lambda: publisher.get_subscription_count() > 0 and ready() and all(
            subscription.get_publisher_count() > 0 for subscription in replies),
            time.monotonic() + timeout, 0.01)

    def destroy_node(self):
        """Stop the worker first: waits end at once, the goal in hand ends ``failed``."""
        self._running = False
        self.replies.cancel()
        if self._worker.is_alive():  # a plan in progress is not interrupted: bounded wait
            self._worker.join(timeout=SHUTDOWN_JOIN_S)
        while True:  # goals still queued get their final status too
            try:
                item = self.goals.get_nowait()
            except queue.Empty:
                break
            self._final(item, 'failed', reason='the learner shut down before this goal')
        self.action_server.destroy()
        return super().destroy_node()


def _unless_canceled(item, execute):
    """``execute`` that sends no trial once the goal's cancel was accepted."""
    def unless(theta):
        if item.cancel_requested:
            raise GoalCanceled('canceled; the trial in flight was the last')
        return execute(theta)
    return unless


def _inside_limits(problem, execute):
    """``execute`` that refuses a theta whose model path leaves the joint limits."""
    def guarded(theta):
        violation = predicted_path_violation(problem, theta)
        if violation > 0:
            raise TrialFailure(f'the next trial would leave the joint limits by '
                               f'{violation:.3g} rad on the model; not sent')
        return execute(theta)
    return guarded


def main(args=None):
    run_node(LearnerNode, args)


if __name__ == '__main__':
    main()
