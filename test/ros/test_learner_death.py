"""A learner that dies never strands a goal: the learner a process of its own (SIGKILLed),
the store and the simulator in process, LearnerClient as a user's.

The simulator is kept off its executor while a goal must stay in flight (its trial waits)."""

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.parameter import Parameter
from trajectory_msgs.msg import JointTrajectory

from paramlearn_ros.cli.client import SILENT_S, SPIN_STEP, LearnerClient
from paramlearn_ros.core.config import config_path
from paramlearn_ros.nodes.knowledge_store_node import KnowledgeStoreNode
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_common import diagnostic
from paramlearn_ros.nodes.ros_messages import INSTANCE_QOS
from paramlearn_ros.nodes.simulator_node import SimulatorNode
from ros_fixtures import ByStamp, paused, private_context, spinning

pytestmark = pytest.mark.ros

OFFSET = 4
RESULT_WITHIN_S = 10.0  # target: a killed learner's goal has its result this soon [s]
START_TIMEOUT = 60.0  # [s] a learner process is up (imports, model) on a loaded machine


@pytest.fixture(scope='module')
def system(tmp_path_factory):
    """Store and simulator on one context spun in a thread; ``learner()`` starts a learner
    process (killed at the end if still running)."""
    database = tmp_path_factory.mktemp('learner_death') / 'knowledge.db'
    processes = []
    with private_context(OFFSET) as context:
        nodes = {'store': KnowledgeStoreNode(context=context, parameter_overrides=[
                     Parameter('database', value=str(database))]),
                 'simulator': SimulatorNode(context=context)}

        def learner():
            process = subprocess.Popen(
                [sys.executable, '-m', 'paramlearn_ros.nodes.learner_node', '--ros-args',
                 '--params-file', str(config_path('planar4.yaml')),
                 '-p', 'trial_timeout:=30.0'], stdout=subprocess.DEVNULL)
            processes.append(process)
            return process
        with spinning(context, nodes, threads=2) as executor:
            try:
                yield {'context': context, 'executor': executor, 'learner': learner, **nodes}
            finally:
                for process in processes:
                    if process.poll() is None:
                        process.kill()
                    process.wait(10.0)


def _simulator_paused(system):
    """The simulator off the executor: the learner's trial in flight waits for it."""
    return paused(system['executor'], system['simulator'])


def _in_flight(client, feedforwards, goal):
    """An action goal accepted and its first trial sent (and held: the simulator is off)."""
    sent = set(feedforwards.messages)
    assert client.learn(goal)
    assert client.spin_until(lambda: set(feedforwards.messages) - sent, 30.0)


@pytest.mark.slow
def test_one_client_lives_through_two_learner_restarts(system):
    """SIGKILL of the learner during an action goal's trial, twice, one client throughout:
    each goal ends ``failed`` (action status ``aborted``) with the reason within 10 s (the
    first by the dead learner's silence, no learner running; the second with a new learner
    started at once: by its replacement or the silence, whichever comes first), and a goal
    the same client sends to each new learner converges."""
    process = system['learner']()
    with LearnerClient(name='test_learner_death') as client:
        feedforwards = ByStamp(client.node, JointTrajectory, 'feedforward')
        client.wait_for_system(timeout=START_TIMEOUT)
        for goal, after, at_once in (([1.7, 1.4], [1.8, 1.3], False),
                                     ([1.6, 1.5], [1.5, 1.6], True)):
            old = client.instance
            with _simulator_paused(system):
                _in_flight(client, feedforwards, goal)
                process.send_signal(signal.SIGKILL)
                killed = time.monotonic()
                if at_once:
                    process = system['learner']()
                result = client.wait(RESULT_WITHIN_S + 5.0)
                ended = time.monotonic() - killed
            assert result['state'] == 'failed' and result['status'] == 'aborted', result
            assert f'instance {old[:8]})' in result['reason'], result
            assert any(reason in result['reason'] for reason in (
                ('has not been alive', 'was replaced') if at_once
                else ('has not been alive',))), result
            assert ended <= RESULT_WITHIN_S, ended
            if not at_once:
                process = system['learner']()
            assert client.spin_until(lambda: client.instance != old and client.serving(),
                                     START_TIMEOUT)
            assert client.learn(after)
            result = client.wait(START_TIMEOUT)
            assert result['state'] == 'converged', result
    process.kill()  # no learner left beating for the tests after
    process.wait(10.0)


def test_a_goal_of_a_replaced_learner_ends_at_once(system):
    """Another learner process announcing itself (as a restarted one does) while an action
    goal of the learner (here in process) is in flight and a topic goal waits behind it:
    both clients end their goal at once, ``failed`` with the reason; the learner that has
    them is then told to cancel them."""
    learner = LearnerNode(context=system['context'], parameter_overrides=[
        Parameter('trial_timeout', value=30.0)])
    system['executor'].add_node(learner)
    try:
        _replaced(dict(system, learner_node=learner))
    finally:
        system['executor'].remove_node(learner)
        learner.destroy_node()


def _replaced(system):
    with LearnerClient(name='test_learner_replaced') as client, \
            LearnerClient(name='test_learner_replaced_topic') as topic_client:
        feedforwards = ByStamp(client.node, JointTrajectory, 'feedforward')
        client.wait_for_system(timeout=START_TIMEOUT)
        topic_client.wait_for_system(timeout=START_TIMEOUT)
        accepted_by, topic = system['learner_node'].instance, {}
        for one in (client, topic_client):  # its beat heard: the learner started last
            assert one.spin_until(lambda: one.instance == accepted_by, 10.0)
        waiter = threading.Thread(target=lambda: topic.update(
            topic_client.send_goal([1.5, 1.6], timeout=10.0)), daemon=True)
        with _simulator_paused(system):
            _in_flight(client, feedforwards, [1.6, 1.5])
            waiter.start()  # a topic goal queued behind it
            assert client.spin_until(lambda: len(system['learner_node']._open) == 2, 5.0)
            announcer = client.node.create_publisher(DiagnosticArray, 'learner/instance',
                                                     INSTANCE_QOS)
            announcer.publish(diagnostic('learner', 'ok', 'alive',
                                         {'instance': 'f' * 32, 'started_ns': time.time_ns(),
                                          'beat': 0, 'pid': os.getpid()},
                                         client.node.get_clock().now().to_msg()))
            started = time.monotonic()
            result = client.wait(5.0)
            ended = time.monotonic() - started
            waiter.join(5.0)
            topic_ended = time.monotonic() - started
            client.node.destroy_publisher(announcer)
            for goal_id in (result['goal_id'], topic.get('goal_id')):  # the learner has them
                assert client.cancel_goal(goal_id)[0]
        assert result['state'] == 'failed' and result['status'] == 'aborted', result
        assert f'instance {accepted_by[:8]}) was replaced' in result['reason'], result
        assert ended < 1.0, ended
        assert topic['state'] == 'failed' and 'was replaced' in topic['reason'], topic
        assert topic_ended < 1.0, topic_ended


def test_the_learner_started_last_serves_whatever_order_its_beats_come_in(system):
    """Beats of two learner instances (a publisher of the test's, no learner): the one
    started later first, then the earlier one's. The later stays the one serving; a goal
    sent between their starts was the earlier's and is lost (replaced), one sent after is
    the later's and is not, until the later sends no beat for SILENT_S."""
    with LearnerClient(name='test_learner_beats') as client:
        beats = client.node.create_publisher(DiagnosticArray, 'learner/instance',
                                             INSTANCE_QOS)
        # started after any real learner of this module (those of the tests before beat on)
        early, late = ('e' * 32, time.time_ns() + 10**11), ('f' * 32, time.time_ns() + 2 * 10**11)
        now = late[1] + 1  # a goal sent after both started

        def beat(instance, started_ns):
            beats.publish(diagnostic('learner', 'ok', 'alive',
                                     {'instance': instance, 'started_ns': started_ns,
                                      'beat': 0, 'pid': os.getpid()},
                                     client.node.get_clock().now().to_msg()))
        assert client.spin_until(lambda: beats.get_subscription_count() > 0, 10.0)
        beat(*late)
        assert client.spin_until(lambda: client.instance == late[0], 5.0)
        heard = time.monotonic()  # just after the later's one beat came
        beat(*early)  # delivered after the later one's: an old beat arriving late
        assert client.spin_until(lambda: client.holder(early[1] + 1) == early[0], 5.0)
        assert client.instance == late[0] and client.serving()
        assert 'was replaced' in client.lost(early[1] + 1)
        assert client.lost(now) is None
        assert client.spin_until(lambda: client.lost(now) is not None, SILENT_S + 2.0)
        assert time.monotonic() - heard >= SILENT_S - SPIN_STEP
        assert 'has not been alive' in client.lost(now) and not client.serving()
        client.node.destroy_publisher(beats)
