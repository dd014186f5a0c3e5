"""learner: learns the feedforward for every goal by trials on the simulator (§4).

Subscribes ``goal`` (PointStamped in the base frame). Per goal: asks the knowledge store for
a first theta (``knowledge_store/query`` -> ``knowledge_store/estimate``), runs trials
(``feedforward`` -> ``endpoint``, ``trial_state``, ``trial_record``, ``simulator/status``),
optimizes, and sends the learned task on ``learned``. ``learner/status`` (DiagnosticArray)
reports every trial and every finished goal: ``converged``, ``failed`` or ``rejected``.
"""

import queue
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from .adaptation import ControllerSettings, RobotMemory, learn_adaptive
from .knowledge import EXACT_HIT
from .learning import (FEASIBLE_METHODS, TrialResult, feedback_theta, find_feasible,
                       learn_plain, optimize_projection, predicted_path_violation)
from .robot import AXES
from .ros_common import (StampSequence, class_entries, declare, declare_task_setup, diagnostic,
                         diagnostic_values, joint_state_vectors, named_vector,
                         neighbour_distances, pick, point_message, read_named,
                         record_from_message, run_node, stamp_id, stamp_key, task_point,
                         theta_labels, trajectory_message)
from .simulation import reference_from_theta

METHODS = ('ours', 'plain', 'paper')
COLD_STARTS = ('feedback', 'initial_theta')


class TrialFailure(RuntimeError):
    """A trial that did not come back: timeout, or rejected by the simulator."""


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

    def expect(self, key, kinds):
        with self._lock:
            self._waiting[key] = {'kinds': set(kinds), 'got': {}}

    def deliver(self, key, kind, value):
        with self._lock:
            slot = self._waiting.get(key)
            if slot is not None:
                slot['got'][kind] = value
                self._lock.notify_all()

    def wait(self, key, timeout, stop_kinds=()):
        """The replies for ``key`` once all kinds arrived (or one of ``stop_kinds``);
        None on timeout."""
        deadline = time.monotonic() + timeout
        with self._lock:
            slot = self._waiting[key]
            try:
                while not self.cancelled:
                    got = slot['got']
                    if slot['kinds'] <= set(got) or any(k in got for k in stop_kinds):
                        return dict(got)
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        return None
                    self._lock.wait(remaining)
                return None
            finally:
                del self._waiting[key]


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
        self.warm_random_starts = declare(self, 'warm_random_starts', 0,
                                          'Random seeds added when knowledge is available.')
        queue_size = declare(self, 'queue_size', 16, 'Goals waiting beyond this are rejected.')
        self.period = declare(self, 'feedforward_period', 0.01,
                              'Knot spacing of the published feedforward [s].')
        self.controller = ControllerSettings(
            s.robot, declare(self, 'step', 0.001, "The simulator's control step [s]."),
            declare(self, 'kp', 0.0, "The simulator's PD stiffness [1/s^2]."),
            declare(self, 'kd', 0.0, "The simulator's PD damping [1/s]."), self.period)
        self.memory = RobotMemory(self.controller)  # what the robot taught 'ours', all goals
        self._check_parameters(queue_size)
        self._labels = theta_labels(s.robot.joint_names, s.structure)
        self._goal_labels = [f'goal/{a}' for a in s.robot.task_axes]
        self._centre, self._reach = self._workspace()
        self.ids = StampSequence(self.get_clock())
        self.replies = Replies()
        self.goals = queue.Queue(maxsize=queue_size)
        self.feedforward_pub = self.create_publisher(JointTrajectory, 'feedforward', 10)
        self.query_pub = self.create_publisher(PointStamped, 'knowledge_store/query', 10)
        self.learned_pub = self.create_publisher(JointState, 'learned', 10)
        self.status_pub = self.create_publisher(DiagnosticArray, 'learner/status', 10)
        self.create_subscription(PointStamped, 'goal', self.on_goal, 10)
        self._trial_replies = [  # a trial is sent once all of these hear the simulator
            self.create_subscription(PointStamped, 'endpoint', self._reply('endpoint'), 10),
            self.create_subscription(JointState, 'trial_state', self._reply('state'), 10),
            self.create_subscription(JointTrajectory, 'trial_record', self._reply('record'),
                                     10)]
        self.create_subscription(DiagnosticArray, 'simulator/status', self.on_simulator, 10)
        self._estimate_sub = self.create_subscription(JointState, 'knowledge_store/estimate',
                                                      self._reply('estimate'), 10)
        self._stored_sub = self.create_subscription(DiagnosticArray, 'knowledge_store/stored',
                                                    self.on_stored, 10)
        self._worker = threading.Thread(target=self._work, name='learner', daemon=True)
        self._running = True
        self._worker.start()
        self.get_logger().info(f'learning {s.robot_name} goals with {self.method}; '
                               f'{s.structure.key}, reach {self._reach:.3f} m')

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
        def deliver(message):
            self.replies.deliver(stamp_key(message.header.stamp), kind, message)
        return deliver

    def on_simulator(self, message):
        values = diagnostic_values(message)
        if message.status and message.status[0].message == 'rejected':
            self.replies.deliver(stamp_key(message.header.stamp), 'rejected',
                                 values.get('reason', 'rejected by the simulator'))

    def on_stored(self, message):
        self.replies.deliver(stamp_key(message.header.stamp), 'stored', message)

    def on_goal(self, message):
        goal_id = stamp_id(message.header.stamp)
        s = self.setup
        goal = task_point(message, s.robot.task_axes)
        reason = None
        if not np.all(np.isfinite([message.point.x, message.point.y, message.point.z])):
            reason = 'goal is not finite'
        elif message.header.frame_id not in ('', s.base_frame):
            reason = (f'goal frame {message.header.frame_id!r} is not the base frame '
                      f'{s.base_frame!r}')
        elif np.linalg.norm(goal - self._centre) > self._reach:
            reason = (f'goal {goal.tolist()} is outside the reachable workspace '
                      f'(reach {self._reach:.3f} m)')
        if reason is None:
            try:
                self.goals.put_nowait((goal_id, goal))
                return
            except queue.Full:
                reason = f'goal queue is full ({self.goals.maxsize} waiting)'
        self.get_logger().warning(f'goal {goal_id} rejected: {reason}')
        self._status(goal_id, goal, 'rejected', reason=reason)

    # ---------------------------------------------------------- the work
    def _work(self):
        while self._running:
            try:
                goal_id, goal = self.goals.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                self._learn(goal_id, goal)
            except Exception as error:  # a goal must never take the learner down
                self.get_logger().error(f'goal {goal_id} failed: {error!r}')
                self._status(goal_id, goal, 'failed', reason=f'internal error: {error}')

    def _learn(self, goal_id, goal):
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

        execute = self._trial_executor(problem)
        used = {'knowledge': [] if estimate is None else estimate['ids']}
        try:
            result = self._run_method(problem, criterion, execute, estimate, on_trial)
        except TrialFailure as error:
            self.get_logger().error(f'goal {goal_id} failed: {error}')
            last = {'endpoint_error': seen[-1].endpoint_error, 'cost': seen[-1].cost,
                    'theta': seen[-1].theta} if seen else {}
            self._status(goal_id, goal, 'failed', trials=len(seen), reason=str(error),
                         wall_s=time.perf_counter() - started, **used, **last)
            return
        knowledge = {**used, 'model_iterations': result.model_iterations,
                     'compute_s': result.compute_s, 'wall_s': time.perf_counter() - started}
        if not result.converged:
            state = 'rejected' if 'not reachable' in result.reason else 'failed'
            self._status(goal_id, goal, state, trials=result.trials, reason=result.reason,
                         endpoint_error=result.endpoint_error, cost=result.cost,
                         theta=result.theta, **knowledge)
            return
        stored = self._store(goal, result)
        self._status(goal_id, goal, 'converged', trials=result.trials,
                     endpoint_error=result.endpoint_error, cost=result.cost, theta=result.theta,
                     stored=stored, reason=result.reason, **knowledge)

    def _run_method(self, problem, criterion, execute, estimate, on_trial):
        warm = estimate is not None
        if self.method == 'ours':
            return learn_adaptive(
                problem, criterion, execute, self.controller,
                theta_start=estimate['theta'] if warm else self._cold_theta(problem),
                knowledge=estimate['neighbours'] if warm else (),
                random_starts=self.warm_random_starts if warm else self.random_starts,
                tolerance=self.tolerance, max_trials=self.max_trials, on_trial=on_trial,
                start_learned=warm and estimate['learned'], memory=self.memory,
                endpoint_noise=self.endpoint_noise)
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
        stamp = self.ids.next()
        key = stamp_key(stamp)
        self.replies.expect(key, ['estimate'])
        if not self._wait_for_subscriber(self.query_pub, self.query_timeout,
                                         [self._estimate_sub]):
            self.replies.wait(key, 0.0)
            self.get_logger().warning('no knowledge store is running; cold start')
            return None
        self.query_pub.publish(point_message(goal, self.setup.base_frame, stamp))
        got = self.replies.wait(key, self.query_timeout)
        if got is None:
            self.get_logger().warning('knowledge store did not answer; cold start')
            return None
        try:
            values = read_named(got['estimate'])
            if not values:
                return None
            theta = pick(values, self._labels)
            distances = neighbour_distances(values)
            ids = list(distances)
            neighbours = [pick(values, [f'neighbour/{i}/{label}' for label in self._labels])
                          for i in ids]
        except ValueError as error:
            self.get_logger().error(f'malformed estimate ignored: {error}')
            return None
        return {'theta': theta, 'ids': ids, 'neighbours': neighbours,
                'learned': bool(ids) and min(distances.values()) <= EXACT_HIT}

    def _trial_executor(self, problem):
        names = self.setup.robot.joint_names

        def execute(theta):
            reference = reference_from_theta(problem, theta, self.period)
            stamp = self.ids.next()
            key = stamp_key(stamp)
            self.replies.expect(key, ['endpoint', 'state', 'record'])
            if not self._wait_for_subscriber(self.feedforward_pub, self.trial_timeout,
                                             self._trial_replies):
                self.replies.wait(key, 0.0)
                raise TrialFailure(f'no simulator is subscribed to feedforward '
                                   f'after {self.trial_timeout:g} s')
            self.feedforward_pub.publish(trajectory_message(
                names, reference.t, reference.q, reference.qd, reference.qdd, stamp))
            got = self.replies.wait(key, self.trial_timeout, stop_kinds=['rejected'])
            if self.replies.cancelled:
                raise TrialFailure('the learner is shutting down')
            if got is None:
                raise TrialFailure(f'the simulator did not answer trial {stamp_id(stamp)} '
                                   f'within {self.trial_timeout:g} s')
            if 'rejected' in got:
                raise TrialFailure(f'the simulator rejected trial {stamp_id(stamp)}: '
                                   f'{got["rejected"]}')
            q_final, qd_final = joint_state_vectors(got['state'], names)
            return TrialResult(np.asarray(theta, float), task_point(got['endpoint'],
                                                                    self.setup.robot.task_axes),
                               q_final, qd_final, record_from_message(got['record'], names))
        return execute

    def _store(self, goal, result):
        """Send the learned task; True once the store acknowledged it."""
        stamp = self.ids.next()
        key = stamp_key(stamp)
        self.replies.expect(key, ['stored'])
        class_names, class_values = class_entries(self.setup)
        names = self._labels + self._goal_labels + ['cost', 'trials', 'compute_s'] + class_names
        values = (list(result.theta) + list(goal) + [result.cost, result.trials,
                                                     result.compute_s] + class_values)
        if not self._wait_for_subscriber(self.learned_pub, self.query_timeout,
                                         [self._stored_sub]):
            self.replies.wait(key, 0.0)
            self.get_logger().warning('no knowledge store to send the learned task to')
            return False
        self.learned_pub.publish(named_vector(names, values, stamp, self.setup.knowledge_key))
        got = self.replies.wait(key, self.query_timeout)
        if got is None:
            self.get_logger().warning('knowledge store did not acknowledge the learned task')
            return False
        acknowledgement = got['stored'].status
        return bool(acknowledgement) and acknowledgement[0].message == 'stored'

    def _status(self, goal_id, goal, state, **values):
        level = {'rejected': 'warn', 'failed': 'error'}.get(state, 'ok')
        fields = {'goal_id': goal_id, 'goal': list(goal), 'state': state, 'trials': 0,
                  'endpoint_error': float('nan'), 'cost': float('nan'), 'theta': [],
                  'reason': ''}
        fields.update(values)
        self.status_pub.publish(diagnostic('learner', level, state, fields,
                                           self.get_clock().now().to_msg(),
                                           self.setup.robot_name))

    def _wait_for_subscriber(self, publisher, timeout, replies=()):
        """Until ``publisher`` reaches a subscriber and each subscription of the ``replies``
        hears a publisher (right after a start, discovery can match one way first); False
        on timeout or shutdown."""
        deadline = time.monotonic() + timeout
        while publisher.get_subscription_count() == 0 or any(
                subscription.get_publisher_count() == 0 for subscription in replies):
            if time.monotonic() > deadline or self.replies.cancelled:
                return False
            time.sleep(0.01)
        return True

    def destroy_node(self):
        """Stop the worker first: waits end at once, the goal in hand ends ``failed``."""
        self._running = False
        self.replies.cancel()
        if self._worker.is_alive():
            self._worker.join(timeout=self.trial_timeout + 5.0)
        return super().destroy_node()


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
