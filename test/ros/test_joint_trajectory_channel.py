"""The learner's joint-trajectory channel against jtc_arm (a Jazzy JTC's semantics): trials,
resets, every JTC outcome as a reason, limits refused before sending, cancel, a silent server,
and the learner node learning through it. In-process, one private context, the arm faster
than real time with the host node on its /clock."""

import threading

import numpy as np
import pytest
import rclpy
from control_msgs.action import FollowJointTrajectory
from geometry_msgs.msg import PointStamped
from rclpy.action import ActionClient
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter

from paramlearn_ros.core.config import node_parameters
from paramlearn_ros.core.learning.memory import RobotMemory
from paramlearn_ros.core.learning.tracking import TrackingRecord
from paramlearn_ros.nodes.joint_trajectory_channel import (START_SEARCH_S,
                                                           JointStates,
                                                           JointTrajectoryBackend,
                                                           JointTrajectoryChannel)
from paramlearn_ros.nodes.jtc_arm_node import JtcArmNode
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_common import declare_task_setup
from paramlearn_ros.nodes.trial_channel import GoalCanceled, TrialFailure
from ros_fixtures import jtc_arm_parameters, private_context, wait_for
from test_jtc_arm import rest_to_rest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

OFFSET = 6  # this module's ROS domain offset
TIMEOUT = 30.0  # [s] of every wait
RATE = 4.0  # the arm's real_time_factor
ATTEMPTS = 3  # a race with the arm (a preemption) is run this often at most
THETA = np.array([0.4, -0.2, 0.1, -0.3, 0.2, 0.1, 0.3, -0.1, 0.2, 0.2, 0.1, -0.2])  # [rad]


def task_values():
    values = node_parameters('planar4_jtc.yaml', 'learner')
    return {k: v for k, v in values.items() if k in (
        'robot_name', 'urdf', 'tip_frame', 'base_frame', 'task_axes', 'joint_names', 'q0',
        'qd0', 'structure_family', 'structure_size', 'final_time', 'cost_weighting',
        'cost_weights')}


def _joint_state(stamp, names, q):
    from sensor_msgs.msg import JointState
    message = JointState(name=list(names), position=list(q), velocity=[0.0] * len(q))
    message.header.stamp.sec, message.header.stamp.nanosec = int(stamp), int(
        round((stamp % 1.0) * 1e9))
    return message


def test_the_arms_clock_is_told_from_the_learners_by_the_joint_states_arrivals():
    """An arm on another computer (or a simulated one that fell behind) stamps its joint
    states on its own clock: the offset is the least arrival less stamp of the recent ones
    (the quickest delivery), and follows a clock that steps."""
    now = [0.0]
    states = JointStates(['a', 'b'], None, lambda: now[0])
    assert states.clock_offset() == 0.0  # nothing heard
    rng = np.random.default_rng(1)
    for k in range(50):  # the arm's clock 2.5 s behind; deliveries of 0.1-5 ms
        stamp = 100.0 + 0.01 * k
        now[0] = stamp + 2.5 + 1e-4 + 5e-3 * rng.random()
        states(_joint_state(stamp, ['b', 'a'], [0.2, 0.1]))
    assert states.clock_offset() == pytest.approx(2.5, abs=1.5e-3)
    np.testing.assert_allclose(states.latest()[1], [0.1, 0.2])  # by name
    for k in range(50):  # the arm's clock jumps 0.7 s ahead (a stalled loop catching up)
        stamp = 101.2 + 0.01 * k
        now[0] = stamp + 1.8 + 1e-4 + 5e-3 * rng.random()
        states(_joint_state(stamp, ['a', 'b'], [0.1, 0.2]))
    assert states.clock_offset() == pytest.approx(1.8, abs=1.5e-3)


def test_the_states_since_a_time_are_those_a_full_scan_finds():
    """JointStates.since reads the newest run of non-decreasing stamps from its end and the
    states before it in full: the same states in the same order as a scan of all, with the
    ring full, and with clocks that step back (a restarted simulation, a stalled loop)."""
    rng = np.random.default_rng(3)
    states = JointStates(['a'], None, lambda: 0.0, capacity=60)
    kept, stamp = [], 10.0
    for k in range(400):
        stamp += 0.01 if rng.random() > 0.03 else -rng.uniform(0.0, 0.5)  # steps back
        if k % 97 == 0:
            stamp -= 0.01  # the stamp before, again
        message = _joint_state(stamp, ['a'], [float(k)])
        states(message)
        kept = (kept + [(message.header.stamp.sec + 1e-9 * message.header.stamp.nanosec,
                         float(k))])[-60:]
        for start in (stamp - 0.05, stamp - 0.3, stamp + 1.0, stamp - 100.0,
                      rng.uniform(stamp - 1.0, stamp)):
            times, qs, _ = states.since(start)
            expected = [(t, q) for t, q in kept if t >= start]
            assert times.tolist() == [t for t, _ in expected]
            assert qs[:, 0].tolist() == [q for _, q in expected]


class Rig:
    """jtc_arm (planar4) and a host node for the channel, spun in a thread."""

    def __init__(self, context, arm_overrides):
        self.arm = JtcArmNode(context=context, parameter_overrides=jtc_arm_parameters(
            task_values(), 'planar4_jtc_arm.yaml', RATE,
            **dict(dict(joint_states_rate=100.0), **arm_overrides)))
        self.host = rclpy.create_node('learner_host', context=context, parameter_overrides=[
            Parameter('use_sim_time', value=True)] + [
            Parameter(k, value=v) for k, v in task_values().items()])
        self.setup = declare_task_setup(self.host)
        self.truth = []
        self.host.create_subscription(PointStamped, 'jtc_arm/ground_truth', self.truth.append,
                                      50)
        self.context = context
        # The arm spins apart, as the process of a real controller would: its goals' execute
        # callbacks wait for their motion and must not take the learner's threads.
        self.arm_executor = MultiThreadedExecutor(num_threads=4, context=context)
        self.arm_executor.add_node(self.arm)
        self.executor = MultiThreadedExecutor(num_threads=4, context=context)
        self.executor.add_node(self.host)
        self.spinners = [threading.Thread(target=e.spin, daemon=True)
                         for e in (self.arm_executor, self.executor)]
        for spinner in self.spinners:
            spinner.start()

    def channel(self, **backend):
        values = dict(controller='/arm_controller', reset_duration=1.0, settle_timeout=2.0,
                      server_timeout=5.0)
        values.update(backend)
        return JointTrajectoryChannel(self.host, self.setup, JointTrajectoryBackend(**values),
                                      trial_timeout=TIMEOUT)

    def problem(self):
        return self.setup.problem(np.array([2.0, 1.5]))

    def close(self):
        for executor, spinner in zip((self.arm_executor, self.executor), self.spinners):
            executor.shutdown()
            spinner.join(timeout=5.0)
        self.arm.destroy_node()
        self.host.destroy_node()


def rig(arm_overrides):
    with private_context(OFFSET) as context:
        built = Rig(context, arm_overrides)
        try:
            yield built
        finally:
            built.close()


@pytest.fixture(scope='class')
def position_rig():
    yield from rig(dict(command_interface='position'))


@pytest.fixture(scope='class')
def effort_rig():
    yield from rig(dict(command_interface='effort', update_rate=500.0))


class TestPositionInterface:
    """jtc_arm on an ideal position interface (one arm at a time: each publishes /clock)."""

    def test_a_trial_ends_where_the_reference_ends_and_the_next_one_starts_from_q0(
            self, position_rig):
        channel = position_rig.channel()
        problem = position_rig.problem()
        planned = problem.robot.fk(problem.final_joints(THETA))
        first = channel.run(problem, THETA)
        assert np.linalg.norm(first.endpoint - planned) < 1e-6  # an ideal position interface
        second = channel.run(problem, 0.5 * THETA)
        assert [entry[0] for entry in channel.sent][:3] == ['trial', 'reset', 'trial']
        expected = problem.robot.fk(problem.final_joints(0.5 * THETA))
        assert np.linalg.norm(second.endpoint - expected) < 1e-6
        for what, t, q, qd, qdd in channel.sent:  # at rest at the end, times strictly increasing
            assert np.all(np.diff(t) > 0) and t[0] > 0
            assert np.all(qd[-1] == 0.0) and np.all(qdd[-1] == 0.0)

    def test_limits_and_the_workspace_are_refused_before_anything_is_sent(self, position_rig):
        channel = position_rig.channel(acceleration_limit=5.0)
        problem = position_rig.problem()
        with pytest.raises(TrialFailure, match='refused before sending.*acceleration'):
            channel.run(problem, 20 * THETA)
        boxed = position_rig.channel(workspace_bounds=(-0.5, 0.5, -0.5, 0.5, -1.0, 1.0))
        with pytest.raises(TrialFailure, match='refused before sending'):
            boxed.run(problem, THETA)
        assert channel.sent == [] and boxed.sent == []

    def test_a_controller_that_is_not_there_is_a_reason_not_a_hang(self, position_rig):
        channel = position_rig.channel(controller='/nobody_controller', server_timeout=1.0)
        with pytest.raises(TrialFailure, match='no joint_trajectory_controller serves '
                                               '/nobody_controller/follow_joint_trajectory'):
            channel.run(position_rig.problem(), THETA)

    def test_a_result_lost_on_the_way_is_asked_for_again(self, position_rig, monkeypatch):
        """The first GetResult goes unanswered (its request or its answer dropped): once the
        trajectory's end has passed, the result is asked for again and the trial ends as
        the controller says, not as 'no result'."""
        from rclpy.action.client import ClientGoalHandle
        from rclpy.task import Future
        real, asked = ClientGoalHandle.get_result_async, []

        def first_lost(handle):
            asked.append(handle)
            return Future() if len(asked) == 1 else real(handle)
        monkeypatch.setattr(ClientGoalHandle, 'get_result_async', first_lost)
        channel = position_rig.channel(reset_tolerance=10.0)  # no reset: the trial alone
        problem = position_rig.problem()
        result = channel.run(problem, THETA)
        planned = problem.robot.fk(problem.final_joints(THETA))
        assert np.linalg.norm(result.endpoint - planned) < 1e-6
        assert len(asked) >= 2 and [entry[0] for entry in channel.sent] == ['trial']

    def test_a_goal_whose_acceptance_is_lost_is_canceled(self, position_rig, monkeypatch):
        """The controller takes the goal but its answer never arrives: after server_timeout
        the trial fails with its reason and the goal the controller took is canceled by
        its id (the arm must not go on with a trajectory the learner gave up on)."""
        from action_msgs.srv import CancelGoal
        from rclpy.task import Future
        channel = position_rig.channel(reset_tolerance=10.0, server_timeout=0.1)
        # server_timeout also bounds the waits for the server and the first joint state: the
        # fresh channel has discovered both before the trial, so only the answer is lost
        assert wait_for(channel.action.server_is_ready, TIMEOUT)
        assert wait_for(lambda: channel.states.latest() is not None, TIMEOUT)
        sent = []

        def answer_lost(goal, **kwargs):
            sent.append(kwargs['goal_uuid'])
            taken = ActionClient.send_goal_async(channel.action, goal, **kwargs)
            assert wait_for(taken.done, TIMEOUT) and taken.result().accepted  # the arm has it
            return Future()  # its answer never reaches the channel
        monkeypatch.setattr(channel.action, 'send_goal_async', answer_lost)
        with pytest.raises(TrialFailure, match='did not answer the trial goal'):
            channel.run(position_rig.problem(), THETA)
        (goal_id, cancel), = channel.cancels
        assert goal_id == sent[0]
        assert wait_for(cancel.done, TIMEOUT)
        response = cancel.result()
        # canceled while it ran, or it had ended already (T / RATE of wall time)
        canceling = [bytes(g.goal_id.uuid) for g in response.goals_canceling]
        assert canceling == [bytes(goal_id.uuid)] or \
            response.return_code == CancelGoal.Response.ERROR_GOAL_TERMINATED, response

    def test_a_cancel_stops_the_arm_and_ends_the_trial_canceled(self, position_rig):
        channel = position_rig.channel(reset_tolerance=10.0)  # no reset: the trial starts at once
        outcome = {}

        def trial():
            try:
                channel.run(position_rig.problem(), THETA)
            except TrialFailure as error:
                outcome['error'] = error
        worker = threading.Thread(target=trial)
        worker.start()
        assert wait_for(lambda: channel.sent, TIMEOUT)  # sent: canceled once accepted
        channel.stop_motion()
        worker.join(TIMEOUT)
        assert isinstance(outcome.get('error'), GoalCanceled)

    def test_a_preempting_goal_from_another_client_is_a_reason(self, position_rig):
        """Another client's goal preempts the trial's: a named reason, not a cancel. The
        trial lasts T / RATE of wall time: where it ended before the other goal arrived, it
        is tried again (at most ATTEMPTS times)."""
        other = ActionClient(position_rig.host, FollowJointTrajectory,
                             'arm_controller/follow_joint_trajectory')
        assert other.wait_for_server(timeout_sec=TIMEOUT)  # matched before the trial starts
        q0 = np.array(position_rig.setup.q0)
        for attempt in range(ATTEMPTS):
            channel = position_rig.channel(reset_tolerance=10.0, reset_early=False)
            outcome = {}

            def trial():
                try:
                    outcome['result'] = channel.run(position_rig.problem(), THETA)
                except TrialFailure as error:
                    outcome['error'] = error
            worker = threading.Thread(target=trial)
            worker.start()
            assert wait_for(lambda: channel._goal is not None, TIMEOUT)
            future = other.send_goal_async(rest_to_rest(position_rig.setup.robot.joint_names,
                                                        q0, q0, 0.5))
            assert wait_for(future.done, TIMEOUT) and future.result().accepted
            worker.join(TIMEOUT)
            assert wait_for(future.result().get_result_async().done, TIMEOUT)  # at q0 again
            if 'result' not in outcome:
                break
        assert 'preempted by another goal' in str(outcome.get('error'))
        assert not isinstance(outcome.get('error'), GoalCanceled)

    def test_a_tracked_endpoints_sigma_is_its_readings_over_the_root_of_their_count(
            self, position_rig, monkeypatch):
        """The endpoint from a tracker is the mean of the readings in settle_window: its
        sigma is the readings' endpoint_noise over the root of their count at the tracker's
        rate (one reading until the rate is heard); readings scattering beyond endpoint_noise
        are named once, with the value to set."""
        channel = position_rig.channel(endpoint_source='endpoint_topic',
                                       endpoint_topic='/nobody/tracker', settle_window=0.1)
        assert channel.endpoint_sigma(1e-4) == 1e-4  # nothing heard
        rng = np.random.default_rng(3)
        readings = [(10.0 + 0.01 * k, np.array([2.0, 1.5, 0.0]) + 1e-4 * rng.standard_normal(3))
                    for k in range(60)]  # 100 Hz, sigma 1e-4 m per axis
        channel._points.extend(readings)
        assert channel.endpoint_sigma(1e-4) == pytest.approx(1e-4 / np.sqrt(10))
        assert position_rig.channel().endpoint_sigma(1e-4) == 1e-4  # FK of the joints
        warnings = []
        monkeypatch.setattr(channel.node.get_logger(), 'warning', warnings.append)
        channel.endpoint_noise = 1e-5  # too small for these readings
        endpoint = channel._endpoint(position_rig.problem().robot, None, 10.5)
        window = np.array([p for t, p in readings if 10.4 <= t <= 10.5 + 0.002])[:, :2]
        np.testing.assert_allclose(endpoint, window.mean(axis=0))
        assert 0.5e-4 < channel.endpoint_scatter < 2e-4
        assert len(warnings) == 1 and 'set endpoint_noise to at least' in warnings[0]
        channel._endpoint(position_rig.problem().robot, None, 10.5)
        assert len(warnings) == 1  # once

    def test_a_dry_run_sends_nothing_and_reports_the_model(self, position_rig):
        channel = position_rig.channel(dry_run=True)
        problem = position_rig.problem()
        result = channel.run(problem, THETA)
        assert channel.sent == []
        assert np.allclose(result.endpoint, problem.robot.fk(problem.final_joints(THETA)))

    def test_a_controller_with_more_joints_gets_them_held_at_their_measured_positions(
            self,             position_rig):
        """A JTC that drives joints beyond the task's (fingers, a rail) rejects goals naming only
        some of its joints: the channel names them all, the others held where they are."""
        channel = position_rig.channel()
        problem = position_rig.problem()
        assert wait_for(lambda: channel.controller_joints is not None, TIMEOUT)
        assert channel.controller_joints == channel.joint_names  # jtc_arm's own controller_state
        for subscription in (channel.controller_state_sub, channel.joint_states_sub):
            position_rig.host.destroy_subscription(subscription)  # from here on: an arm of
        channel.controller_joints = ['rail'] + channel.joint_names + ['finger']  # 6 joints
        channel.states.named = {**channel.states.named, 'rail': 0.25, 'finger': -0.01}
        reference = problem.trajectory(THETA, np.array([0.5, 1.0]))
        goal = channel._goal_message(channel._controller_joints(), np.array([0.5, 1.0]),
                                     *reference)
        assert list(goal.trajectory.joint_names) == channel.controller_joints
        last = goal.trajectory.points[-1]
        assert last.positions[0] == 0.25 and last.positions[-1] == -0.01
        assert np.allclose(last.positions[1:-1], reference[0][-1])
        assert last.velocities[0] == 0.0 and last.accelerations[-1] == 0.0
        assert {t.name for t in goal.goal_tolerance} == set(channel.controller_joints)
        channel.controller_joints = ['rail', 'joint1']  # the task's joints are not all driven
        with pytest.raises(TrialFailure, match='not the task joints'):
            channel.run(problem, THETA)
        assert channel.sent == []


class TestEffortInterface:
    """jtc_arm on the effort interface: the JTC's PID, its lag and slow settling."""

    def test_path_and_goal_tolerance_violations_are_named(self, effort_rig):
        """Each from where the arm is (no reset): an effort arm lags its reference and settles
        slowly, so a tight path or goal tolerance is violated."""
        problem = effort_rig.problem()
        goal = effort_rig.channel(goal_position_tolerance=1e-9, goal_time_tolerance=0.002,
                                  reset_tolerance=10.0)
        with pytest.raises(TrialFailure, match='missed the goal tolerance'):
            goal.run(problem, THETA)
        path = effort_rig.channel(path_position_tolerance=1e-7, reset_tolerance=10.0)
        with pytest.raises(TrialFailure, match='left the path tolerance'):
            path.run(problem, THETA)

    def test_at_final_time_reads_the_joints_at_t_after_the_controllers_start(self, effort_rig):
        """The trajectory's start comes from controller_state (stamp less the reference's
        time_from_start), not from when its acceptance reached the learner."""
        channel = effort_rig.channel(endpoint_time='at_final_time', reset_tolerance=10.0)
        problem = effort_rig.problem()
        result = channel.run(problem, 0.3 * THETA)
        (kind, accepted), = channel.accepted[-1:]
        start = channel._trajectory_start(accepted)
        assert kind == 'trial' and start != accepted and abs(start - accepted) < START_SEARCH_S
        times, qs, _ = channel.states.since(start)
        T = problem.structure.T
        q_at_T = np.array([np.interp(start + T, times, qs[:, j]) for j in range(qs.shape[1])])
        assert np.allclose(result.q_final, q_at_T, atol=1e-9)

    def test_an_acceptance_delivered_late_still_finds_the_trajectorys_start(self, effort_rig):
        """An acceptance that reached the learner more than START_SEARCH_S after the
        trajectory started (a loaded machine, an arm's clock faster than real time): the
        start is the one controller_state saw since the goal was sent, not the late
        arrival (read at T from the arrival, the arm would have caught up); with nothing
        seen since the send, the arrival."""
        channel = effort_rig.channel(endpoint_time='at_final_time')
        sent, started, reset = 100.0, 100.004, 96.0  # [s] of the arm's clock
        channel._starts = {int(round(reset * 1e6)): 50, int(round(started * 1e6)): 50}
        late = started + 3.0 * START_SEARCH_S
        assert channel._trajectory_start(late, earliest=sent) == pytest.approx(started)
        assert channel._trajectory_start(started + 0.01, earliest=sent) == \
            pytest.approx(started)
        assert channel._trajectory_start(late) == late  # without the send: the arrival
        channel._starts = {int(round(reset * 1e6)): 50}  # nothing since the send
        assert channel._trajectory_start(late, earliest=sent) == late

    def test_a_trial_reports_its_joint_states_on_the_references_time_axis(self, effort_rig):
        """The record of a trial: the task joints' states from before the trajectory's start
        (t = 0, from controller_state) to the endpoint's time, the rest state before it and
        the joints the endpoint was measured at; 'ours' fits the closed loop on such records
        (the memory refuses none that beats the nominal model on held-out trials)."""
        channel = effort_rig.channel(endpoint_time='at_final_time')
        problem = effort_rig.problem()
        T = problem.structure.T
        result = channel.run(problem, 0.3 * THETA)
        record = result.record
        assert isinstance(record, TrackingRecord) and record.at_final_time
        (_, accepted), = channel.accepted[-1:]
        starts = sorted(us * 1e-6 - accepted for us, count in channel._starts.items()
                        if count >= 3 and abs(us * 1e-6 - accepted) < 2.0)
        # from 50 ms before the start to the first state at T (joint_states are best effort:
        # with the arm in this process a burst of them is sometimes dropped, up to 0.29 s of
        # the arm's clock seen)
        assert record.t[0] < 0.5 * T and record.t[-2] < T <= record.t[-1] < T + 0.5, (
            f'record from {record.t[0]:.4f} to {record.t[-1]:.4f} s of the start, '
            f'{channel._trajectory_start(accepted) - accepted:+.4f} s from the acceptance; '
            f'starts seen within 2 s of it: {starts}; accepted: {channel.accepted}')
        np.testing.assert_array_equal(record.q_end, result.q_final)
        q_at_T = [np.interp(T, record.t, record.q[:, j]) for j in range(problem.robot.nq)]
        np.testing.assert_allclose(q_at_T, result.q_final, atol=1e-9)
        before = record.t < 0  # at rest at q0 (after the reset) until the start
        assert np.all(np.abs(record.q[before] - record.q_start) < 1e-4)
        assert np.max(np.abs(record.q_start - problem.q0)) < 0.05
        # the arm lags its reference: the record sees a tracking error (at most 1.2e-4 rad on
        # this motion, 4e-5 rad seen where dropped states hid the largest), where a record of
        # the reference itself (at the record's times) would give less than 1e-9 rad
        reference = problem.trajectory(0.3 * THETA, np.clip(record.t, 0.0, T))[0]
        lag = np.max(np.abs(record.q - reference))
        assert 1e-5 < lag < 0.05
        memory = RobotMemory(channel.closed_loop)
        second = channel.run(problem, 0.25 * THETA)
        memory.observe(problem, result)
        memory.observe(problem, second)
        assert len(memory.tracked) == 2 and memory.plant is None
        assert 'closed loop' in memory.note

    def test_a_reset_is_judged_by_the_measured_position(self, effort_rig):
        """A reset the controller reports as failed (a goal tolerance it cannot meet) is taken
        when the measured arm is back at q0 within goal_position_tolerance, refused when not."""
        problem = effort_rig.problem()
        effort_rig.channel(reset_tolerance=10.0).run(problem, 0.5 * THETA)  # away from q0
        strict = effort_rig.channel(goal_position_tolerance=1e-12, goal_time_tolerance=0.002)
        with pytest.raises(TrialFailure, match='the reset left the arm .* from q0'):
            strict.run(problem, THETA)
        assert [entry[0] for entry in strict.sent] == ['reset']

    def test_the_learner_learns_through_the_channel_on_the_effort_interface(
            self, effort_rig):
        """'ours' on an arm whose controller it does not know (PID, its own lag) converges to
        the tolerance on the measured endpoint, and the true tip agrees."""
        overrides = {**task_values(), **{k: v for k, v in node_parameters(
            'planar4_jtc.yaml', 'learner').items() if k in (
            'trial_backend', 'controller', 'endpoint_time', 'goal_position_tolerance')},
            'use_sim_time': True, 'reset_duration': 2.0, 'random_starts': 4,
            'query_timeout': 0.2, 'max_trials': 10, 'settle_timeout': 4.0,
            'trial_timeout': TIMEOUT}
        learner = LearnerNode(context=effort_rig.context, namespace='jtc', parameter_overrides=[
            Parameter(k, value=v) for k, v in overrides.items()])
        statuses = []
        from diagnostic_msgs.msg import DiagnosticArray
        from paramlearn_ros.nodes.ros_common import diagnostic_values, point_message
        effort_rig.host.create_subscription(DiagnosticArray, '/jtc/learner/status',
                                            lambda m: statuses.append(diagnostic_values(m)), 50)
        goal_pub = effort_rig.host.create_publisher(PointStamped, '/jtc/goal', 10)
        effort_rig.executor.add_node(learner)
        try:
            assert wait_for(lambda: goal_pub.get_subscription_count() > 0, TIMEOUT)
            stamp = effort_rig.host.get_clock().now().to_msg()
            goal_pub.publish(point_message([2.0, 1.5], '', stamp))
            assert wait_for(lambda: any(s['state'] in ('converged', 'failed', 'rejected')
                                        for s in statuses), 6 * TIMEOUT)
            final = next(s for s in statuses if s['state'] in ('converged', 'failed', 'rejected'))
            assert final['state'] == 'converged', final['reason']
            assert float(final['endpoint_error']) < 1e-4
            (kind, started), = [a for a in learner.channel.accepted if a[0] == 'trial'][-1:]
            ended = started + learner.setup.structure.T  # the true tip once the arm settled,
            returned = [s for k, s in learner.channel.accepted if k == 'reset' and s > started]
            truth = [m.point for m in effort_rig.truth  # before it went back to q0
                     if ended < m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
                     < (returned[0] if returned else np.inf)]
            assert truth and np.hypot(truth[-1].x - 2.0, truth[-1].y - 1.5) < 2e-4
        finally:
            effort_rig.executor.remove_node(learner)
            learner.destroy_node()
