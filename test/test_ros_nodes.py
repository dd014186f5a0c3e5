"""The nodes in process: each node class on a private rclpy Context, spun in a thread.

A probe node on the same context publishes the inputs and records the outputs; results
are checked against closed forms (planar forward kinematics, the IDW formula by hand) and
the SQLite file read directly.
"""

import json
import sqlite3
import threading
import time

import numpy as np
import pytest
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from core_fixtures import THETA0, THETA0_ENDPOINT, paper_setup, planar_fk
from paramlearn_ros.basis import Structure
from paramlearn_ros.commands import parse_value
from paramlearn_ros.knowledge_store_node import KnowledgeStoreNode
from paramlearn_ros.learner_node import LearnerNode
from paramlearn_ros.ros_common import (StampSequence, class_entries, diagnostic_values,
                                       named_vector,
                                       point_message, read_named, stamp_id, task_point,
                                       theta_labels, trajectory_message)
from paramlearn_ros.simulation import reference_from_theta
from paramlearn_ros.simulator_node import SimulatorNode
from ros_fixtures import ByStamp, SimulatorStatus, domain_id, ros_environment

TIMEOUT = 10.0
RECORD_PERIOD = 0.002  # [s] trial_record sampling asked of the simulator


def wait_for(predicate, timeout=TIMEOUT):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


class Probe:
    """Inputs and recorded outputs of the nodes under test, on their context."""

    def __init__(self, context):
        self.node = rclpy.create_node('probe', context=context)
        node = self.node
        self.ids = StampSequence(node.get_clock())
        self.query_pub = node.create_publisher(PointStamped, 'knowledge_store/query', 10)
        self.learned_pub = node.create_publisher(JointState, 'learned', 10)
        self.feedforward_pub = node.create_publisher(JointTrajectory, 'feedforward', 10)
        self.goal_pub = node.create_publisher(PointStamped, 'goal', 10)
        self.estimates = ByStamp(node, JointState, 'knowledge_store/estimate')
        self.stored = ByStamp(node, DiagnosticArray, 'knowledge_store/stored')
        self.endpoints = ByStamp(node, PointStamped, 'endpoint')
        self.states = ByStamp(node, JointState, 'trial_state')
        self.records = ByStamp(node, JointTrajectory, 'trial_record')
        self.simulator = SimulatorStatus(node)
        self.statuses = []
        node.create_subscription(DiagnosticArray, 'learner/status',
                                 lambda m: self.statuses.append(diagnostic_values(m)), 50)

    def publish(self, publisher, message):
        """Stamp ``message`` with a fresh id, publish it and return the id."""
        message.header.stamp = self.ids.next()
        publisher.publish(message)
        return stamp_id(message.header.stamp)

    def trigger(self, service):
        client = self.node.create_client(Trigger, service)
        assert client.wait_for_service(timeout_sec=TIMEOUT)
        future = client.call_async(Trigger.Request())
        assert wait_for(future.done)
        self.node.destroy_client(client)
        return future.result()


@pytest.fixture(scope='module')
def ros(tmp_path_factory):
    """Context, executor thread, probe, and the nodes under test on one private context."""
    database = tmp_path_factory.mktemp('ros_nodes') / 'knowledge.db'
    with ros_environment(1):
        context = Context()
        rclpy.init(context=context, domain_id=domain_id(1))
        executor = MultiThreadedExecutor(num_threads=4, context=context)
        nodes = {
            'store': KnowledgeStoreNode(context=context, parameter_overrides=[
                Parameter('database', value=str(database)),
                Parameter('neighbours', value=0),
                # synthetic tasks (random theta, unit cost): the plausibility checks are
                # test_task_checks' and test_ros_trust's subject, loosened here
                Parameter('goal_radius', value=1e3), Parameter('cost_tolerance', value=1e9)]),
            'simulator': SimulatorNode(context=context, parameter_overrides=[
                Parameter('record_period', value=RECORD_PERIOD)]),
        }
        probe = Probe(context)
        for node in [*nodes.values(), probe.node]:
            executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        try:
            yield {'context': context, 'executor': executor, 'probe': probe,
                   'database': database, **nodes}
        finally:
            executor.shutdown()
            spinner.join(timeout=5.0)
            for node in [*nodes.values(), probe.node]:
                node.destroy_node()
            rclpy.try_shutdown(context=context)


def _learned_message(goal, theta, cost=1.0, trials=2):
    setup = paper_setup()
    labels = theta_labels(setup.robot.joint_names, setup.structure)
    class_names, class_values = class_entries(setup)
    names = labels + ['goal/x', 'goal/y', 'cost', 'trials', 'compute_s'] + class_names
    return named_vector(names, list(theta) + list(goal) + [cost, trials, 0.1] + class_values,
                        Time(), setup.knowledge_key)


def _stored(probe, request):
    assert wait_for(lambda: request in probe.stored.messages)
    message = probe.stored.messages[request]
    return message.status[0].message, diagnostic_values(message)


def _estimate(probe, goal):
    request = probe.publish(probe.query_pub, point_message(goal, '', Time()))
    assert wait_for(lambda: request in probe.estimates.messages)
    return probe.estimates.messages[request]


# ------------------------------------------------------------ knowledge store
def test_empty_store_answers_no_knowledge(ros):
    message = _estimate(ros['probe'], [1.7, 1.6])
    assert message.header.frame_id == 'none' and read_named(message) == {}


def test_learned_tasks_are_committed_and_estimated_by_inverse_distance(ros):
    probe = ros['probe']
    rng = np.random.default_rng(3)
    goals = np.array([[2.0, 1.5], [1.5, 1.2], [1.0, 1.5]])
    thetas = rng.normal(size=(3, paper_setup().structure.dim))
    for goal, theta in zip(goals, thetas):
        text, values = _stored(probe, probe.publish(probe.learned_pub,
                                                    _learned_message(goal, theta)))
        assert text == 'stored', values
    with sqlite3.connect(f'file:{ros["database"]}?mode=ro', uri=True) as connection:
        rows = connection.execute('SELECT goal, theta FROM tasks ORDER BY id').fetchall()
    np.testing.assert_allclose([json.loads(g) for g, _ in rows], goals)
    np.testing.assert_allclose([json.loads(t) for _, t in rows], thetas)
    new_goal = np.array([1.7, 1.6])
    values = read_named(_estimate(probe, new_goal))
    labels = theta_labels(paper_setup().robot.joint_names, paper_setup().structure)
    d = np.linalg.norm(goals - new_goal, axis=1)
    expected = sum(theta / di ** 2 for theta, di in zip(thetas, d)) / sum(1 / d ** 2)
    np.testing.assert_allclose([values[k] for k in labels], expected, rtol=1e-12)
    distances = sorted(v for k, v in values.items()
                       if k.startswith('neighbour/') and k.count('/') == 1)
    np.testing.assert_allclose(distances, np.sort(d), rtol=1e-12)


def test_malformed_learned_task_is_refused_and_not_stored(ros):
    probe = ros['probe']
    before = json.loads(probe.trigger('knowledge_store/summary').message)['tasks']
    message = _learned_message([1.2, 1.2], np.zeros(paper_setup().structure.dim))
    message.name = message.name[1:] + ['extra']  # the first theta entry is missing
    text, values = _stored(probe, probe.publish(probe.learned_pub, message))
    assert text == 'refused' and 'coefficients 0 .. k-1' in values['reason']
    nan_theta = np.full(paper_setup().structure.dim, np.nan)
    text, values = _stored(probe, probe.publish(probe.learned_pub,
                                                _learned_message([1.2, 1.2], nan_theta)))
    assert text == 'refused' and 'finite' in values['reason']
    other_start = _learned_message([1.2, 1.2], np.zeros(paper_setup().structure.dim))
    other_start.position[other_start.name.index('q0/joint2')] += 0.1  # another task class
    text, values = _stored(probe, probe.publish(probe.learned_pub, other_start))
    assert text == 'refused' and 'another initial state' in values['reason']
    for name, value in (('trials', np.inf), ('trials', 2.5), ('trials', 1e300)):
        bad = _learned_message([1.2, 1.2], np.zeros(paper_setup().structure.dim))
        bad.position[bad.name.index(name)] = value
        text, values = _stored(probe, probe.publish(probe.learned_pub, bad))
        assert text == 'refused', (name, value)
    foreign = _learned_message([1.2, 1.2], np.zeros(paper_setup().structure.dim))
    foreign.header.frame_id = 'planar4|tip|x,z'  # the same arm, another task
    text, values = _stored(probe, probe.publish(probe.learned_pub, foreign))
    assert text == 'refused' and 'this store serves' in values['reason']
    summary = json.loads(probe.trigger('knowledge_store/summary').message)
    assert summary['tasks'] == before and summary['index_bytes'] > 0
    assert summary['groups'][0]['robot'] == paper_setup().knowledge_key


# ---------------------------------------------------------------- simulator
def _feedforward(theta=THETA0, goal=(2.0, 1.5)):
    setup = paper_setup()
    reference = reference_from_theta(setup.problem(goal), theta, 0.01)
    message = trajectory_message(setup.robot.joint_names, reference.t, reference.q,
                                 reference.qd, reference.qdd, Time())
    return reference, message


def _rejection(probe, message):
    """Publish a feedforward the simulator must reject; its reason. No endpoint follows."""
    trial = probe.publish(probe.feedforward_pub, message)
    assert wait_for(lambda: probe.simulator.get(trial) is not None)
    text, values = probe.simulator.get(trial)
    assert text == 'rejected', values
    assert trial not in probe.endpoints.messages
    return values['reason']


def _assert_serves_a_valid_trial(probe):
    trial = probe.publish(probe.feedforward_pub, _feedforward()[1])
    # the status follows the endpoint on another topic: wait for both
    assert wait_for(lambda: trial in probe.endpoints.messages
                    and probe.simulator.get(trial) is not None)
    assert probe.simulator.get(trial)[0] == 'executed'


def test_simulator_executes_a_trial_and_reports_what_it_measured(ros):
    probe = ros['probe']
    reference, message = _feedforward()
    trial = probe.publish(probe.feedforward_pub, message)
    assert wait_for(lambda: all(trial in m.messages for m in (
        probe.endpoints, probe.states, probe.records, probe.simulator)))
    text, values = probe.simulator.get(trial)
    assert text == 'executed' and float(values['real_time_factor']) > 1.0
    endpoint = task_point(probe.endpoints.messages[trial], ('x', 'y'))
    np.testing.assert_allclose(endpoint, THETA0_ENDPOINT, atol=5e-3)  # the paper's p_T
    np.testing.assert_allclose(endpoint, planar_fk(reference.q[-1]), atol=1e-5)
    state = probe.states.messages[trial]
    np.testing.assert_allclose(state.position, reference.q[-1], atol=1e-5)
    np.testing.assert_allclose(state.velocity, reference.qd[-1], atol=1e-4)
    record = probe.records.messages[trial]
    t = np.array([p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec
                  for p in record.points])
    np.testing.assert_allclose(np.diff(t), RECORD_PERIOD, atol=1e-9)
    assert t[-1] == pytest.approx(1.0)
    q = np.array([p.positions for p in record.points])
    np.testing.assert_allclose(q, np.array(reference.sample(t)[0]), atol=1e-5)


def test_simulator_rejects_a_trial_not_starting_at_zero_and_keeps_serving(ros):
    probe = ros['probe']
    _, message = _feedforward()
    for point in message.points:
        point.time_from_start.nanosec += 5_000_000
    assert 'time_from_start 0' in _rejection(probe, message)
    _assert_serves_a_valid_trial(probe)


def test_simulator_rejects_a_feedforward_longer_than_max_duration(ros):
    probe = ros['probe']
    _, message = _feedforward()
    message.points[-1].time_from_start.sec = 100_000  # 1e8 steps: never simulated
    assert 'max_duration' in _rejection(probe, message)


def test_simulator_rejects_a_diverging_motion_and_keeps_serving(ros):
    probe, simulator = ros['probe'], ros['simulator']
    _, message = _feedforward()
    for point in message.points[len(message.points) // 2:]:
        point.velocities = [1e150] * len(point.velocities)  # finite, but explodes
    simulator.check_limits = False  # no torque saturation to tame it
    try:
        assert 'diverged' in _rejection(probe, message)
    finally:
        simulator.check_limits = True
    _assert_serves_a_valid_trial(probe)


# ------------------------------------------------------------------ learner
def test_learner_learns_a_goal_with_the_store_and_simulator_in_process(ros):
    probe = ros['probe']
    learner = LearnerNode(context=ros['context'], parameter_overrides=[
        Parameter('random_starts', value=8)])
    ros['executor'].add_node(learner)
    try:
        assert wait_for(lambda: probe.goal_pub.get_subscription_count() > 0)
        goal = [1.6, 1.4]
        goal_id = probe.publish(probe.goal_pub, point_message(goal, '', Time()))

        def final():
            return next((s for s in list(probe.statuses) if s['goal_id'] == goal_id
                         and s['state'] in ('converged', 'failed', 'rejected')), None)
        assert wait_for(lambda: final() is not None, 60.0)
        status = {k: parse_value(v) for k, v in final().items()}
        assert status['state'] == 'converged', status
        assert len(status['knowledge']) == 3  # the three tasks stored above
        assert status['endpoint_error'] < 1e-4 and status['stored'] == 'True'
        trials = [s for s in probe.statuses if s['goal_id'] == goal_id
                  and s['state'] in ('learning', 'optimizing')]
        assert len(trials) == status['trials']
    finally:
        ros['executor'].remove_node(learner)
        learner.destroy_node()


def test_a_task_learned_on_another_structure_is_stored_on_it_and_transferred(ros):
    """A learned task names its basis (``<joint>/<family>/<k>``): one learned on monomial
    size 2 is kept on that structure and answered on the store's size 3 by P_AB (§3.2):
    the same u(t), so the t^2 coefficients are 0."""
    probe = ros['probe']
    setup = paper_setup()
    smaller = Structure('monomial', 2, setup.structure.T, setup.robot.nq)
    theta = np.arange(1.0, smaller.dim + 1)
    goal = [0.5, 2.5]
    class_names, class_values = class_entries(setup)
    names = (theta_labels(setup.robot.joint_names, smaller) + ['goal/x', 'goal/y', 'cost',
                                                               'trials', 'compute_s']
             + class_names)
    message = named_vector(names, list(theta) + goal + [1.0, 1, 0.1] + class_values, Time(),
                           setup.knowledge_key)
    text, values = _stored(probe, probe.publish(probe.learned_pub, message))
    assert text == 'stored', values
    with sqlite3.connect(f'file:{ros["database"]}?mode=ro', uri=True) as connection:
        structure, = connection.execute('SELECT structure FROM tasks ORDER BY id DESC LIMIT 1'
                                        ).fetchone()
    assert json.loads(structure)['size'] == 2
    estimate = read_named(_estimate(probe, goal))
    padded = np.column_stack([theta.reshape(setup.robot.nq, 2), np.zeros(setup.robot.nq)])
    labels = theta_labels(setup.robot.joint_names, setup.structure)
    np.testing.assert_allclose([estimate[k] for k in labels], padded.ravel(), atol=1e-9)


def test_learner_shutdown_ends_the_goal_in_hand_promptly(ros):
    """A learner waiting for a simulator that never comes stops at once when destroyed, and
    the goal in hand ends 'failed' rather than with a dead thread."""
    probe, executor = ros['probe'], ros['executor']
    learner = LearnerNode(context=ros['context'], namespace='lonely', parameter_overrides=[
        Parameter('trial_timeout', value=60.0), Parameter('query_timeout', value=0.2),
        Parameter('cold_start', value='initial_theta'), Parameter('random_starts', value=2),
        Parameter('initial_theta', value=[float(v) for v in THETA0])])
    statuses = []
    probe.node.create_subscription(DiagnosticArray, '/lonely/learner/status',
                                   lambda m: statuses.append(diagnostic_values(m)), 10)
    goal_pub = probe.node.create_publisher(PointStamped, '/lonely/goal', 10)
    executor.add_node(learner)
    assert wait_for(lambda: goal_pub.get_subscription_count() > 0)
    goal_pub.publish(point_message([2.0, 1.5], '', Time()))
    assert wait_for(lambda: learner.replies._waiting)  # planned; waiting for a simulator
    started = time.monotonic()
    executor.remove_node(learner)
    learner.destroy_node()
    assert time.monotonic() - started < 5.0
    assert not learner._worker.is_alive()
    assert wait_for(lambda: any(s.get('state') == 'failed' for s in statuses))
