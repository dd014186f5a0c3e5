"""knowledge_store: learned tasks in SQLite, and first thetas for new goals (§3.2).

Topics (relative): ``knowledge_store/query`` (PointStamped goal in; stamp = request id) ->
``knowledge_store/estimate`` (JointState named vector; empty when there is no knowledge);
``learned`` (JointState named vector of a learned task) -> ``knowledge_store/stored``
(DiagnosticArray acknowledgement: committed, or the reason it was refused).
Services: ``knowledge_store/save``, ``knowledge_store/load``, ``knowledge_store/summary``
(std_srvs/Trigger).
"""

import json

import numpy as np

from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from .knowledge import (WEIGHTINGS, KnowledgeError, KnowledgeStore, LearnedTask, TaskChecks,
                        check_task)
from .ros_common import (class_entries, declare, declare_task_setup, diagnostic,
                         named_vector, pick, read_named, run_node, stamp_id, task_point,
                         theta_from_named, theta_labels)


class KnowledgeStoreNode(Node):
    """Serves the knowledge of one robot and structure class from a shared database."""

    def __init__(self, **kwargs):
        super().__init__('knowledge_store', **kwargs)
        self.setup = declare_task_setup(self)
        self.database = declare(self, 'database', ':memory:',
                                "SQLite file of learned tasks (':memory:' keeps none).")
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
                    "Refused when theta's endpoint on the model is farther from its goal [m]."),
            declare(self, 'cost_tolerance', 1e-3,
                    'Refused when the stated cost differs from J_c(theta) by more (relative).'),
            declare(self, 'max_theta', 1e4, 'Refused when any |theta_i| is larger.'),
            declare(self, 'max_task_trials', 1_000_000, 'Refused when a task claims more trials.'))
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f'weighting must be one of {WEIGHTINGS}, got {self.weighting!r}')
        if self.neighbours < 0:
            raise ValueError('neighbours must be >= 0')
        self.store = KnowledgeStore(self.database)  # raises KnowledgeError, never overwrites
        s = self.setup
        self._labels = theta_labels(s.robot.joint_names, s.structure)
        self._goal_labels = [f'goal/{a}' for a in s.robot.task_axes]
        self.estimate_pub = self.create_publisher(JointState, 'knowledge_store/estimate', 10)
        self.stored_pub = self.create_publisher(DiagnosticArray, 'knowledge_store/stored', 10)
        self.create_subscription(PointStamped, 'knowledge_store/query', self.on_query, 10)
        self.create_subscription(JointState, 'learned', self.on_learned, 10)
        self.create_service(Trigger, 'knowledge_store/save', self.on_save)
        self.create_service(Trigger, 'knowledge_store/load', self.on_load)
        self.create_service(Trigger, 'knowledge_store/summary', self.on_summary)
        self.get_logger().info(
            f'{self.store.count()} learned tasks in {self.database}; serving '
            f'{s.knowledge_key} with {s.structure.key}')

    def on_query(self, message):
        s = self.setup
        try:
            goal = task_point(message, s.robot.task_axes)
            found = self.store.query(s.knowledge_key, s.structure, s.q0, s.qd0, goal,
                                     self.weighting, self.neighbours)
        except ValueError as error:
            self.get_logger().error(f'query {stamp_id(message.header.stamp)}: {error}')
            found = None
        if found is None:
            self.estimate_pub.publish(named_vector([], [], message.header.stamp, 'none'))
            return
        names = self._labels + [f'neighbour/{i}' for i in found.task_ids] + ['residual']
        values = list(found.theta) + list(found.distances) + [found.residual]
        for task_id, theta in zip(found.task_ids, found.thetas):
            names += [f'neighbour/{task_id}/{label}' for label in self._labels]
            values += list(theta)
        self.estimate_pub.publish(named_vector(names, values, message.header.stamp,
                                               self.weighting))

    def on_learned(self, message):
        task_id = stamp_id(message.header.stamp)
        try:
            stored = self._keep(self._learned_task(message))
        except (ValueError, OverflowError, KnowledgeError) as error:
            self.get_logger().error(f'learned task {task_id} refused: {error}')
            self.stored_pub.publish(diagnostic('knowledge_store', 'error', 'refused',
                                               {'request': task_id, 'reason': str(error)},
                                               message.header.stamp))
            return
        self.stored_pub.publish(diagnostic(
            'knowledge_store', 'ok', 'stored',
            {'request': task_id, 'task_id': stored, 'tasks': self.store.count()},
            message.header.stamp))

    def _keep(self, task):
        """Check ``task`` (:func:`check_task`: ValueError with the reason) and store it;
        every entry path of learned tasks goes through here. Returns the task id."""
        check_task(task, self.setup.robot, self.setup.weights, self.checks)
        return self.store.add(task)

    def _learned_task(self, message):
        """The LearnedTask of a ``learned`` named vector, on the structure it names;
        ValueError when it is malformed or of another robot or task class."""
        s = self.setup
        if message.header.frame_id != s.knowledge_key:
            raise ValueError(f'learned for {message.header.frame_id!r}, this store serves '
                             f'{s.knowledge_key!r}')
        values = read_named(message)
        structure, theta = theta_from_named(values, s.robot.joint_names, s.structure.T)
        class_names, class_values = class_entries(s)
        if not np.allclose(pick(values, class_names), class_values, rtol=0, atol=1e-9):
            raise ValueError(f'learned for another initial state or T than this store '
                             f'serves ({s.knowledge_key}, T = {s.structure.T:g} s)')
        expected = len(theta) + len(self._goal_labels) + 3 + len(class_names)
        if len(values) != expected:
            raise ValueError(f'learned task has {len(values)} entries, expected {expected} '
                             '(theta, goal, cost, trials, compute_s and the task class)')
        cost, trials, compute_s = pick(values, ['cost', 'trials', 'compute_s'])
        if trials != int(trials) or not 0 <= trials < 2 ** 31 or compute_s < 0:
            raise ValueError('trials must be a non-negative integer and compute_s >= 0')
        return LearnedTask(s.knowledge_key, structure, s.q0, s.qd0,
                           pick(values, self._goal_labels), theta, cost, int(trials),
                           compute_s)

    def _snapshot_path(self):
        path = self.snapshot or self.database
        if path == ':memory:':
            raise KnowledgeError("the database is ':memory:' and no snapshot file is set")
        return path

    def on_save(self, request, response):
        return self._snapshot(response, self.store.save, 'saved {count} tasks to {path}')

    def on_load(self, request, response):
        return self._snapshot(response, self.store.load, 'loaded {count} tasks from {path}')

    def _snapshot(self, response, operation, done):
        """Run save or load on the snapshot file and answer the Trigger with the outcome."""
        try:
            path = self._snapshot_path()
            count = operation(path)
            response.success, response.message = True, done.format(count=count, path=path)
        except (KnowledgeError, OSError) as error:
            response.success = False
            response.message = f'{operation.__name__} failed: {error}'
        self.get_logger().info(response.message)
        return response

    def on_summary(self, request, response):
        response.success = True
        response.message = json.dumps({'database': self.database,
                                       'tasks': self.store.count(),
                                       'index_bytes': self.store.index_bytes(),
                                       'groups': self.store.summary()})
        return response


def main(args=None):
    run_node(KnowledgeStoreNode, args)


if __name__ == '__main__':
    main()
