"""Faults answered over ROS, in process: silent publishers on the reply topics, a full or
read-only knowledge database, a huge store request, a simulator that does not sign its
statuses for a learner that has a key.

Two systems on one private context: ``/quiet`` (store, simulator and learner, no key, and a
*bystander* node with silent publishers on every reply topic: default QoS, the simulator's
QoS and another message type) and ``/keyed`` (a learner with ``PARAMLEARN_TRIAL_KEY``, a
simulator without). The database is made full with SQLite's ``max_page_count`` and
read-only with ``query_only`` on the store's own connection (what a full disk and a
read-only file do: SQLITE_FULL, SQLITE_READONLY); bench faults does it with a real full
file system.
"""

import json
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from paramlearn_interfaces.srv import StoreTask
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from paramlearn_ros.core.knowledge.persistence import StorageError
from paramlearn_ros.core.knowledge.tasks import LearnedTask
from paramlearn_ros.core.structure.basis import Structure
from paramlearn_ros.nodes.knowledge_store_node import KnowledgeStoreNode
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_common import (TRIAL_REPLY_QOS, diagnostic_values, point_message,
                                             stamp_id)
from paramlearn_ros.nodes.ros_messages import FINAL_STATES, STATUS_QOS, parse_value
from paramlearn_ros.nodes.simulator_node import SimulatorNode
from paramlearn_ros.nodes.trial_auth import KEY_VARIABLE, new_key
from ros_fixtures import private_context, spinning, wait_for

pytestmark = pytest.mark.ros

OFFSET = 2  # this module's ROS domain offset (shared with test_bench_arm: one after the other)
GOAL_TIMEOUT = 60.0  # [s]
KEYED_TRIAL_TIMEOUT = 30.0  # [s] the keyed learner's trial_timeout: a goal must fail sooner
REPLY_TOPICS = {'endpoint': PointStamped, 'trial_state': JointState,
                'trial_record': JointTrajectory, 'simulator/status': DiagnosticArray}


class Watcher:
    """Goals and learner/status of one namespace."""

    def __init__(self, node, namespace):
        self.node, self.namespace, self.statuses = node, namespace, []
        self.goal_pub = node.create_publisher(PointStamped, f'{namespace}/goal', 10)
        node.create_subscription(DiagnosticArray, f'{namespace}/learner/status',
                                 lambda m: self.statuses.append(diagnostic_values(m)),
                                 STATUS_QOS)

    def goal(self, goal, timeout=GOAL_TIMEOUT):
        """Send ``goal``; its final status (values parsed) and the seconds it took."""
        assert wait_for(lambda: self.goal_pub.get_subscription_count() > 0)
        stamp = self.node.get_clock().now().to_msg()
        started = time.monotonic()
        self.goal_pub.publish(point_message(goal, '', stamp))
        goal_id = self.last_id = stamp_id(stamp)

        def final():
            return next(({k: parse_value(v) for k, v in s.items()} for s in list(self.statuses)
                         if s['goal_id'] == goal_id and s['state'] in FINAL_STATES), None)
        assert wait_for(lambda: final() is not None, timeout), f'goal {goal_id}: no status'
        return final(), time.monotonic() - started


@pytest.fixture(scope='module')
def ros(tmp_path_factory):
    database = tmp_path_factory.mktemp('reliability') / 'knowledge.db'
    with private_context(OFFSET) as context, pytest.MonkeyPatch.context() as patch, \
            private_context(OFFSET) as other:  # another participant: one may not hold two
        patch.delenv(KEY_VARIABLE, raising=False)  # types of a topic
        quick = [Parameter('random_starts', value=4), Parameter('query_timeout', value=1.0)]
        store = KnowledgeStoreNode(context=context, namespace='/quiet', parameter_overrides=[
            Parameter('database', value=str(database))])
        quiet = [store, SimulatorNode(context=context, namespace='/quiet'),
                 LearnerNode(context=context, namespace='/quiet', parameter_overrides=[
                     *quick, Parameter('trial_timeout', value=5.0)])]
        outbox_store = KnowledgeStoreNode(
            context=context, namespace='/outbox', parameter_overrides=[
                Parameter('database', value=str(database.with_name('outbox_store.db')))])
        queued = [outbox_store, SimulatorNode(context=context, namespace='/outbox'),
                  LearnerNode(context=context, namespace='/outbox', parameter_overrides=[
                      *quick, Parameter('trial_timeout', value=5.0), Parameter(
                          'outbox_file', value=str(database.with_name('outbox.db')))])]
        keyed = [SimulatorNode(context=context, namespace='/keyed')]
        patch.setenv(KEY_VARIABLE, new_key())  # the learner's only
        keyed.append(LearnerNode(context=context, namespace='/keyed', parameter_overrides=[
            *quick, Parameter('trial_timeout', value=KEYED_TRIAL_TIMEOUT)]))
        patch.delenv(KEY_VARIABLE)
        bystander = rclpy.create_node('bystander', namespace='/quiet', context=context)
        silent = [bystander.create_publisher(kind, topic, 10)  # default QoS: volatile
                  for topic, kind in REPLY_TOPICS.items()]
        silent += [bystander.create_publisher(kind, topic, TRIAL_REPLY_QOS)  # matched
                   for topic, kind in REPLY_TOPICS.items()]
        stranger = rclpy.create_node('stranger', namespace='/quiet', context=other)
        silent.append(stranger.create_publisher(String, 'trial_state', 10))  # another type
        probe = rclpy.create_node('probe', context=context)
        nodes = [*quiet, *queued, *keyed, bystander, probe]
        with spinning(context, nodes):
            try:
                yield {'probe': probe, 'store': store, 'learner': quiet[2], 'silent': silent,
                       'quiet': Watcher(probe, '/quiet'), 'keyed': Watcher(probe, '/keyed'),
                       'outbox_store': outbox_store, 'outbox': Watcher(probe, '/outbox')}
            finally:
                stranger.destroy_node()


def _trigger(probe, service):
    client = probe.create_client(Trigger, service)
    try:
        assert client.wait_for_service(timeout_sec=10.0)
        future = client.call_async(Trigger.Request())
        assert wait_for(future.done)
        return future.result()
    finally:
        probe.destroy_client(client)


def test_silent_publishers_on_the_reply_topics_never_stop_learning(ros):
    learner = ros['learner']
    for topic in REPLY_TOPICS:  # the learner sees the bystander's publishers first
        assert wait_for(lambda: sum(e.node_name == 'bystander' for e in
                                    learner.get_publishers_info_by_topic(f'/quiet/{topic}'))
                        >= 2)
    status, _ = ros['quiet'].goal([1.8, 1.3])
    assert status['state'] == 'converged', status
    assert str(status['stored']) == 'True', status


def _fill(store):
    """Make the database full: its size limited to the pages it has, then tasks of another
    robot (4 coefficients each) added until one is refused."""
    connection = store._connection
    pages, = connection.execute('PRAGMA page_count').fetchone()
    connection.execute(f'PRAGMA max_page_count = {pages}')
    small = Structure('monomial', 1, 1.0, 4)
    for k in range(100_000):
        try:
            store.add(LearnedTask('filler', small, np.zeros(4), np.zeros(4), [k * 1e-3, 0.0],
                                  np.zeros(4), 0.0, trials=1))
        except StorageError:
            return
    raise AssertionError('the database never filled')


def test_a_full_database_refuses_the_task_with_the_reason_and_the_next_is_stored(ros):
    store, watcher = ros['store'], ros['quiet']
    _fill(store.store)
    status, _ = watcher.goal([1.7, 1.5])
    assert status['state'] == 'converged' and str(status['stored']) == 'False', status
    assert 'storage unavailable' in status['reason'] and 'full' in status['reason'], status
    summary = json.loads(_trigger(ros['probe'], '/quiet/knowledge_store/summary').message)
    assert summary['tasks'] == 1  # the first test's; the node answers as before
    store.store._connection.execute('PRAGMA max_page_count = 1073741823')  # space freed
    status, _ = watcher.goal([1.6, 1.4])
    assert status['state'] == 'converged' and str(status['stored']) == 'True', status


def test_a_task_refused_for_want_of_storage_stays_in_the_outbox_and_is_stored_later(ros):
    store, watcher = ros['outbox_store'], ros['outbox']
    _fill(store.store)
    status, _ = watcher.goal([1.7, 1.5])
    assert status['state'] == 'converged' and status['stored'] == 'pending', status
    assert 'queued in the outbox: storage unavailable' in status['reason'], status
    store.store._connection.execute('PRAGMA max_page_count = 1073741823')  # space freed
    goal_id = watcher.last_id

    def stored():
        return any(s['goal_id'] == goal_id and s['state'] == 'converged'
                   and s.get('stored') == 'True' for s in list(watcher.statuses))
    assert wait_for(stored, 20.0), [s for s in watcher.statuses if s['goal_id'] == goal_id]
    assert store.store.count(store.setup.knowledge_key) == 1


def test_save_and_load_on_a_failing_database_answer_with_the_error(ros, tmp_path):
    store, probe = ros['store'], ros['probe']
    store.store._connection.execute('PRAGMA query_only = 1')  # read-only
    try:
        answer = _trigger(probe, '/quiet/knowledge_store/load')  # the file itself: re-read
        assert answer.success, answer.message
        (tmp_path / 'file').write_text('')
        store.snapshot = str(tmp_path / 'file' / 'snapshot.db')  # a directory that is a file
        answer = _trigger(probe, '/quiet/knowledge_store/save')
        assert not answer.success and 'save failed' in answer.message, answer.message
        store.snapshot = str(tmp_path / 'snapshot.db')
        store.store._connection.execute('PRAGMA query_only = 0')
        assert _trigger(probe, '/quiet/knowledge_store/save').success
        store.store._connection.execute('PRAGMA query_only = 1')
        answer = _trigger(probe, '/quiet/knowledge_store/load')  # replaces: a write
        assert not answer.success and 'readonly' in answer.message, answer.message
    finally:
        store.store._connection.execute('PRAGMA query_only = 0')
        store.snapshot = ''
    assert _trigger(probe, '/quiet/knowledge_store/summary').success


@pytest.mark.parametrize('names, values', [(1_000_000, 1_000_000), (1_000_000, 12),
                                           (12, 1_000_000)])
def test_a_huge_store_request_is_refused_before_its_contents_are_read(ros, names, values):
    store = ros['store']
    request = StoreTask.Request(knowledge_key=store.setup.knowledge_key,
                                theta_names=[f'joint1/monomial/{k}' for k in range(names)],
                                theta=[0.0] * values, goal=[1.0, 1.0])
    started = time.perf_counter()
    response = store.on_store(request, StoreTask.Response())
    took = time.perf_counter() - started
    assert not response.stored and 'at most 64' in response.reason, response.reason
    assert took < 0.05  # parsing a million names took seconds


def test_an_unsigned_simulator_status_fails_the_goal_at_once(ros):
    status, took = ros['keyed'].goal([1.8, 1.3], timeout=KEYED_TRIAL_TIMEOUT + 30.0)
    assert status['state'] == 'failed', status
    assert 'unsigned simulator/status' in status['reason'], status
    assert 'PARAMLEARN_TRIAL_KEY' in status['reason']
    assert took < KEYED_TRIAL_TIMEOUT / 2, took
