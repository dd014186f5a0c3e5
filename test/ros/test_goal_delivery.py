"""A topic goal reaches the learner serving: LearnerClient.send_goal publishes it once the
client's goal writer has matched the goal reader the learner's heartbeat names, not once *any*
reader of ``goal`` exists (a supervisor's, or a dead learner's listed until its lease ends).

``goal`` is volatile (GOAL_QOS): a writer delivers a sample only to the readers it has matched
when it publishes. A restarted learner beats as soon as it is up; whether the client's writer
has matched its goal reader by then is discovery's affair (the learner's subscription and
its beats' writer are announced separately). Here the learner's goal reader comes
READER_LATE_S after its first beats, deterministically, while another node's reader on
``goal`` has long matched: the old check sent the goal at once and it was lost (no status,
the client waiting its whole timeout). Every wait has a timeout.
"""

import threading
import time

import pytest
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.qos import DurabilityPolicy, QoSProfile

from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_messages import GOAL_QOS
from ros_fixtures import private_context, spinning

pytestmark = pytest.mark.ros

OFFSET = 1  # shared with test_view (modules run one after the other)
READER_LATE_S = 3.0  # [s] the learner's goal reader comes this long after its start
UNREACHABLE = [5.0, 5.0]  # [m] outside planar4's reach: rejected at once, a final status


class LateGoalReader(LearnerNode):
    """A learner whose goal subscription is made READER_LATE_S after its start; its beats
    name no reader ('') until then."""

    def _subscribe_goals(self):
        self.goal_reader = ''
        self.late = threading.Timer(READER_LATE_S, super()._subscribe_goals)
        self.late.start()


def _graph_readers(client):
    return {bytes(e.endpoint_gid).hex()
            for e in client.node.get_subscriptions_info_by_topic(
                client.goal_pub.topic_name)}


def test_a_goal_is_sent_once_the_serving_learners_reader_matched_not_any_reader():
    with private_context(OFFSET) as context:
        up = rclpy.create_node('paramlearn_up', context=context)  # a supervisor's readers
        up.create_subscription(PointStamped, 'goal', lambda message: None, GOAL_QOS)
        up.create_subscription(PointStamped, 'goal', lambda message: None,  # never matches
                               QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        learner = LateGoalReader(context=context)
        started = time.monotonic()
        try:
            with spinning(context, [up, learner], threads=2), \
                    LearnerClient(name='test_goal_delivery') as client:
                assert client.spin_until(
                    lambda: client.serving() and client.goal_pub.get_subscription_count() > 0,
                    READER_LATE_S - 1.0), 'the learner is not heard, or up not matched'
                assert learner.goal_reader == ''  # what the old check sent the goal to
                status = client.send_goal(UNREACHABLE, timeout=READER_LATE_S + 15.0)
                assert time.monotonic() - started >= READER_LATE_S
                assert status['state'] == 'rejected', status
                assert 'outside the reachable workspace' in status['reason'], status
                assert status['instance'] == learner.instance == client.instance
                assert learner.goal_reader in _graph_readers(client)
                # the reader is there now: the next goal goes at once
                sent = time.monotonic()
                status = client.send_goal(UNREACHABLE, timeout=10.0)
                assert status['state'] == 'rejected', status
                assert time.monotonic() - sent < 5.0
        finally:
            learner.late.cancel()


def test_the_learner_names_its_own_goal_reader_in_its_beats():
    """Two learners on one namespace: each beat names the reader of its own process."""
    with private_context(OFFSET) as context:
        first = LearnerNode(context=context, namespace='/pair')
        second = LearnerNode(context=context, namespace='/pair')
        with spinning(context, [first, second], threads=2), \
                LearnerClient(namespace='/pair', name='test_goal_delivery') as client:
            assert client.spin_until(lambda: {first.instance, second.instance} <= set(
                client.watch.instances), 10.0), 'the learners are not heard'
            named = {i: client.watch.instances[i].goal_reader
                     for i in (first.instance, second.instance)}
            assert named == {first.instance: first.goal_reader,
                             second.instance: second.goal_reader}
            assert first.goal_reader != second.goal_reader
            assert client.spin_until(
                lambda: {first.goal_reader, second.goal_reader} <= _graph_readers(client), 10.0)
            assert client.spin_until(client.takes_goals, 10.0)
