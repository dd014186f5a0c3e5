"""jtc_arm in process: FollowJointTrajectory goals against a Jazzy JTC's outcomes.

Each class starts one arm (planar4 or Panda, 4x real time) on a private rclpy Context with a
client node; every wait has a timeout. The expected outcomes are the Jazzy JTC's (see
paramlearn_ros.jtc); positions are checked against the trajectories sent and the true
tip against the forward kinematics of the true (link-scaled) robot.
"""

import threading
import time

import numpy as np
import pytest
import rclpy
from action_msgs.msg import GoalStatus
from builtin_interfaces.msg import Duration, Time
from control_msgs.action import FollowJointTrajectory
from control_msgs.msg import JointTolerance, JointTrajectoryControllerState
from control_msgs.srv import QueryTrajectoryState
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.action import ActionClient
from rclpy.executors import MultiThreadedExecutor
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from paramlearn_ros.core.config import node_parameters
from paramlearn_ros.jtc import tolerances as tol
from paramlearn_ros.nodes.jtc_arm_node import VIOLATION_QOS, JtcArmNode
from paramlearn_ros.nodes.ros_common import RCLError, diagnostic_values
from core_fixtures import spatial_setup
from ros_fixtures import jtc_arm_parameters, private_context, wait_for

pytestmark = [pytest.mark.ros, pytest.mark.slow]

OFFSET = 5  # this module's ROS domain offset (shared with test_ros_configurations)
TIMEOUT = 20.0  # [s] of every wait
RATE = 4.0  # real_time_factor: a 1 s trajectory takes 0.25 s
LINK_SCALE = 1.02
TRACKER_SIGMA = 1e-4  # [m]
GRAVITY_ERROR = 0.05  # the effort arm's gravity compensation: a static error of the PD
PANDA_STEP = np.array([0.2, -0.1, 0.1, 0.2, 0.1, -0.1, 0.2])  # [rad] a move within limits


class Client:
    """The arm under test and a client node on one private context, spun in a thread."""

    def __init__(self, context, robot, overrides):
        self.arm = JtcArmNode(context=context, parameter_overrides=jtc_arm_parameters(
            node_parameters(f'{robot}.yaml', 'jtc_arm'), f'{robot}_jtc_arm.yaml', RATE,
            **dict(dict(joint_states_rate=100.0), **overrides)))
        self.joints = list(self.arm.joints)
        self.q0 = np.array(self.arm.setup.q0)
        node = self.node = rclpy.create_node('jtc_client', context=context)
        self.states, self.truth, self.tracker, self.clock, self.controller = [], [], [], [], []
        node.create_subscription(JointState, '/joint_states', self.states.append, 50)
        node.create_subscription(PointStamped, 'jtc_arm/ground_truth', self.truth.append, 50)
        node.create_subscription(PointStamped, 'jtc_arm/tracker', self.tracker.append, 50)
        node.create_subscription(Clock, '/clock', self.clock.append, 50)
        node.create_subscription(JointTrajectoryControllerState,
                                 'arm_controller/controller_state', self.controller.append, 50)
        self.topic = node.create_publisher(JointTrajectory, 'arm_controller/joint_trajectory',
                                           10)
        self.action = ActionClient(node, FollowJointTrajectory,
                                   'arm_controller/follow_joint_trajectory')
        self.executor = MultiThreadedExecutor(num_threads=4, context=context)
        self.executor.add_node(self.arm)
        self.executor.add_node(node)
        self.spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self.spinner.start()
        assert self.action.wait_for_server(timeout_sec=TIMEOUT)
        feedback = 'arm_controller/follow_joint_trajectory/_action/feedback'
        assert wait_for(lambda: node.count_publishers(feedback) > 0, TIMEOUT)
        assert wait_for(lambda: len(self.states) > 2, TIMEOUT)

    def close(self):
        self.executor.shutdown()
        self.spinner.join(timeout=5.0)
        self.arm.destroy_node()
        self.node.destroy_node()

    def position(self):
        """The measured positions [rad] in the controller's joint order, from the first
        joint state stamped at or after the arm's time now."""
        now = self.arm.now_ns()

        def stamp(message):
            return message.header.stamp.sec * 10 ** 9 + message.header.stamp.nanosec
        assert wait_for(lambda: self.states and stamp(self.states[-1]) >= now, TIMEOUT)
        message = next(m for m in reversed(self.states) if stamp(m) >= now)
        return np.array([message.position[message.name.index(j)] for j in self.joints])

    def send(self, goal, feedback=None):
        """The goal handle (accepted or not) once the goal response came."""
        future = self.action.send_goal_async(goal, feedback_callback=feedback)
        assert wait_for(future.done, TIMEOUT)
        return future.result()

    def result(self, handle, timeout=TIMEOUT):
        """(status, error_code, error_string) of an accepted goal, None on timeout."""
        future = handle.get_result_async()
        if not wait_for(future.done, timeout):
            return None
        response = future.result()
        return response.status, response.result.error_code, response.result.error_string

    def settle(self, seconds):
        """Wait ``seconds`` of the arm's time (it may run slower than RATE)."""
        until = self.arm.now_ns() + int(seconds * 1e9)
        assert wait_for(lambda: self.arm.now_ns() >= until, TIMEOUT)


def duration(seconds):
    ns = int(round(seconds * 1e9))
    return Duration(sec=ns // 10 ** 9, nanosec=ns % 10 ** 9)


def rest_to_rest(joints, start, end, T, points=50, velocities=True, accelerations=True,
                 goal_time=1.0):
    """A FollowJointTrajectory goal along the quintic rest-to-rest path start -> end [rad]
    in T [s], ``points`` points from T / points to T, header.stamp 0."""
    goal = FollowJointTrajectory.Goal()
    goal.trajectory.joint_names = list(joints)
    start, end = np.asarray(start, float), np.asarray(end, float)
    for t in np.linspace(T / points, T, points):
        s = t / T
        point = JointTrajectoryPoint(time_from_start=duration(t))
        point.positions = list(start + (end - start) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5))
        if velocities:
            point.velocities = list((end - start) * (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / T)
        if accelerations:
            point.accelerations = list((end - start) * (60 * s - 180 * s ** 2 + 120 * s ** 3)
                                       / T ** 2)
        goal.trajectory.points.append(point)
    goal.goal_time_tolerance = duration(goal_time)
    return goal


def tolerances(joints, position):
    return [JointTolerance(name=j, position=position) for j in joints]


def arm(robot, overrides):
    """A :class:`Client` of ``robot``'s arm with ``overrides`` on a private context."""
    with private_context(OFFSET) as context:
        client = Client(context, robot, overrides)
        try:
            yield client
        finally:
            client.close()


@pytest.fixture(scope='class')
def position_arm():
    """planar4 on the position interface, links 2 % long, a tracker of 0.1 mm sigma."""
    yield from arm('planar4', dict(command_interface='position', link_scale=LINK_SCALE,
                                   endpoint_noise=TRACKER_SIGMA, tracker_rate=50.0,
                                   ground_truth_rate=50.0))


@pytest.fixture(scope='class')
def effort_arm():
    """Panda on the effort interface (the config's PD gains), its gravity compensated
    GRAVITY_ERROR too much."""
    spatial_setup('panda.yaml')  # skips without example-robot-data
    yield from arm('panda', dict(command_interface='effort', update_rate=500.0,
                                 gravity_model_error=GRAVITY_ERROR))


@pytest.mark.usefixtures('position_arm')
class TestPositionInterface:

    def test_a_valid_goal_succeeds_and_the_arm_ends_at_the_last_point(self, position_arm):
        arm = position_arm
        start = arm.position()
        end = start + np.array([0.3, -0.2, 0.1, 0.25])
        feedback = []
        handle = arm.send(rest_to_rest(arm.joints, start, end, 1.0), feedback.append)
        assert handle.accepted
        assert arm.result(handle) == (GoalStatus.STATUS_SUCCEEDED, tol.SUCCESSFUL,
                                      'Goal successfully reached!')
        arm.settle(0.2)
        assert np.allclose(arm.position(), end, atol=1e-9)  # the last point, held
        assert feedback and list(feedback[-1].feedback.joint_names) == arm.joints
        assert np.all(np.abs(feedback[-1].feedback.error.positions) < 1e-9)  # ideal joints

    def test_positions_only_are_interpolated_linearly_from_the_current_state(
            self, position_arm):
        arm = position_arm
        start = arm.position()
        end = start + 0.2
        goal = rest_to_rest(arm.joints, start, end, 1.0, points=1, velocities=False,
                            accelerations=False)
        states_before = len(arm.states)
        handle = arm.send(goal)
        assert arm.result(handle)[0] == GoalStatus.STATUS_SUCCEEDED
        moved = [np.array(m.position[:4]) for m in arm.states[states_before:]]
        middle = [q for q in moved if 0.3 < (q[0] - start[0]) / 0.2 < 0.7]
        assert middle  # a linear path: every joint the same fraction of the way
        for q in middle:
            fraction = (q - start) / 0.2
            assert np.allclose(fraction, fraction[0], atol=1e-9)
        velocities = [np.array(m.velocity[:4]) for m in arm.states[states_before:]]
        assert np.isclose(max(v[0] for v in velocities), 0.2, rtol=0.02)  # 0.2 rad in 1 s

    def test_invalid_goals_are_rejected_at_the_goal_response(self, position_arm):
        arm = position_arm
        arm.settle(0.1)  # the last update period of the goal before
        start = arm.position()
        wrong_name = rest_to_rest(arm.joints, start, start + 0.1, 0.5)
        wrong_name.trajectory.joint_names[1] = 'elbow'
        unordered = rest_to_rest(arm.joints, start, start + 0.1, 0.5)
        unordered.trajectory.points[3].time_from_start = \
            unordered.trajectory.points[2].time_from_start
        moving = rest_to_rest(arm.joints, start, start + 0.1, 0.5)
        moving.trajectory.points[-1].velocities[2] = 1e-3
        past = rest_to_rest(arm.joints, start, start + 0.1, 0.5)
        past.trajectory.header.stamp = Time(sec=100)
        effort = rest_to_rest(arm.joints, start, start + 0.1, 0.5)
        effort.trajectory.points[0].effort = [0.0] * 4
        partial = rest_to_rest(arm.joints[:3], start[:3], start[:3] + 0.1, 0.5)
        for goal in (wrong_name, unordered, moving, past, effort, partial):
            assert not arm.send(goal).accepted
        arm.settle(0.2)
        assert np.allclose(arm.position(), start, atol=1e-12)  # nothing moved

    def test_a_new_goal_preempts_the_running_one(self, position_arm):
        arm = position_arm
        start = arm.position()
        # 8 s of the arm's clock: still running when the second goal arrives on a busy machine
        first = arm.send(rest_to_rest(arm.joints, start, start + 0.4, 8.0))
        assert first.accepted
        arm.settle(0.5)
        target = start - 0.1
        second = arm.send(rest_to_rest(arm.joints, arm.position(), target, 0.5))
        assert second.accepted
        assert arm.result(first) == (GoalStatus.STATUS_ABORTED, tol.INVALID_GOAL,
                                     'Current goal preempted by new incoming action.')
        assert arm.result(second)[:2] == (GoalStatus.STATUS_SUCCEEDED, tol.SUCCESSFUL)
        arm.settle(0.2)
        assert np.allclose(arm.position(), target, atol=1e-9)

    def test_cancel_holds_the_measured_position(self, position_arm):
        arm = position_arm
        start = arm.position()
        end = start + 0.5
        handle = arm.send(rest_to_rest(arm.joints, start, end, 8.0))  # still running at cancel
        assert handle.accepted
        assert wait_for(lambda: abs(arm.position()[0] - start[0]) > 0.05, TIMEOUT)
        cancel = handle.cancel_goal_async()
        assert wait_for(cancel.done, TIMEOUT)
        assert arm.result(handle)[:2] == (GoalStatus.STATUS_CANCELED, tol.SUCCESSFUL)
        arm.settle(0.2)
        held = arm.position()
        arm.settle(8.0)  # past the canceled trajectory's end
        assert np.allclose(arm.position(), held, atol=1e-12)
        assert np.all(np.abs(held - end) > 0.05) and np.all(np.abs(held - start) > 0.05)

    def test_query_state_samples_the_running_trajectory(self, position_arm):
        arm = position_arm
        arm.settle(0.1)
        start = arm.position()
        end = start + 0.1
        client = arm.node.create_client(QueryTrajectoryState, 'arm_controller/query_state')
        assert client.wait_for_service(timeout_sec=TIMEOUT)
        handle = arm.send(rest_to_rest(arm.joints, start, end, 2.0))
        assert handle.accepted
        arm.settle(0.1)
        middle = arm.arm.now_ns() + 10 ** 9 // 2  # about 0.6 s into the 2 s
        request = QueryTrajectoryState.Request(time=Time(sec=middle // 10 ** 9,
                                                         nanosec=middle % 10 ** 9))
        future = client.call_async(request)
        assert wait_for(future.done, TIMEOUT)
        answer = future.result()
        assert answer.success and list(answer.name) == arm.joints
        fraction = (np.array(answer.position) - start) / 0.1
        assert np.all((0.05 < fraction) & (fraction < 0.6)) and np.ptp(fraction) < 1e-9
        assert arm.result(handle)[0] == GoalStatus.STATUS_SUCCEEDED
        late = QueryTrajectoryState.Request(time=Time(sec=middle // 10 ** 9 + 100))
        future = client.call_async(late)
        assert wait_for(future.done, TIMEOUT)
        assert not future.result().success  # after the end of the held point's trajectory

    def test_the_topic_interface_moves_the_arm(self, position_arm):
        arm = position_arm
        start = arm.position()
        goal = rest_to_rest(arm.joints, start, start + 0.05, 0.5)
        arm.topic.publish(goal.trajectory)
        assert wait_for(lambda: np.allclose(arm.position(), start + 0.05, atol=1e-9),
                        TIMEOUT)

    def test_controller_state_clock_and_stamps(self, position_arm):
        arm = position_arm
        assert wait_for(lambda: len(arm.controller) > 2 and len(arm.clock) > 10, TIMEOUT)
        state = arm.controller[-1]
        assert list(state.joint_names) == arm.joints
        assert len(state.feedback.positions) == 4 and len(state.output.positions) == 4
        assert len(state.reference.positions) == 4 and len(state.error.positions) == 4
        first = arm.clock[-1].clock
        wall = time.monotonic()
        time.sleep(0.5)
        elapsed = ((arm.clock[-1].clock.sec - first.sec)
                   + (arm.clock[-1].clock.nanosec - first.nanosec) * 1e-9)
        # never faster than real_time_factor (no bursts after a stall), slower where the
        # machine cannot keep up with it
        assert 0.0 < elapsed / (time.monotonic() - wall) < 1.2 * RATE
        stamps = [m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec for m in arm.states]
        spacing = np.diff(stamps[-20:])  # 100 Hz of the arm's clock (a slow client drops some)
        assert np.all(spacing > 0) and np.all(spacing % 10 ** 7 == 0)
        assert arm.arm.now_ns() - 10 ** 9 < stamps[-1] <= arm.arm.now_ns()

    def test_ground_truth_is_the_true_robot_and_the_tracker_is_noisy(self, position_arm):
        arm = position_arm
        arm.settle(0.2)
        q = arm.position()
        count = len(arm.truth)
        assert wait_for(lambda: len(arm.truth) > count + 3, TIMEOUT)
        truth = arm.truth[-1].point
        measured = np.array([truth.x, truth.y, truth.z])
        true_robot = arm.arm.setup.robot.with_link_scale(LINK_SCALE)
        assert np.allclose(measured, true_robot.tip_position(q), atol=1e-9)
        nominal = arm.arm.setup.robot.tip_position(q)
        assert np.linalg.norm(measured - nominal) > 1e-3  # the calibration error
        count = len(arm.tracker)
        assert wait_for(lambda: len(arm.tracker) > count + 40, TIMEOUT)
        tracked = np.array([[m.point.x, m.point.y, m.point.z] for m in arm.tracker[count:]])
        deviation = tracked - measured
        assert 0.5 * TRACKER_SIGMA < np.std(deviation) < 2.0 * TRACKER_SIGMA
        assert np.all(np.abs(deviation.mean(axis=0)) < 4 * TRACKER_SIGMA / np.sqrt(len(tracked)))


@pytest.mark.usefixtures('effort_arm')
class TestEffortInterface:

    def test_the_effort_interface_tracks_with_a_lag_and_a_small_static_error(
            self, effort_arm):
        arm = effort_arm
        start = arm.position()
        end = start + PANDA_STEP
        feedback = []
        handle = arm.send(rest_to_rest(arm.joints, start, end, 1.0), feedback.append)
        assert handle.accepted
        assert arm.result(handle)[:2] == (GoalStatus.STATUS_SUCCEEDED, tol.SUCCESSFUL)
        lag = max(np.max(np.abs(m.feedback.error.positions)) for m in feedback)
        assert lag > 1e-3  # a PD without acceleration feed-forward lags
        arm.settle(1.0)
        assert 'panda_finger_joint1' in arm.states[-1].name  # the locked joints, too
        # at rest p (q_d - q) + (1 + e) g(q) = g(q): q - q_d = e g(q) / p, joint by joint
        robot, zero = arm.arm.setup.robot, np.zeros(7)
        gains = np.array([arm.arm.config.gains.p]).reshape(-1)
        expected = GRAVITY_ERROR * robot.inverse_dynamics(end, zero, zero) / gains
        assert 1e-4 < np.max(np.abs(expected)) < 3e-3  # nonzero but small
        assert np.allclose(arm.position() - end, expected, rtol=0.2, atol=2e-5)

    def test_a_path_tolerance_violation_aborts_and_holds(self, effort_arm):
        arm = effort_arm
        start = arm.position()
        goal = rest_to_rest(arm.joints, start, start + 2 * PANDA_STEP, 1.0)
        goal.path_tolerance = tolerances(arm.joints, 1e-4)
        handle = arm.send(goal)
        assert handle.accepted
        status, code, text = arm.result(handle)
        assert (status, code) == (GoalStatus.STATUS_ABORTED, tol.PATH_TOLERANCE_VIOLATED)
        assert 'path tolerance' in text
        arm.settle(0.5)
        held = arm.position()
        arm.settle(1.5)
        assert np.allclose(arm.position(), held, atol=2e-3)  # holds where it stopped
        assert np.max(np.abs(held - (start + 2 * PANDA_STEP))) > 0.1

    def test_a_goal_tolerance_violation_after_goal_time(self, effort_arm):
        arm = effort_arm
        start = arm.position()
        goal = rest_to_rest(arm.joints, start, start - PANDA_STEP, 0.5, goal_time=0.2)
        goal.goal_tolerance = tolerances(arm.joints, 1e-7)  # below the static error
        handle = arm.send(goal)
        assert handle.accepted
        status, code, text = arm.result(handle)
        assert (status, code) == (GoalStatus.STATUS_ABORTED, tol.GOAL_TOLERANCE_VIOLATED)
        assert 'goal_time_tolerance' in text

    def test_goal_time_zero_waits_forever_until_canceled(self, effort_arm):
        arm = effort_arm
        start = arm.position()
        goal = rest_to_rest(arm.joints, start, start + PANDA_STEP, 0.5, goal_time=0.0)
        goal.goal_tolerance = tolerances(arm.joints, 1e-7)
        handle = arm.send(goal)
        assert handle.accepted
        arm.settle(1.5)  # 1 s past its end
        assert arm.result(handle, timeout=0.1) is None
        cancel = handle.cancel_goal_async()
        assert wait_for(cancel.done, TIMEOUT)
        assert arm.result(handle)[0] == GoalStatus.STATUS_CANCELED


@pytest.fixture(scope='class')
def legacy_arm():
    """planar4 on the position interface, preempting as a JTC before Jazzy 4.41.0."""
    yield from arm('planar4', dict(command_interface='position',
                                   preempted_goal_status='canceled'))


@pytest.mark.usefixtures('legacy_arm')
class TestLegacyPreemption:

    def test_a_preempted_goal_ends_canceled_with_an_empty_result(self, legacy_arm):
        arm = legacy_arm
        start = arm.position()
        first = arm.send(rest_to_rest(arm.joints, start, start + 0.4, 8.0))  # still running
        assert first.accepted
        arm.settle(0.3)
        second = arm.send(rest_to_rest(arm.joints, arm.position(), start, 0.5))
        assert second.accepted
        assert arm.result(first) == (GoalStatus.STATUS_CANCELED, tol.SUCCESSFUL, '')
        assert arm.result(second)[0] == GoalStatus.STATUS_SUCCEEDED

    def test_a_goal_beyond_a_velocity_limit_is_run_and_reported(self, legacy_arm):
        arm = legacy_arm
        reports = []
        arm.node.create_subscription(DiagnosticArray, 'jtc_arm/limit_violations',
                                     reports.append, VIOLATION_QOS)
        start = arm.position()
        fast = rest_to_rest(arm.joints, start, start + 0.5, 0.02, points=4)  # ~47 rad/s
        handle = arm.send(fast)
        assert handle.accepted  # a JTC checks no limits
        assert arm.result(handle)[0] == GoalStatus.STATUS_SUCCEEDED
        assert wait_for(lambda: reports, TIMEOUT)
        values = diagnostic_values(reports[-1])
        assert values['source'] == 'action goal' and 'velocity' in values['reason']
        assert values['reason'].startswith('joint1: velocity')
        assert arm.arm.limit_violations == 1


class _ServerGone:
    """A goal handle whose action server was destroyed: every transition raises."""

    def abort(self):
        raise RCLError('action server is invalid')

    def succeed(self):
        self.abort()


def test_a_goal_concluded_while_the_arm_stops_raises_nothing():
    """Ending a goal after the node began to stop (its action server destroyed under the
    goal's thread) is no error: there is no one to tell. While it runs, the same failure is
    raised."""
    with private_context(OFFSET) as context:
        arm = JtcArmNode(context=context, parameter_overrides=jtc_arm_parameters(
            node_parameters('planar4.yaml', 'jtc_arm'), 'planar4_jtc_arm.yaml', RATE))
        try:
            with pytest.raises(RuntimeError, match='action server is invalid'):
                arm._conclude(_ServerGone(), 'aborted')
            arm._stop.set()
            arm._conclude(_ServerGone(), 'aborted')
            arm._conclude(_ServerGone(), 'succeeded')
        finally:
            arm.destroy_node()
