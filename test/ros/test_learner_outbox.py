"""The learner's outbox end to end (simulator, learner and store as child processes): a task
learned while no store runs is reported ``stored: pending`` and kept in the outbox file;
the learner restarted (still no store: its outbox retries) and then a store started on a
database where another robot stored a task of the same goal learned after it: the retry is
acknowledged (learner/status says ``stored: True`` for that goal) and the newer task stays."""

import json
import sqlite3
import time

import numpy as np
import pytest

from core_fixtures import paper_setup
from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.cli.commands import System
from paramlearn_ros.core.knowledge.store import KnowledgeStore
from paramlearn_ros.core.knowledge.tasks import LearnedTask
from ros_fixtures import ros_environment

pytestmark = [pytest.mark.ros, pytest.mark.slow]

OFFSET = 4  # this module's ROS domain offset (modules run one after the other)
CONFIG = 'planar4.yaml'
GOAL = [2.0, 1.5]
GOAL_TIMEOUT = 90.0  # [s] a cold start on planar4
DELIVERY_TIMEOUT = 60.0  # [s] the restarted learner's outbox finds the new store within this


def queued(path):
    connection = sqlite3.connect(path)
    try:
        return connection.execute('SELECT COUNT(*) FROM outbox').fetchone()[0]
    finally:
        connection.close()


def test_a_task_learned_without_a_store_is_stored_after_a_learner_restart(tmp_path):
    outbox, database = tmp_path / 'outbox.db', tmp_path / 'knowledge.db'
    overrides = {'knowledge_store': {'database': str(database)},
                 'learner': {'outbox_file': str(outbox), 'query_timeout': 0.5}}
    with ros_environment(OFFSET):
        system = System(CONFIG, overrides, log_dir=tmp_path / 'logs')
        try:
            system.start(['simulator', 'learner'])  # no store
            with LearnerClient(name='test_outbox') as client:
                _learn_then_deliver(system, client, outbox, database, tmp_path / 'logs')
        finally:
            system.stop()
    store = KnowledgeStore(database)
    (task,) = store.tasks()
    assert task.goal.tolist() == GOAL
    np.testing.assert_array_equal(task.theta, np.full(len(task.theta), 0.01))  # the newer
    store.close()


def _learn_then_deliver(system, client, outbox, database, logs):
    client.wait_for_system(store=False)
    status = client.send_goal(GOAL, timeout=GOAL_TIMEOUT)
    assert status['state'] == 'converged' and status['knowledge'] == []  # cold
    assert status['stored'] == 'pending'
    goal_id = status['goal_id']
    assert queued(outbox) == 1
    system.stop(['learner'])
    assert queued(outbox) == 1  # kept across the restart
    system.start(['learner'])  # still no store: it retries with backoff
    status_topic = client.node.resolve_topic_name('learner/status')
    assert client.spin_until(lambda: client.node.count_publishers(status_topic) > 0,
                             DELIVERY_TIMEOUT)
    client.spin_until(lambda: False, 2.0)  # the restarted learner's first retries go unanswered
    assert queued(outbox) == 1
    _newer_task_of_the_goal(outbox, database)
    system.start(['knowledge_store'])  # the store is back

    def delivered():
        return any(s.get('goal_id') == goal_id and s.get('stored') == 'True'
                   for s in client.statuses)
    deadline = time.monotonic() + DELIVERY_TIMEOUT
    assert client.spin_until(delivered, DELIVERY_TIMEOUT), \
        (logs / 'learner.log').read_text()[-3000:]
    final = next(s for s in client.statuses if s.get('goal_id') == goal_id)
    assert final['state'] == 'converged' and final['trials'] == status['trials']
    assert client.spin_until(lambda: queued(outbox) == 0, max(1.0, deadline - time.monotonic()))
    assert client.summary()['tasks'] == 1


def _newer_task_of_the_goal(outbox, database):
    """Another robot's task of the queued goal, learned after the queued one, stored."""
    connection = sqlite3.connect(outbox)
    try:
        entry = json.loads(connection.execute('SELECT entry FROM outbox').fetchone()[0])
    finally:
        connection.close()
    assert entry['learned_at_ns'] < time.time_ns()
    setup = paper_setup()
    store = KnowledgeStore(database)
    store.add(LearnedTask(setup.knowledge_key, setup.structure, setup.q0, setup.qd0, GOAL,
                          np.full(setup.structure.dim, 0.01), 1.0, 2))  # created: now
    store.close()
