"""knowledge_store: learned tasks in SQLite or PostgreSQL, and first thetas for new goals
(§3.2).

Services (relative names): ``knowledge_store/query`` (paramlearn_interfaces/QueryKnowledge:
goal point -> first theta by the weighting of eqns 11-13, the neighbours used and the P_AB
residual; not ``known`` without knowledge), ``knowledge_store/store`` (StoreTask: a learned
task -> stored with its id, or refused with the reason; of two tasks of one goal the one
learned later, by ``learned_at``, is kept), ``knowledge_store/save``, ``load``,
``summary`` and ``goals`` (std_srvs/Trigger; goals: the learned goals, costs and trials as
JSON). Counts, summaries and goals are of this store's knowledge key.
"""

import json
import time

import numpy as np
from paramlearn_interfaces.srv import QueryKnowledge, StoreTask
from rclpy.node import Node
from std_srvs.srv import Trigger

from ..core.knowledge.idw import WEIGHTINGS
from ..core.knowledge.tasks import KnowledgeError, LearnedTask, TaskChecks, check_task
from ..core.knowledge.outbox import LATE, STORAGE_UNAVAILABLE
from ..core.knowledge.postgres import open_store, shown_url
from .ros_common import (declare, declare_task_setup, goal_coordinates, run_node,
                         theta_from_named, theta_labels)
from .ros_messages import SERVICE_QOS, fast_executor

GOALS_LISTED = 10_000  # knowledge_store/goals lists this many tasks at most (~0.5 MB JSON)
LEARNED_AHEAD_S = 60.0  # [s] a task learned later than this past the store's clock is
# refused: robots' clocks (NTP) differ by milliseconds, and a stamp far ahead would keep
# its task over every task of its goal learned before that stamp
MAX_TEXT = 1000  # [characters] a knowledge key or theta name longer than this is refused
# before anything else is read (ours are tens of characters)


class KnowledgeStoreNode(Node):
    """Serves the knowledge of one robot and structure class from a shared database."""

    def __init__(self, **kwargs):
        super().__init__('knowledge_store', **kwargs)
        self.setup = declare_task_setup(self)
        self.database = declare(self, 'database', ':memory:',
                                "SQLite file of learned tasks (':memory:' keeps none), or a "
                                'PostgreSQL database postgresql://user@host:port/db (the '
                                'store robots on several machines share).')
        self.snapshot = declare(self, 'snapshot', '',
                                'File that save/load use; empty: the database file itself.')
        self.weighting = declare(self, 'weighting', 'idw',
                                 'Estimate: idw (alpha = 1/d^2, eqn 12), mean or nearest.')
        self.neighbours = declare(self, 'neighbours', 8,
                                  'Nearest learned tasks used by an estimate (0: all).')
        self.checks = TaskChecks(
            declare(self, 'max_structure_size', 16,
                    'Tasks on structures with more basis functions per joint are refused.'),
            declare(self, 'goal_radius', 0.25,
                    "Refused when theta's endpoint on the model is farther from its goal [m]; "
                    '0: not checked (a true robot unlike its model).'),
            declare(self, 'cost_tolerance', 1e-3,
                    'Refused when the stated cost differs from J_c(theta) by more (relative).'),
            declare(self, 'max_theta', 1e4, 'Refused when any |theta_i| is larger.'),
            declare(self, 'max_task_trials', 1_000_000, 'Refused when a task claims more trials.'))
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f'weighting must be one of {WEIGHTINGS}, got {self.weighting!r}')
        if self.neighbours < 0:
            raise ValueError('neighbours must be >= 0')
        started = time.perf_counter()
        self.store = open_store(  # raises KnowledgeError, never overwrites
            self.database, max_structure_size=self.checks.max_structure_size)
        loaded_s = time.perf_counter() - started
        if getattr(self.store, 'read_only', ''):
            self.get_logger().warning(f'{self.database} is open read only '
                                      f'({self.store.read_only}): queries are answered, tasks '
                                      'refused until it is writable')
        if getattr(self.store, 'listen_error', ''):
            self.get_logger().warning("other stores' writes are not notified "
                                      f'({self.store.listen_error}): every query reads the '
                                      'change counter first until they are')
        if self.store.unindexed:
            self.get_logger().warning(f'{self.store.unindexed} stored tasks on structures '
                                      'beyond max_structure_size are not used')
        s = self.setup
        self._labels = theta_labels(s.robot.joint_names, s.structure)
        self.create_service(QueryKnowledge, 'knowledge_store/query', self.on_query,
                            qos_profile=SERVICE_QOS)
        self.create_service(StoreTask, 'knowledge_store/store', self.on_store,
                            qos_profile=SERVICE_QOS)
        self.create_service(Trigger, 'knowledge_store/save', self.on_save)
        self.create_service(Trigger, 'knowledge_store/load', self.on_load)
        self.create_service(Trigger, 'knowledge_store/summary', self.on_summary)
        self.create_service(Trigger, 'knowledge_store/goals', self.on_goals)
        self.get_logger().info(
            f'{self._count()} learned tasks of {s.knowledge_key} in {shown_url(self.database)} '
            f'(index of '
            f'{self.store.count()} tasks, {self.store.index_bytes() / 2 ** 20:.1f} MiB, loaded '
            f'in {loaded_s:.2f} s); serving {s.knowledge_key} with {s.structure.key}')

    def on_query(self, request, response):
        s = self.setup
        try:
            goal = np.array(goal_coordinates(request.goal, s.robot.task_axes, s.base_frame))
            found = self.store.query(s.knowledge_key, s.structure, s.q0, s.qd0, goal,
                                     self.weighting, self.neighbours)
        except (ValueError, KnowledgeError) as error:
            self.get_logger().error(f'query refused: {error}')
            response.reason = str(error)
            return response
        response.success = True
        response.weighting = self.weighting
        if found is None:
            return response
        response.known = True
        response.theta_names = self._labels
        response.theta = found.theta.tolist()
        response.family, response.size = s.structure.family, s.structure.size
        response.final_time = float(s.structure.T)
        response.neighbour_ids = [int(i) for i in found.task_ids]
        response.neighbour_distances = np.asarray(found.distances, float).tolist()
        response.neighbour_thetas = np.asarray(found.thetas, float).ravel().tolist()
        response.residual = float(found.residual)
        return response

    def on_store(self, request, response):
        try:
            deadline = request.deadline.sec + 1e-9 * request.deadline.nanosec
            if deadline and time.time() > deadline:
                raise ValueError(f'{LATE}; not stored')
            task = self._learned_task(request)
            response.task_id = self._keep(task)
        except (ValueError, OverflowError, KnowledgeError) as error:
            # the database failing (a full disk, a read-only file, an I/O error: nothing was
            # written) is not the task's fault: a learner's outbox sends it again
            unavailable = STORAGE_UNAVAILABLE if isinstance(error, KnowledgeError) else ''
            response.reason = f'{unavailable}{error}'
            self.get_logger().error(f'learned task refused: {response.reason}')
            return response
        response.stored = True
        if task.newer_stored is not None:
            response.reason = (f'acknowledged, not kept: task {response.task_id} of this goal, '
                               f'learned at {task.newer_stored:.6f}, is newer than this one '
                               f'(learned at {task.created:.6f}) and stays')
            self.get_logger().info(response.reason)
            return response
        self.get_logger().info(f'stored task {response.task_id} ({self._counted()} tasks of '
                               f'{self.setup.knowledge_key})')
        return response

    def _keep(self, task):
        """Check ``task`` (:func:`check_task`: ValueError with the reason) and store it;
        every entry path of learned tasks goes through here. Returns the task id."""
        check_task(task, self.setup.robot, self.setup.weights, self.checks)
        return self.store.add(task)

    def _learned_task(self, request):
        """The LearnedTask of a StoreTask request, on the structure its theta names;
        ValueError when it is malformed or of another robot or task class."""
        s = self.setup
        self._check_sizes(request)
        if request.knowledge_key != s.knowledge_key:
            raise ValueError(f'learned for {request.knowledge_key!r}, this store serves '
                             f'{s.knowledge_key!r}')
        if len(request.theta_names) != len(request.theta):
            raise ValueError(f'{len(request.theta_names)} theta names for '
                             f'{len(request.theta)} values')
        values = dict(zip(request.theta_names, request.theta))
        if len(values) != len(request.theta):
            raise ValueError('theta_names repeats a name')
        structure, theta = theta_from_named(values, s.robot.joint_names, request.final_time)
        if len(request.goal) != len(s.robot.task_axes):
            raise ValueError(f'goal has {len(request.goal)} coordinates, the task axes are '
                             f'{"".join(s.robot.task_axes)}')
        state = (len(request.q0) == len(s.q0) == len(request.qd0)
                 and np.allclose(request.q0, s.q0, rtol=0, atol=1e-9)
                 and np.allclose(request.qd0, s.qd0, rtol=0, atol=1e-9)
                 and abs(request.final_time - s.structure.T) <= 1e-9)
        if not state:
            raise ValueError(f'learned for another initial state or T than this store '
                             f'serves ({s.knowledge_key}, T = {s.structure.T:g} s)')
        if not (np.isfinite(request.compute_s) and request.compute_s >= 0):
            raise ValueError('compute_s must be finite and >= 0')
        return LearnedTask(s.knowledge_key, structure, s.q0, s.qd0, np.array(request.goal),
                           theta, request.cost, int(request.trials), request.compute_s,
                           self._learned_at(request))

    @staticmethod
    def _learned_at(request):
        """The request's ``learned_at`` [s, system clock] (now when zero); ValueError when
        it is more than LEARNED_AHEAD_S ahead of this store's clock."""
        now = time.time()
        learned_at = request.learned_at.sec + 1e-9 * request.learned_at.nanosec
        if not learned_at:
            return now
        if learned_at > now + LEARNED_AHEAD_S:
            raise ValueError(f'learned_at {learned_at:.3f} is {learned_at - now:.1f} s ahead of '
                             f"this store's clock (at most {LEARNED_AHEAD_S:g} s): the clocks "
                             'disagree')
        return learned_at

    def _check_sizes(self, request):
        """ValueError unless the request's sequences have sizes a task of this store can
        have, checked before any of their contents is read (a request of a million names
        is refused in microseconds, not after seconds of parsing): at most
        max_structure_size coefficients per joint, one value per name, goal, q0 and qd0 of
        the robot's sizes, the knowledge key and each name at most MAX_TEXT characters."""
        s = self.setup
        nq = len(s.robot.joint_names)
        most = self.checks.max_structure_size * nq
        if len(request.theta) > most or len(request.theta_names) > most:
            raise ValueError(f'{len(request.theta_names)} theta names and '
                             f'{len(request.theta)} values: at most {most} '
                             f'(max_structure_size {self.checks.max_structure_size} x {nq} '
                             'joints)')
        if len(request.goal) != len(s.robot.task_axes):
            raise ValueError(f'goal has {len(request.goal)} coordinates, the task axes are '
                             f'{"".join(s.robot.task_axes)}')
        if not len(request.q0) == len(request.qd0) == nq:
            raise ValueError(f'learned for another initial state: q0 and qd0 have '
                             f'{len(request.q0)} and {len(request.qd0)} values, the robot '
                             f'{nq} joints')
        if len(request.knowledge_key) > MAX_TEXT or any(
                len(name) > MAX_TEXT for name in request.theta_names):
            raise ValueError(f'a knowledge key or theta name longer than {MAX_TEXT} '
                             'characters')

    def _snapshot_path(self):
        path = self.snapshot or self.database
        if path == ':memory:':
            raise KnowledgeError("the database is ':memory:' and no snapshot file is set")
        return path

    def on_save(self, request, response):
        return self._snapshot(response, self.store.save,
                              'saved {total} tasks to {path} ({count} of {key})')

    def on_load(self, request, response):
        return self._snapshot(response, self.store.load,
                              'loaded {count} tasks of {key} from {path} ({total} in the file)')

    def _snapshot(self, response, operation, done):
        """Run save or load on the snapshot file and answer the Trigger with the outcome."""
        try:
            path = self._snapshot_path()
            total = operation(path)
            response.success = True
            response.message = done.format(count=self._count(), key=self.setup.knowledge_key,
                                           path=path, total=total)
        except (KnowledgeError, OSError) as error:  # a full disk, a read-only file: answered
            response.success = False
            response.message = f'{operation.__name__} failed: {error}'
            self.get_logger().error(response.message)
            return response
        self.get_logger().info(response.message)
        return response

    def on_summary(self, request, response):
        try:
            summary = {'database': shown_url(self.database),
                       'knowledge_key': self.setup.knowledge_key,
                       'tasks': self._count(), 'tasks_in_database': self.store.count(),
                       'index_bytes': self.store.index_bytes(),
                       'groups': self.store.summary(self.setup.knowledge_key)}
        except KnowledgeError as error:
            response.message = f'summary failed: {error}'
            self.get_logger().error(response.message)
            return response
        response.success = True
        response.message = json.dumps(summary)
        return response

    def on_goals(self, request, response):
        """The learned goals of this store's knowledge key (at most GOALS_LISTED), their
        costs and trials, as JSON: what ``paramlearn view`` draws."""
        try:
            tasks = self.store.tasks(self.setup.knowledge_key, GOALS_LISTED)
        except KnowledgeError as error:
            response.message = f'goals not listed: {error}'
            return response
        response.success = True
        response.message = json.dumps({'axes': list(self.setup.robot.task_axes),
                                       'goals': [[float(v) for v in t.goal] for t in tasks],
                                       'costs': [float(t.cost) for t in tasks],
                                       'trials': [int(t.trials) for t in tasks]})
        return response

    def _count(self):
        """Tasks of this store's knowledge key (the database may hold other robots')."""
        return self.store.count(self.setup.knowledge_key)

    def _counted(self):
        """:meth:`_count` for a log line: the error's text when the database fails."""
        try:
            return self._count()
        except KnowledgeError as error:
            return f'? ({error})'


def main(args=None):
    run_node(KnowledgeStoreNode, args, fast_executor)  # a query answered ~0.2 ms sooner


if __name__ == '__main__':
    main()
