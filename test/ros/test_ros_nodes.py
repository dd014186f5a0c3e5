"""The nodes in process: each node class on a private rclpy Context, spun in a thread.

A probe node on the same context publishes the inputs and records the outputs; results
are checked against closed forms (planar forward kinematics, the IDW formula by hand) and
the SQLite file read directly.
"""

import contextlib
import json
import sqlite3
import time

import numpy as np
import pytest
import rclpy
from action_msgs.msg import GoalStatus
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from paramlearn_interfaces.action import LearnGoal
from paramlearn_interfaces.srv import QueryKnowledge, StoreTask
from rclpy.action import ActionClient
from rclpy.parameter import Parameter
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from core_fixtures import THETA0, THETA0_ENDPOINT, paper_setup, planar_fk
from paramlearn_ros.core.structure.basis import Structure
from paramlearn_ros.nodes import cdr
from paramlearn_ros.nodes.knowledge_store_node import KnowledgeStoreNode
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_common import (TRIAL_REPLY_QOS, StampSequence, diagnostic_values,
                                             point_message, reference_from_bytes, stamp_id,
                                             task_point, theta_labels, trajectory_message)
from paramlearn_ros.nodes.ros_messages import (FINAL_STATES, GOAL_QOS, SERVICE_QOS, STATUS_QOS,
                                               parse_value)
from paramlearn_ros.core.sim.simulation import reference_from_theta
from paramlearn_ros.nodes.simulator_node import SimulatorNode
from ros_fixtures import ByStamp, SimulatorStatus, private_context, spinning, wait_for

pytestmark = pytest.mark.ros

TIMEOUT = 10.0
RECORD_PERIOD = 0.002  # [s] trial_record sampling asked of the simulator


class Probe:
    """Inputs and recorded outputs of the nodes under test, on their context."""

    def __init__(self, context):
        self.node = rclpy.create_node('probe', context=context)
        node = self.node
        self.ids = StampSequence(node.get_clock())
        self.query_client = node.create_client(QueryKnowledge, 'knowledge_store/query',
                                               qos_profile=SERVICE_QOS)
        self.store_client = node.create_client(StoreTask, 'knowledge_store/store')
        self.feedforward_pub = node.create_publisher(JointTrajectory, 'feedforward', 10)
        self.goal_pub = node.create_publisher(PointStamped, 'goal', GOAL_QOS)
        self.endpoints = ByStamp(node, PointStamped, 'endpoint')
        self.states = ByStamp(node, JointState, 'trial_state')
        self.records = ByStamp(node, JointTrajectory, 'trial_record')
        self.simulator = SimulatorStatus(node)
        self.statuses = []
        node.create_subscription(DiagnosticArray, 'learner/status',
                                 lambda m: self.statuses.append(diagnostic_values(m)),
                                 STATUS_QOS)

    def publish(self, publisher, message):
        """Stamp ``message`` with a fresh id, publish it and return the id."""
        message.header.stamp = self.ids.next()
        publisher.publish(message)
        return stamp_id(message.header.stamp)

    def trigger(self, service):
        client = self.node.create_client(Trigger, service)
        try:
            return self.call(client, Trigger.Request())
        finally:
            self.node.destroy_client(client)

    def call(self, client, request):
        assert client.wait_for_service(timeout_sec=TIMEOUT)
        future = client.call_async(request)
        assert wait_for(future.done)
        return future.result()

    def final(self, goal_id):
        """The final status of ``goal_id`` (values parsed), None before it came."""
        return next(({k: parse_value(v) for k, v in s.items()} for s in list(self.statuses)
                     if s['goal_id'] == goal_id and s['state'] in FINAL_STATES), None)


@pytest.fixture(scope='module')
def ros(tmp_path_factory):
    """Context, executor thread, probe, and the nodes under test on one private context."""
    database = tmp_path_factory.mktemp('ros_nodes') / 'knowledge.db'
    with private_context(1) as context:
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
        with spinning(context, {**nodes, 'probe': probe.node}) as executor:
            yield {'context': context, 'executor': executor, 'probe': probe,
                   'database': database, **nodes}


def _task(goal, theta, cost=1.0, trials=2, structure=None):
    """A StoreTask request of the paper's task class."""
    setup = paper_setup()
    return StoreTask.Request(
        knowledge_key=setup.knowledge_key,
        theta_names=theta_labels(setup.robot.joint_names, structure or setup.structure),
        theta=[float(v) for v in theta], goal=[float(v) for v in goal],
        q0=list(setup.q0), qd0=list(setup.qd0), final_time=setup.structure.T, cost=cost,
        trials=trials, compute_s=0.1)


def _stored(probe, request):
    return probe.call(probe.store_client, request)


def _estimate(probe, goal, frame_id=''):
    request = QueryKnowledge.Request(goal=point_message(goal, frame_id, probe.ids.next()))
    return probe.call(probe.query_client, request)


def _count(probe):
    return json.loads(probe.trigger('knowledge_store/summary').message)['tasks']


# ------------------------------------------------------------ knowledge store
def test_empty_store_answers_no_knowledge(ros):
    answer = _estimate(ros['probe'], [1.7, 1.6])
    assert answer.success and not answer.known
    assert list(answer.theta) == [] and list(answer.neighbour_ids) == []


def test_learned_tasks_are_committed_and_estimated_by_inverse_distance(ros):
    probe = ros['probe']
    rng = np.random.default_rng(3)
    goals = np.array([[2.0, 1.5], [1.5, 1.2], [1.0, 1.5]])
    thetas = rng.normal(size=(3, paper_setup().structure.dim))
    ids = []
    for goal, theta in zip(goals, thetas):
        answer = _stored(probe, _task(goal, theta))
        assert answer.stored and answer.reason == '', answer.reason
        ids.append(answer.task_id)
    with sqlite3.connect(f'file:{ros["database"]}?mode=ro', uri=True) as connection:
        rows = connection.execute('SELECT id, goal, theta FROM tasks ORDER BY id').fetchall()
    assert [r[0] for r in rows] == ids
    np.testing.assert_allclose([json.loads(g) for _, g, _ in rows], goals)
    np.testing.assert_allclose([json.loads(t) for _, _, t in rows], thetas)
    new_goal = np.array([1.7, 1.6])
    answer = _estimate(probe, new_goal)
    setup = paper_setup()
    assert answer.known and list(answer.theta_names) == theta_labels(setup.robot.joint_names,
                                                                     setup.structure)
    assert (answer.family, answer.size, answer.weighting) == ('monomial', 3, 'idw')
    d = np.linalg.norm(goals - new_goal, axis=1)
    expected = sum(theta / di ** 2 for theta, di in zip(thetas, d)) / sum(1 / d ** 2)
    np.testing.assert_allclose(answer.theta, expected, rtol=1e-12)
    order = np.argsort(d)
    assert list(answer.neighbour_ids) == [ids[k] for k in order]
    np.testing.assert_allclose(answer.neighbour_distances, d[order], rtol=1e-12)
    np.testing.assert_allclose(np.reshape(answer.neighbour_thetas, (3, -1)), thetas[order])
    assert answer.residual == 0.0


def test_a_revisited_goal_replaces_its_task_under_its_id(ros):
    """Storing a learned goal again: stored, under the id it had, the count unchanged and
    the newer theta the only knowledge of that goal (then the original one back)."""
    probe = ros['probe']
    before, goal = _count(probe), [2.0, 1.5]
    first = _estimate(probe, goal)
    (task_id,), original = first.neighbour_ids, np.array(first.theta)
    for theta in (original + 0.5, original):
        answer = _stored(probe, _task(goal, theta))
        assert answer.stored and answer.task_id == task_id, answer.reason
        assert _count(probe) == before
        found = _estimate(probe, goal)
        assert list(found.neighbour_ids) == [task_id]
        np.testing.assert_array_equal(found.theta, theta)
        with sqlite3.connect(f'file:{ros["database"]}?mode=ro', uri=True) as connection:
            rows = connection.execute('SELECT id, theta FROM tasks WHERE goal = ?',
                                      (json.dumps(goal),)).fetchall()
        assert [(i, json.loads(t)) for i, t in rows] == [(task_id, theta.tolist())]


def test_malformed_learned_task_is_refused_and_not_stored(ros):
    probe = ros['probe']
    before = _count(probe)
    zeros = np.zeros(paper_setup().structure.dim)
    missing = _task([1.2, 1.2], zeros)
    missing.theta_names = missing.theta_names[1:] + ['extra']  # the first entry is missing
    refusals = {'coefficients 0 .. k-1': missing,
                'finite': _task([1.2, 1.2], np.full(len(zeros), np.nan))}
    other_start = _task([1.2, 1.2], zeros)
    other_start.q0[1] += 0.1  # another task class
    refusals['another initial state'] = other_start
    foreign = _task([1.2, 1.2], zeros)
    foreign.knowledge_key = 'planar4|tip|x,z'  # the same arm, another task
    refusals['this store serves'] = foreign
    short = _task([1.2, 1.2], zeros)
    short.theta = short.theta[:-1]
    refusals['theta names for'] = short
    refusals['cost must be finite'] = _task([1.2, 1.2], zeros, cost=float('nan'))
    late = _task([1.2, 1.2], zeros)
    late.deadline = Time(sec=int(time.time()) - 1)
    refusals['after its deadline'] = late
    for reason, request in refusals.items():
        answer = _stored(probe, request)
        assert not answer.stored and reason in answer.reason, (reason, answer.reason)
    summary = json.loads(probe.trigger('knowledge_store/summary').message)
    assert summary['tasks'] == before and summary['index_bytes'] > 0
    assert summary['groups'][0]['robot'] == paper_setup().knowledge_key


@pytest.mark.parametrize('goal, frame, reason', [
    ([float('nan'), 1.0], '', 'not finite'), ([1.0, 1.0, 0.5], '', 'off the task axes'),
    ([1.0, 1.0], 'elsewhere', 'not the base frame')])
def test_malformed_query_is_refused_with_a_reason(ros, goal, frame, reason):
    answer = _estimate(ros['probe'], goal, frame)
    assert not answer.success and not answer.known and reason in answer.reason


@pytest.mark.slow
def test_a_burst_of_malformed_queries_gets_a_refusal_each(ros):
    """300 NaN queries at once: every call is answered, each refused with the reason."""
    probe = ros['probe']
    assert probe.query_client.wait_for_service(timeout_sec=TIMEOUT)
    futures = [probe.query_client.call_async(QueryKnowledge.Request(
        goal=point_message([float('nan'), 1.0], '', probe.ids.next()))) for _ in range(300)]
    assert wait_for(lambda: all(f.done() for f in futures), 30.0)
    answers = [f.result() for f in futures]
    assert all(not a.success and a.reason == 'goal is not finite' for a in answers)
    assert _estimate(probe, [1.7, 1.6]).success  # and it goes on serving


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


def test_a_watcher_subscribed_after_a_trial_still_receives_its_replies(ros):
    """The bench-goals race: a subscription matched after the simulator published a trial's
    replies gets them (TRIAL_REPLY_QOS keeps the last ones for late subscribers)."""
    probe = ros['probe']
    trial = probe.publish(probe.feedforward_pub, _feedforward()[1])
    assert wait_for(lambda: trial in probe.endpoints.messages
                    and probe.simulator.get(trial) is not None)
    late = [ByStamp(probe.node, message_type, topic, TRIAL_REPLY_QOS) for message_type, topic in
            ((PointStamped, 'endpoint'), (JointState, 'trial_state'),
             (JointTrajectory, 'trial_record'), (DiagnosticArray, 'simulator/status'))]
    assert wait_for(lambda: all(trial in watcher.messages for watcher in late))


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
    with _learner(ros, random_starts=8):
        goal = [1.6, 1.4]
        goal_id = probe.publish(probe.goal_pub, point_message(goal, '', Time()))

        assert wait_for(lambda: probe.final(goal_id) is not None, 60.0)
        status = probe.final(goal_id)
        assert status['state'] == 'converged', status
        assert len(status['knowledge']) == 3  # the three tasks stored above
        assert status['endpoint_error'] < 1e-4 and status['stored'] == 'True'
        trials = [s for s in probe.statuses if s['goal_id'] == goal_id
                  and s['state'] in ('learning', 'optimizing')]
        assert len(trials) == status['trials']


@pytest.mark.slow
def test_the_learners_robot_memory_is_kept_across_a_restart(ros, tmp_path):
    """With robot_memory_file, what 'ours' learned is saved after the goal and loaded by the
    next learner; a learner with other gains refuses that file at start-up."""
    probe = ros['probe']
    path = tmp_path / 'robot_memory.npz'
    parameters = {'random_starts': 8, 'robot_memory_file': str(path)}
    with _learner(ros, **parameters) as learner:
        goal = [1.7, 1.3]
        goal_id = probe.publish(probe.goal_pub, point_message(goal, '', Time()))
        assert wait_for(lambda: probe.final(goal_id) is not None, 60.0)
        assert probe.final(goal_id)['state'] == 'converged'
        assert wait_for(path.exists)
        samples = learner.memory.identification.samples
    with _learner(ros, **parameters) as restarted:
        assert restarted.memory.identification.samples == samples > 0
        np.testing.assert_allclose(restarted.memory.learned[-1].problem.goal, goal)
    with pytest.raises(ValueError, match='another robot or controller'):
        LearnerNode(context=ros['context'], parameter_overrides=[
            Parameter(name, value=value) for name, value in {**parameters, 'kp': 50.0}.items()])


def test_a_task_learned_on_another_structure_is_stored_on_it_and_transferred(ros):
    """A learned task names its basis (``<joint>/<family>/<k>``): one learned on monomial
    size 2 is kept on that structure and answered on the store's size 3 by P_AB (§3.2):
    the same u(t), so the t^2 coefficients are 0."""
    probe = ros['probe']
    setup = paper_setup()
    smaller = Structure('monomial', 2, setup.structure.T, setup.robot.nq)
    theta = np.arange(1.0, smaller.dim + 1)
    goal = [0.5, 2.5]
    answer = _stored(probe, _task(goal, theta, structure=smaller))
    assert answer.stored, answer.reason
    with sqlite3.connect(f'file:{ros["database"]}?mode=ro', uri=True) as connection:
        structure, = connection.execute('SELECT structure FROM tasks ORDER BY id DESC LIMIT 1'
                                        ).fetchone()
    assert json.loads(structure)['size'] == 2
    estimate = _estimate(probe, goal)
    padded = np.column_stack([theta.reshape(setup.robot.nq, 2), np.zeros(setup.robot.nq)])
    np.testing.assert_allclose(estimate.theta, padded.ravel(), atol=1e-9)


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
    goal_pub.publish(point_message([2.0, 1.5], '', probe.ids.next()))
    assert wait_for(lambda: learner.channel.replies._waiting)  # planned; waiting for a simulator
    started = time.monotonic()
    executor.remove_node(learner)
    learner.destroy_node()
    assert time.monotonic() - started < 5.0
    assert not learner._worker.is_alive()
    assert wait_for(lambda: any(s.get('state') == 'failed' for s in statuses))


# ------------------------------------------------ goals: the action and the queue
@contextlib.contextmanager
def _learner(ros, **parameters):
    """A learner on the in-process store and simulator, with ``parameters``."""
    learner = LearnerNode(context=ros['context'], parameter_overrides=[
        Parameter(name, value=value) for name, value in parameters.items()])
    ros['executor'].add_node(learner)
    try:
        assert wait_for(lambda: ros['probe'].goal_pub.get_subscription_count() > 0)
        yield learner
    finally:
        ros['executor'].remove_node(learner)
        learner.destroy_node()


def _send_action_goal(client, goal, feedback=None):
    """The goal handle of ``goal`` sent on learn_goal (``feedback`` collects feedback)."""
    assert client.wait_for_server(timeout_sec=TIMEOUT)
    request = LearnGoal.Goal(goal=point_message(goal, '', Time()))
    future = client.send_goal_async(
        request, feedback_callback=None if feedback is None else
        (lambda message: feedback.append(message.feedback)))
    assert wait_for(future.done)
    return future.result()


def _action_result(handle, timeout=60.0):
    future = handle.get_result_async()
    assert wait_for(future.done, timeout)
    return future.result()


def test_action_goal_gets_feedback_every_trial_and_its_result(ros):
    """Feedback is read off the action's feedback topic: rclpy's ActionClient drops
    feedback that arrives after the result (LearnerClient reads learner/status too)."""
    probe = ros['probe']
    client = ActionClient(probe.node, LearnGoal, 'learn_goal')
    messages = []
    probe.node.create_subscription(LearnGoal.Impl.FeedbackMessage,
                                   'learn_goal/_action/feedback', messages.append, STATUS_QOS)
    try:
        with _learner(ros, random_starts=8):
            handle = _send_action_goal(client, [1.4, 1.6])
            assert handle.accepted
            answer = _action_result(handle)
            assert wait_for(lambda: len(messages) >= answer.result.trials)
    finally:
        client.destroy()
    feedback = [m.feedback for m in messages if m.goal_id.uuid.tobytes() ==
                bytes(handle.goal_id.uuid)]
    result = answer.result
    assert answer.status == GoalStatus.STATUS_SUCCEEDED
    assert result.state == 'converged' and result.endpoint_error < 1e-4 and result.stored
    assert result.goal_id == bytes(handle.goal_id.uuid).hex()
    assert [f.trial for f in feedback] == list(range(1, result.trials + 1))
    assert feedback[-1].endpoint_error == pytest.approx(result.endpoint_error)
    setup = paper_setup()
    assert list(result.theta_names) == theta_labels(setup.robot.joint_names, setup.structure)
    problem = setup.problem([1.4, 1.6])
    assert result.cost == pytest.approx(setup.criterion(problem).value(np.array(result.theta)))
    assert len(result.knowledge) > 0  # the tasks stored by the tests above
    final = probe.final(result.goal_id)
    assert final['state'] == 'converged' and final['trials'] == result.trials


def _settled(values, quiet=0.5, timeout=10.0):
    """len(values) once it has not grown for ``quiet`` [s]."""
    deadline, count, since = time.monotonic() + timeout, len(values), time.monotonic()
    while time.monotonic() < deadline:
        time.sleep(0.01)
        if len(values) != count:
            count, since = len(values), time.monotonic()
        elif time.monotonic() - since >= quiet:
            return count
    raise AssertionError(f'still growing after {timeout:g} s')


def test_cancel_ends_the_goal_after_the_trial_in_flight(ros):
    """The paper's method from theta0 needs 19 trials for [2.0, 1.5]. With the simulator
    paused after the first feedback, the learner waits on its trial in flight (the last
    feedforward it sent); a cancel then ends the goal 'canceled' once that trial is done,
    and no trial after it."""
    probe = ros['probe']
    client = ActionClient(probe.node, LearnGoal, 'learn_goal')
    feedback, sent = [], []
    watcher = probe.node.create_subscription(
        JointTrajectory, 'feedforward', lambda m: sent.append(stamp_id(m.header.stamp)), 10)
    try:
        with _learner(ros, method='paper', cold_start='initial_theta',
                      initial_theta=[float(v) for v in THETA0], query_timeout=0.2):
            store, simulator = ros['store'], ros['simulator']
            ros['executor'].remove_node(store)  # no knowledge: the paper's cold start
            try:
                handle = _send_action_goal(client, [2.0, 1.5], feedback)
                assert handle.accepted and wait_for(lambda: feedback)
                ros['executor'].remove_node(simulator)  # the trial in flight waits
                try:
                    cancel = handle.cancel_goal_async()
                    assert wait_for(cancel.done) and cancel.result().goals_canceling
                    before = _settled(sent)  # trials sent: the last one is in flight
                finally:
                    ros['executor'].add_node(simulator)
                answer = _action_result(handle)
            finally:
                ros['executor'].add_node(store)
    finally:
        client.destroy()
        probe.node.destroy_subscription(watcher)
    assert answer.status == GoalStatus.STATUS_CANCELED
    assert answer.result.state == 'canceled' and 'canceled' in answer.result.reason
    assert 1 <= before == answer.result.trials == len(set(sent)) < 19
    assert probe.final(answer.result.goal_id)['state'] == 'canceled'


@pytest.mark.slow
def test_rejected_goals_get_a_reason(ros):
    """Off-axis coordinates (action and topic), a zero stamp and a duplicate id."""
    probe = ros['probe']
    client = ActionClient(probe.node, LearnGoal, 'learn_goal')
    try:
        with _learner(ros):
            handle = _send_action_goal(client, [1.4, 1.6, 0.5])
            answer = _action_result(handle)
            stamp = probe.ids.next()
            probe.goal_pub.publish(point_message([1.4, 1.6, 0.5], '', probe.ids.next()))
            probe.goal_pub.publish(point_message([2.0, 1.5], '', Time()))
            probe.goal_pub.publish(point_message([2.0, 1.5], '', stamp))
            probe.goal_pub.publish(point_message([1.0, 1.5], '', stamp))
            assert wait_for(lambda: sum(s['state'] in FINAL_STATES and s['goal_id']
                                        in (stamp_id(stamp), '0.000000000')
                                        for s in list(probe.statuses)) == 3, 30.0)
    finally:
        client.destroy()
    assert answer.result.state == 'rejected' and 'off the task axes' in answer.result.reason
    finals = [s for s in probe.statuses if s['state'] in FINAL_STATES]
    reasons = {s['reason'] for s in finals if s['state'] == 'rejected'}
    assert any("{'z': 0.5} are off the task axes" in r for r in reasons)
    assert any('non-zero header.stamp' in r for r in reasons)
    first, duplicate = sorted((s for s in finals if s['goal_id'] == stamp_id(stamp)),
                              key=lambda s: s['state'])
    assert first['state'] == 'converged' and json.loads(first['goal']) == [2.0, 1.5]
    assert duplicate['state'] == 'rejected' and json.loads(duplicate['goal']) == [1.0, 1.5]
    assert duplicate['reason'] == f'duplicate goal id {stamp_id(stamp)}'


@pytest.mark.slow
def test_a_burst_beyond_the_queue_gets_one_final_status_per_goal(ros):
    """200 goals at once on the topic, a queue of 2: each gets exactly one final status,
    the surplus 'rejected' because the queue is full, the rest learned (stored goals)."""
    probe = ros['probe']
    with _learner(ros, queue_size=2):
        ids = [probe.publish(probe.goal_pub, point_message([2.0, 1.5], '', Time()))
               for _ in range(200)]
        assert wait_for(lambda: all(probe.final(i) is not None for i in ids), 60.0)
    finals = [s for s in list(probe.statuses) if s['goal_id'] in set(ids)
              and s['state'] in FINAL_STATES]
    assert sorted(s['goal_id'] for s in finals) == sorted(ids)
    states = [s['state'] for s in finals]
    assert states.count('converged') >= 2 and states.count('rejected') > 100
    assert all('goal queue is full (2 waiting)' == s['reason'] for s in finals
               if s['state'] == 'rejected')


# ------------------------------------------------------------ serialized trials (cdr)
def _reference_trajectory(names, t, fields, frame, stamp):
    """A JointTrajectory built point by point with rclpy's own types (the reference)."""
    message = JointTrajectory(joint_names=list(names))
    message.header.stamp, message.header.frame_id = stamp, frame
    for k, seconds in enumerate(t):
        point = JointTrajectoryPoint(**{f: [float(v) for v in values[k]]
                                        for f, values in zip(cdr.FIELDS, fields)
                                        if values is not None})
        nanoseconds = int(round(seconds * 1e9))
        point.time_from_start.sec, point.time_from_start.nanosec = divmod(nanoseconds, 10**9)
        message.points.append(point)
    return message


@pytest.mark.parametrize('names, frame, count, effort', [
    (['joint1', 'joint2', 'joint3', 'joint4'], 'base_link', 101, True),
    (['j1'], '', 1, False), (['a', 'bb', 'ccc'], 'abc', 2, True), (['a', 'bb'], 'w', 3, False)])
def test_serialized_trajectories_match_rclpy_both_ways(names, frame, count, effort):
    """encode_trajectory writes what rclpy reads as the same message; decode_trajectory reads
    what rclpy writes (uninitialized padding included)."""
    rng = np.random.default_rng(count)
    t = np.sort(rng.uniform(0.0, 2.0, count))
    fields = [rng.standard_normal((count, len(names))) for _ in cdr.FIELDS]
    if not effort:
        fields[3] = None
    stamp = Time(sec=1_700_000_000, nanosec=123_456_789)
    reference = _reference_trajectory(names, t, fields, frame, stamp)
    data = cdr.encode_trajectory(stamp.sec, stamp.nanosec, frame, names, t, fields)
    assert deserialize_message(data, JointTrajectory) == reference
    decoded = cdr.decode_trajectory(serialize_message(reference))
    assert (decoded.sec, decoded.nanosec, decoded.frame_id) == (stamp.sec, stamp.nanosec, frame)
    assert decoded.joint_names == names
    assert np.array_equal(decoded.t, [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec
                                      for p in reference.points])
    for field, values in zip(cdr.FIELDS, fields):
        expected = np.zeros((count, 0)) if values is None else values
        assert np.array_equal(getattr(decoded, field), expected)


def test_serialized_trajectories_of_many_layouts_in_turn_match_rclpy():
    """The indices of a layout are kept (cdr.KEPT_LAYOUTS): trajectories of more layouts
    than are kept, written and read in turn and again, still match rclpy's; the indices
    kept are read-only."""
    rng = np.random.default_rng(7)
    stamp = Time(sec=2, nanosec=3)
    layouts = [(['j1', 'j2', 'j3'][:1 + k % 3], 'f' * (k % 5), 1 + k) for k in
               range(cdr.KEPT_LAYOUTS + 4)]
    for names, frame, count in layouts + layouts[::-1]:
        t = np.sort(rng.uniform(0.0, 2.0, count))
        fields = [rng.standard_normal((count, len(names))) for _ in cdr.FIELDS[:3]] + [None]
        reference = _reference_trajectory(names, t, fields, frame, stamp)
        data = cdr.encode_trajectory(stamp.sec, stamp.nanosec, frame, names, t, fields)
        assert deserialize_message(data, JointTrajectory) == reference
        decoded = cdr.decode_trajectory(serialize_message(reference))
        assert np.array_equal(decoded.positions, fields[0])
        assert np.array_equal(decoded.accelerations, fields[2])
    with pytest.raises(ValueError, match='read-only'):
        cdr._indices((2, 2, 2, 0), 40, 3).time[0] = 0


def test_serialized_joint_state_and_point_match_rclpy():
    names, q, qd, tau = ['a', 'bb', 'ccc'], [1.0, -2.0, 3.5], [0.1, 0.2, 0.3], [4.0, 5.0, 6.0]
    state = JointState(name=names, position=q, velocity=qd, effort=tau)
    state.header.stamp = Time(sec=3, nanosec=4)
    assert deserialize_message(cdr.encode_joint_state(3, 4, names, q, qd, tau),
                               JointState) == state
    point = point_message([1.5, -0.25], 'base_link', Time(sec=5, nanosec=6))
    assert deserialize_message(cdr.encode_point(5, 6, 'base_link', [1.5, -0.25, 0.0]),
                               PointStamped) == point
    assert cdr.header_stamp(serialize_message(point)) == (5, 6)


def test_malformed_serialized_trajectories_are_refused():
    names, t = ['j1', 'j2'], np.array([0.0, 0.5, 1.0])
    values = np.ones((3, 2))
    uneven = _reference_trajectory(names, t, [values] * 3 + [None], '', Time())
    uneven.points[1].effort = [1.0, 2.0]
    good = cdr.encode_trajectory(0, 0, '', names, t, [values] * 3 + [None])
    cases = {'differ': serialize_message(uneven), 'truncated': good[:-9],
             'too short': cdr.encode_trajectory(0, 0, '', names, [], [None] * 4)[:-4]
             + b'\xff\xff\xff\x7f',  # 2**31 - 1 points announced
             'little-endian': b'\x00\x00' + good[2:]}
    for reason, data in cases.items():
        with pytest.raises(ValueError, match=reason):
            cdr.decode_trajectory(data)
    three = ['j1', 'j2', 'j3']
    with pytest.raises(ValueError, match='2 positions, expected 3'):
        reference_from_bytes(cdr.encode_trajectory(0, 0, '', three, t, [values] * 3 + [None]),
                             three)
