"""The learn_goal action under a burst, and cancels: a learner, store and simulator in
process, clients (LearnerClient) on their own contexts as a user's would be.

The learner's trials wait while the simulator is off the executor, so a goal stays in flight
as long as a test needs it to."""

import contextlib
import sys
import time

import pytest
from paramlearn_interfaces.action import LearnGoal
from rclpy.parameter import Parameter
from trajectory_msgs.msg import JointTrajectory

from core_fixtures import THETA0
from paramlearn_ros.cli import main as cli
from paramlearn_ros.cli.client import LearnerClient, run_cancel
from paramlearn_ros.nodes.knowledge_store_node import KnowledgeStoreNode
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_messages import FINAL_STATES, point_message
from paramlearn_ros.nodes.simulator_node import SimulatorNode
from ros_fixtures import ByStamp, paused, private_context, spinning, wait_for

pytestmark = pytest.mark.ros

OFFSET = 6
CANCEL_WITHIN_S = 0.2  # target: a queued goal's cancel takes effect within this [s]
GOAL = [1.7, 1.4]
HEAD = [2.0, 1.5]  # the paper's goal: 19 trials from THETA0 with the paper's method


@pytest.fixture(scope='module')
def system(tmp_path_factory):
    """Store, simulator and learner (the paper's method from THETA0, trial_timeout 30 s, a
    queue of 2) on one context, and its executor."""
    database = tmp_path_factory.mktemp('action_goals') / 'knowledge.db'
    with private_context(OFFSET) as context:
        nodes = {'store': KnowledgeStoreNode(context=context, parameter_overrides=[
                     Parameter('database', value=str(database))]),
                 'simulator': SimulatorNode(context=context),
                 'learner': LearnerNode(context=context, parameter_overrides=[
                     Parameter('trial_timeout', value=30.0), Parameter('queue_size', value=2),
                     Parameter('method', value='paper'),  # 19 trials from THETA0 to HEAD
                     Parameter('cold_start', value='initial_theta'),
                     Parameter('initial_theta', value=[float(v) for v in THETA0])])}
        with spinning(context, nodes) as executor:
            yield {'executor': executor, **nodes}


@pytest.fixture
def client(system):
    with LearnerClient(name='test_action_goals') as learner:
        learner.wait_for_system(timeout=30.0)
        yield learner


def _simulator_paused(system):
    """The simulator off the executor: the learner's trial in flight waits for it."""
    return paused(system['executor'], system['simulator'])


def _final(client, goal_id, timeout=10.0):
    """The final learner/status of ``goal_id``, and when it came (monotonic)."""
    found = {}

    def arrived():
        for status in client.statuses:
            if status.get('goal_id') == goal_id and status.get('state') in FINAL_STATES:
                found.setdefault('status', status)
                found.setdefault('at', time.monotonic())
        return bool(found)
    assert client.spin_until(arrived, timeout), f'no final status of {goal_id}'
    return found['status'], found['at']


def test_queued_goals_are_canceled_at_once_and_the_one_in_flight_after_its_trial(
        system, client, capsys):
    """With the first goal's trial held in flight: a queued action goal's cancel and a
    queued topic goal's ``learner/cancel`` end them ``canceled`` within 0.2 s; an unknown id
    is refused with the reason; the goal in flight ends ``canceled`` once its trial is
    answered, after no further trial."""
    feedforwards = ByStamp(client.node, JointTrajectory, 'feedforward')
    with _simulator_paused(system):
        head = client.send_goal(HEAD, wait=False)
        assert client.spin_until(lambda: feedforwards.messages, 10.0)  # its trial in flight
        topic_goal = client.send_goal([1.6, 1.3], wait=False)
        assert client.learn([1.5, 1.5])
        assert wait_for(lambda: topic_goal in system['learner']._open)
        started = time.monotonic()
        assert client.cancel()
        assert client.spin_until(client.is_done, 5.0)
        action_canceled = time.monotonic() - started
        result = client.result()
        started = time.monotonic()
        accepted, reason = client.cancel_goal(topic_goal)
        status, at = _final(client, topic_goal)
        topic_canceled = at - started
        refused = client.cancel_goal('1.000000001')
        command = cli.build_parser(['cancel']).parse_args(['cancel', '1.000000002'])
        assert command.handler == ('client', 'run_cancel')
        assert run_cancel(command) == 1  # paramlearn cancel: refused, the reason printed
        assert "no goal '1.000000002' is queued" in capsys.readouterr().out
        in_flight = client.cancel_goal(head)
        assert client.cancel_goal(topic_goal)[0] is False  # already final
    head_status, _ = _final(client, head, 40.0)
    assert result['state'] == 'canceled' and result['status'] == 'canceled', result
    assert 'while queued' in result['reason'] and result['trials'] == 0
    assert action_canceled <= CANCEL_WITHIN_S, action_canceled
    assert accepted and reason == 'canceled', reason
    assert status['state'] == 'canceled' and 'while queued' in status['reason']
    assert topic_canceled <= CANCEL_WITHIN_S, topic_canceled
    assert refused == (False, "no goal '1.000000001' is queued or being learned")
    assert in_flight == (True, 'ends after the trial in flight')
    assert head_status['state'] == 'canceled' and head_status['trials'] == 1, head_status


@pytest.mark.slow
def test_a_burst_of_action_goals_from_four_clients_gets_a_response_and_result_each(system):
    """200 goals at once, 50 from each of 4 clients, while the learner's trial waits: every
    goal gets its goal response and its result, each client its own: 197 are accepted and
    then ``rejected`` at once for the full queue, with the reason (rclpy's default depth of
    10 lost most of them); the one in flight and the 2 queued end ``canceled``."""
    per_client, clients = 50, [_client(f'burst{k}') for k in range(4)]
    futures = {}
    try:
        for learner in clients:
            learner.wait_for_system(timeout=30.0)
        with _simulator_paused(system):
            futures = {learner: [learner.action.send_goal_async(LearnGoal.Goal(
                goal=point_message(GOAL, '', learner.ids.next()))) for _ in range(per_client)]
                for learner in clients}
            assert wait_for(lambda: _answered(futures) >= 4 * per_client - 3, 30.0, poll=0.0)
            cancels = [f.result().cancel_goal_async() for sent in futures.values()
                       for f in sent if not f.result_future.done()]
        assert wait_for(lambda: _answered(futures) == 4 * per_client
                        and all(c.done() for c in cancels), 30.0, poll=0.0)
        assert len(cancels) == 3 and all(c.result().goals_canceling for c in cancels)
        for learner, sent in futures.items():
            ids = {bytes(f.result().goal_id.uuid).hex() for f in sent}
            assert {f.result_future.result().result.goal_id for f in sent} == ids
    finally:
        for learner in clients:
            learner.close()
    results = [f.result_future.result().result for sent in futures.values() for f in sent]
    states = [r.state for r in results]
    assert (states.count('canceled'), states.count('rejected')) == (3, 4 * per_client - 3)
    assert all(r.reason == 'goal queue is full (2 waiting)' for r in results
               if r.state == 'rejected')


def _client(name):
    """A LearnerClient on rclpy's EventsExecutor, as outside pytest (it enables
    faulthandler on stderr, which pytest's capture replaces by no file)."""
    with contextlib.redirect_stderr(sys.__stderr__):
        return LearnerClient(name=name)


def _answered(futures):
    """Spin each client once; the goals whose result came (a goal's result is asked for
    once its goal response came)."""
    count = 0
    for learner, sent in futures.items():
        learner.executor.spin_once(timeout_sec=0.005)
        for future in sent:
            if future.done() and not hasattr(future, 'result_future'):
                future.result_future = future.result().get_result_async()
            count += hasattr(future, 'result_future') and future.result_future.done()
    return count
