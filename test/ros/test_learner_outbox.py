"""The learner's outbox end to end (simulator, learner and store as child processes): a task
learned while no store runs is reported ``stored: pending`` and kept in the outbox file;
the learner restarted (still no store: its outbox retries) and then a store started, the
task is stored once and learner/status says ``stored: True`` for that goal."""

import sqlite3
import time

import pytest

from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.cli.commands import System
from paramlearn_ros.core.knowledge.store import KnowledgeStore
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
                _learn_then_deliver(system, client, outbox, tmp_path / 'logs')
        finally:
            system.stop()
    store = KnowledgeStore(database)
    (task,) = store.tasks()
    assert task.goal.tolist() == GOAL
    store.close()


def _learn_then_deliver(system, client, outbox, logs):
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
