"""Trust over ROS, in process: forged and inconsistent trial replies, implausible tasks.

A *forger* node on the same domain reads every ``feedforward`` and answers it at once, before
the simulator (which first simulates): a goal must still converge on the simulator's replies.
Two systems: ``/signed`` (learner and simulator share a ``PARAMLEARN_TRIAL_KEY``: replies count
only when the simulator's signed status names them) and ``/plain`` (no key: replies count when
they agree with each other). A knowledge store with its default checks in ``/store``.
"""

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from core_fixtures import THETA0, paper_setup
from paramlearn_interfaces.srv import StoreTask

from paramlearn_ros.core.structure.basis import Structure
from paramlearn_ros.nodes.knowledge_store_node import KnowledgeStoreNode
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_common import (TRIAL_REPLY_QOS, diagnostic, diagnostic_values,
                                             joint_state_message, point_message, stamp_id,
                                             theta_labels, trajectory_message)
from paramlearn_ros.nodes.simulator_node import SimulatorNode
from paramlearn_ros.nodes.trial_auth import KEY_VARIABLE, new_key
from ros_fixtures import private_context, spinning, wait_for

pytestmark = pytest.mark.ros

TIMEOUT = 10.0
GOAL_TIMEOUT = 60.0
TOLERANCE = 1e-4  # the learner's endpoint_tolerance [m]
OFFSET = 3  # this module's ROS domain offset


class Forger:
    """Answers every feedforward in ``namespace`` at once with replies of its own choosing."""

    def __init__(self, context, namespace):
        self.node = rclpy.create_node('forger', namespace=namespace, context=context)
        self.kinds = set()
        self.offset = np.zeros(2)  # added to the goal in the forged endpoint [m]
        self.goal = np.zeros(2)
        self.forged = 0
        node = self.node
        self.publishers = {  # the simulator's QoS, so that the learner hears them
            'endpoint': node.create_publisher(PointStamped, 'endpoint', TRIAL_REPLY_QOS),
            'trial_state': node.create_publisher(JointState, 'trial_state', TRIAL_REPLY_QOS),
            'trial_record': node.create_publisher(JointTrajectory, 'trial_record',
                                                  TRIAL_REPLY_QOS),
            'simulator/status': node.create_publisher(DiagnosticArray, 'simulator/status',
                                                      TRIAL_REPLY_QOS)}
        node.create_subscription(JointTrajectory, 'feedforward', self._on_feedforward, 10)

    def _on_feedforward(self, message):
        stamp, names = message.header.stamp, paper_setup().robot.joint_names
        zeros = np.zeros((2, len(names)))
        replies = {
            'endpoint': point_message(self.goal + self.offset, 'base_link', stamp),
            'trial_state': joint_state_message(names, zeros[0], zeros[0], zeros[0], stamp),
            'trial_record': trajectory_message(names, [0.0, 1.0], zeros, zeros, zeros, stamp,
                                               'base_link', effort=zeros),
            'simulator/status': diagnostic('simulator', 'error', 'rejected',
                                           {'trial_id': stamp_id(stamp), 'reason': 'forged'},
                                           stamp)}
        for kind in sorted(self.kinds):
            self.publishers[kind].publish(replies[kind])
            self.forged += 1


class Watcher:
    """learner/status of one namespace, and goals sent there."""

    def __init__(self, node, namespace):
        self.statuses = []
        self.goal_pub = node.create_publisher(PointStamped, f'{namespace}/goal', 10)
        node.create_subscription(DiagnosticArray, f'{namespace}/learner/status',
                                 lambda m: self.statuses.append(diagnostic_values(m)), 50)

    def goal(self, goal, stamp):
        assert wait_for(lambda: self.goal_pub.get_subscription_count() > 0)
        self.goal_pub.publish(point_message(goal, '', stamp))
        goal_id = stamp_id(stamp)

        def final():
            return next((s for s in list(self.statuses) if s['goal_id'] == goal_id
                         and s['state'] in ('converged', 'failed', 'rejected')), None)
        assert wait_for(lambda: final() is not None, GOAL_TIMEOUT), f'goal {goal_id}: no status'
        return final()


def _system(context, namespace):
    learner = LearnerNode(context=context, namespace=namespace, parameter_overrides=[
        Parameter('random_starts', value=4), Parameter('query_timeout', value=0.2),
        Parameter('trial_timeout', value=3.0)])
    return [SimulatorNode(context=context, namespace=namespace), learner]


@pytest.fixture(scope='module')
def ros():
    with private_context(OFFSET) as context, pytest.MonkeyPatch.context() as patch:
        patch.setenv(KEY_VARIABLE, new_key())
        signed = _system(context, '/signed')
        patch.delenv(KEY_VARIABLE)
        plain = _system(context, '/plain')
        store = KnowledgeStoreNode(context=context, namespace='/store')
        forgers = {ns: Forger(context, ns) for ns in ('/signed', '/plain')}
        probe = rclpy.create_node('probe', context=context)
        nodes = [*signed, *plain, store, probe, *(f.node for f in forgers.values())]
        with spinning(context, nodes):
            yield {'probe': probe, 'forgers': forgers, 'clock': probe.get_clock()}


def _learn(ros, namespace, goal):
    watcher = Watcher(ros['probe'], namespace)
    return watcher.goal(goal, ros['clock'].now().to_msg())


@pytest.mark.slow
@pytest.mark.parametrize('kinds', [
    ('endpoint', 'trial_state', 'trial_record', 'simulator/status'),
    ('endpoint', 'trial_state', 'trial_record'),
    ('simulator/status',)])
def test_replies_forged_by_another_node_are_ignored_and_the_goal_converges(ros, kinds):
    forger = ros['forgers']['/signed']
    goal = np.array([1.8, 1.4])
    forger.kinds, forger.goal, forger.offset, forger.forged = set(kinds), goal, 0.0, 0
    try:
        status = _learn(ros, '/signed', goal.tolist())
    finally:
        forger.kinds = set()
    assert forger.forged >= len(kinds)  # the forgeries were sent, first
    assert status['state'] == 'converged', status
    error = float(status['endpoint_error'])
    assert 0.0 < error < TOLERANCE  # the simulator's endpoint, not the forged exact goal


def test_a_reply_set_that_disagrees_with_itself_is_ignored(ros):
    """Without a key: the forged endpoint (a metre off) disagrees with every final state."""
    forger = ros['forgers']['/plain']
    goal = np.array([1.6, 1.5])
    forger.kinds = {'endpoint', 'trial_state', 'trial_record'}
    forger.goal, forger.offset, forger.forged = goal, np.array([1.0, 0.0]), 0
    try:
        status = _learn(ros, '/plain', goal.tolist())
    finally:
        forger.kinds = set()
    assert forger.forged >= 3
    assert status['state'] == 'converged', status
    assert 0.0 < float(status['endpoint_error']) < TOLERANCE


# ------------------------------------------------------------------ the store
def _task(goal=None, theta=THETA0, cost=None, trials=2, structure=None):
    """A StoreTask request: by default theta0 with its own endpoint and cost (plausible)."""
    setup = paper_setup()
    structure = structure or setup.structure
    problem = setup.problem([0.0, 0.0])
    request = StoreTask.Request()
    request.knowledge_key = setup.knowledge_key
    request.theta_names = theta_labels(setup.robot.joint_names, structure)
    request.theta = [float(v) for v in theta]
    request.goal = [float(v) for v in (problem.endpoint(THETA0) if goal is None else goal)]
    request.q0, request.qd0 = setup.q0.tolist(), setup.qd0.tolist()
    request.final_time = float(setup.structure.T)
    request.cost = float(setup.criterion(problem).value(THETA0) if cost is None else cost)
    request.trials = int(trials)
    return request


def _store(ros, request):
    probe = ros['probe']
    if not hasattr(probe, 'store_client'):
        probe.store_client = probe.create_client(StoreTask, '/store/knowledge_store/store')
    assert probe.store_client.wait_for_service(timeout_sec=TIMEOUT)
    future = probe.store_client.call_async(request)
    assert wait_for(future.done)
    return future.result()


@pytest.mark.parametrize('make, reason', [
    (lambda: _task(structure=Structure('laguerre', 40, 1.0, 4), theta=np.zeros(160), cost=0.0),
     'max_structure_size'),
    (lambda: _task(goal=[0.8, 1.9]), 'from its goal'),  # theta learned for another goal
    (lambda: _task(cost=0.5), 'disagrees with J_c'),
    (lambda: _task(cost=-1e9), 'non-negative'),
    (lambda: _task(theta=np.full(12, 1e300)), 'max_theta'),
    (lambda: _task(goal=[1e308, 1e308]), 'm away'),
    (lambda: _task(trials=10 ** 9), 'trials'),
])
def test_the_store_refuses_an_implausible_task_with_its_reason(ros, make, reason):
    response = _store(ros, make())
    assert not response.stored and reason in response.reason, response.reason
    response = _store(ros, _task())  # and keeps a plausible one
    assert response.stored, response.reason
