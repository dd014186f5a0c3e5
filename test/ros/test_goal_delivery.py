"""A goal reaches the learner serving: LearnerClient.send_goal publishes a topic goal once the
client's goal writer has matched the goal reader the learner's heartbeat names, not once *any*
reader of ``goal`` exists (a supervisor's, or a dead learner's listed until its lease ends);
LearnerClient.learn sends an action goal once the goal request reader of the learner's action
server, named in its heartbeat too, is listed alone or has been listed MATCH_SETTLE_S, not
once ``server_is_ready`` (true through a dead learner's server, matched until its lease ends).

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
from paramlearn_interfaces.action import LearnGoal
from rclpy.action import ActionServer
from rclpy.qos import DurabilityPolicy, QoSProfile

from paramlearn_ros.cli.client import LearnerClient, LearnerWatch
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_messages import ACTION_SERVER_QOS, GOAL_QOS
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
            # and the goal request readers of their action servers: two listed, so the
            # client waits MATCH_SETTLE_S from the listing of the serving one's
            actions = {i: client.watch.instances[i].action_reader
                       for i in (first.instance, second.instance)}
            assert actions == {first.instance: first.action_reader,
                               second.instance: second.action_reader}
            assert first.action_reader != second.action_reader
            assert None not in actions.values() and '' not in actions.values()
            assert client.spin_until(
                lambda: set(actions.values()) <= _request_readers(client), 10.0)
            assert client.spin_until(client.takes_action_goals, 10.0)


class LateActionServer(LearnerNode):
    """A learner whose learn_goal action server is made READER_LATE_S after its start; its
    beats name no goal request reader ('') until then."""

    delay = READER_LATE_S

    def _serve_actions(self):
        self.action_reader = ''
        self.late = threading.Timer(self.delay, super()._serve_actions)
        self.late.start()

    def destroy_node(self):
        self.late.cancel()
        self.late.join(timeout=5.0)
        if not hasattr(self, 'action_server'):  # the test ended before the timer
            super()._serve_actions()
        return super().destroy_node()


class LateBeyondTimeout(LateActionServer):
    delay = 60.0


def _request_readers(client):
    return {bytes(e.endpoint_gid).hex()
            for e in client.node.get_subscriptions_info_by_topic(client._request_topic,
                                                                 no_mangle=True)}


def test_an_action_goal_is_sent_once_the_serving_learners_request_reader_is_there():
    """A killed learner's action server (never spun: it answers nothing, its endpoints listed
    and matched, as a SIGKILLed learner's are until their lease ends) makes server_is_ready
    true before the restarted learner's server exists; requests are volatile: a goal sent then
    reached only the dead server (old code: 'the learner did not answer the goal')."""
    with private_context(OFFSET) as context:
        killed = rclpy.create_node('learner_killed', context=context)
        ActionServer(killed, LearnGoal, 'learn_goal', execute_callback=lambda handle: None,
                     **ACTION_SERVER_QOS)
        learner = LateActionServer(context=context)
        started = time.monotonic()
        try:
            with spinning(context, [learner], threads=2), \
                    LearnerClient(name='test_goal_delivery') as client:
                assert client.spin_until(
                    lambda: client.serving() and client.action.server_is_ready(),
                    READER_LATE_S - 1.0), 'the learner is not heard, or no server matched'
                assert learner.action_reader == ''  # what the old check sent the goal to
                assert not client.takes_action_goals()
                assert client.learn(UNREACHABLE, timeout=READER_LATE_S + 10.0)
                assert time.monotonic() - started >= READER_LATE_S
                result = client.wait(10.0)
                assert result['state'] == 'rejected', result
                assert 'outside the reachable workspace' in result['reason'], result
                assert learner.action_reader in _request_readers(client)
                assert len(_request_readers(client)) == 2  # the dead server's still listed
                # the reader is there now: the next goal goes at once
                sent = time.monotonic()
                assert client.learn(UNREACHABLE, timeout=10.0)
                assert client.wait(10.0)['state'] == 'rejected'
                assert time.monotonic() - sent < 5.0
        finally:
            learner.late.cancel()
            killed.destroy_node()


def test_a_learner_that_names_no_request_reader_yet_fails_the_goal_naming_itself():
    """A learner whose action server is not made within the client's timeout: learn() raises,
    naming the instance, and sends nothing (the killed server's match is not taken for it)."""
    with private_context(OFFSET) as context:
        killed = rclpy.create_node('learner_killed', context=context)
        ActionServer(killed, LearnGoal, 'learn_goal', execute_callback=lambda handle: None,
                     **ACTION_SERVER_QOS)
        learner = LateBeyondTimeout(context=context)
        try:
            with spinning(context, [learner], threads=2), \
                    LearnerClient(name='test_goal_delivery') as client:
                assert client.spin_until(
                    lambda: client.serving() and client.action.server_is_ready(), 10.0)
                with pytest.raises(RuntimeError, match=(
                        f'did not match the goal request reader of the learner serving '
                        rf'\(instance {learner.instance[:8]}, reader none yet\) within 1 s')):
                    client.learn(UNREACHABLE, timeout=1.0)
                assert client.goal_id is None  # nothing was sent
        finally:
            learner.late.cancel()
            killed.destroy_node()


def test_the_goal_request_reader_a_learner_names_is_its_latest_beats():
    watch = LearnerWatch()
    watch.beat('a', 1, 10, 1.0, 0.5, action_reader='')
    watch.beat('a', 1, 20, 2.0, 1.5, action_reader='01ab')
    watch.beat('a', 1, 15, 2.1, 2.0, action_reader='')  # an older beat, taken late
    assert watch.instances['a'].action_reader == '01ab'
    watch.beat('b', 2, 30, 3.0, 2.5)  # one that does not say
    assert watch.instances['b'].action_reader is None
