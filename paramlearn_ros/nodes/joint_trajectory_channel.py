"""The joint-trajectory backend of the learner's trial channel: any ros2_control JTC.

A trial is one ``control_msgs/action/FollowJointTrajectory`` goal to
``<controller>/follow_joint_trajectory``: the planned reference q(t), qd(t), qdd(t) of a
rest-to-rest structure sampled every ``trajectory_period``, ``header.stamp`` 0 (start now),
``goal_time_tolerance`` > 0 and explicit goal tolerances (a Jazzy JTC's defaults check
nothing). Before anything moves the trajectory is checked against the URDF's position and
velocity limits, the configured acceleration limit, the workspace box and the JTC's own goal
validation (:mod:`paramlearn_ros.jtc`): a violation fails the trial with its reason and
nothing is sent. Between trials a slow rest-to-rest reset returns the arm to q0. The motion is
read from ``joint_states`` (joints matched by name: the arm may have more), the endpoint from
forward kinematics of the measured joints or from an external tracker's PointStamped, once the
arm has settled or at T. The learner knows nothing of the controller: its closed loop is the
nominal double integrator, and what the arm does differently is learned from the trials:
each trial's result carries a :class:`~paramlearn_ros.core.learning.tracking.TrackingRecord`
(the task joints' states on the reference's time axis, t = 0 the trajectory's start as the
controller's ``controller_state`` gives it, with the joints at rest before the trial) from
which ``ours`` fits the closed loop (:mod:`paramlearn_ros.core.learning.tracking`).
"""

import collections
import itertools
import threading
import time
import uuid
from dataclasses import dataclass

import numpy as np
from action_msgs.msg import GoalStatus
from builtin_interfaces.msg import Duration
from control_msgs.action import FollowJointTrajectory
from control_msgs.msg import JointTolerance, JointTrajectoryControllerState
from geometry_msgs.msg import PointStamped
from rclpy.action import ActionClient
from rclpy.action.client import ClientGoalHandle
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
from unique_identifier_msgs.msg import UUID

from ..core.sim.closed_loop import ControllerSettings
from ..core.learning.results import TrialResult
from ..core.learning.tracking import TrackingRecord
from ..core.sim.simulation import reference_from_theta
from ..jtc.limits import check_joint_limits, check_workspace
from ..jtc.tolerances import (ERROR_NAMES, GOAL_TOLERANCE_VIOLATED, INVALID_GOAL,
                              PATH_TOLERANCE_VIOLATED)
from ..jtc.validation import validate_trajectory
from .trial_channel import GoalCanceled, TrialChannel, TrialFailure

ENDPOINT_SOURCES = ('joint_states', 'endpoint_topic')
ENDPOINT_TIMES = ('settled', 'at_final_time')
# Joint states kept [samples]: 60 s at the joint_state_broadcaster's usual 500 Hz, more than
# a trial, its settling and its reset.
STATE_BUFFER = 30_000
# The arm's clock against the learner's is the least arrival-less-stamp of this many recent
# joint states (0.2 s at 100 Hz, 20 ms at 1 kHz: a clock that drifts or steps, as a
# simulated arm's that falls behind or a host's under NTP, is followed within it; the
# quickest of 20 deliveries is within a millisecond of the pure offset on loopback or a LAN,
# and the offset is needed to well within START_SEARCH_S only).
CLOCK_SAMPLES = 20
POLL_S = 0.002  # the worker's polling period while it waits for the arm [s]
# A trial's result is awaited T + goal_time_tolerance + this [s] of the arm's clock (a JTC
# reports at its action monitor rate, 20 Hz by default), trial_timeout of wall time at most.
RESULT_MARGIN_S = 1.0
# ... and, once the arm's clock is past that, this long of wall time more [s]: an arm's clock
# faster than real time (a simulation) may run ahead of the delivery of its result.
RESULT_GRACE_S = 2.0
# Once the arm's clock is past a trajectory's end and its goal_time_tolerance, its result is
# asked for again every this long [s] of wall time until one arrives: a GetResult request or
# its answer is dropped where the controller's side has not yet matched the learner's
# endpoints (asymmetric DDS discovery, ros2/rmw_fastrtps#418); a controller answers a goal's
# GetResult as often as asked (at once for a goal that has ended).
RESULT_RESEND_S = 1.0
# The nominal closed loop's integration step [s]: the predictor of 'ours' before the arm
# taught it anything is the double integrator of eqn 16, integrated this finely.
NOMINAL_STEP_S = 1e-3
# A trajectory's start read from controller_state counts once this many states agree on it
# (a JTC publishes its state at 50 Hz or more: a trial of 1 s gives 50; a stale one fewer),
# and is looked for this far [s] from the acceptance's arrival, and no earlier than this far
# before the goal was sent (an acceptance delivered late, on a loaded machine or with an
# arm's clock faster than real time, still finds the trajectory started since the send).
START_STATES = 3
START_SEARCH_S = 0.5
# The trial's record of joint states starts this long [s] before the trajectory's start (the
# arm at rest), and ends with the first state at or after the endpoint's time.
TRACE_BEFORE_S = 0.05
STATUS_NAMES = {GoalStatus.STATUS_SUCCEEDED: 'SUCCEEDED', GoalStatus.STATUS_CANCELED: 'CANCELED',
                GoalStatus.STATUS_ABORTED: 'ABORTED'}
# The tracker's readings that make a trial's endpoint are checked against the learner's
# endpoint_noise once there are this many (the sample variance of fewer is too rough), and
# a disagreement beyond this factor either way is logged (from 5 readings on 2 or 3 axes,
# 8 or 12 degrees of freedom, the estimate is within a factor 2 of the true standard error
# with over 98 % probability, for white noise: correlated readings scatter less than their
# mean errs, so the check cannot see a slow drift); scatter below
# NOISE_FLOOR_M [m] (a noise-free tracker's rounding) is none.
NOISE_CHECK_READINGS = 5
NOISE_RATIO = 2.0
NOISE_FLOOR_M = 1e-9
RATE_READINGS = 50  # the tracker's rate is the median interval of its last readings
SENSOR_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.BEST_EFFORT)


@dataclass(frozen=True)
class JointTrajectoryBackend:
    """How the learner drives a joint_trajectory_controller (units in brackets).

    ``controller`` the controller's name (its action and topics are under it);
    ``joint_states_topic``; ``trajectory_period`` [s] the spacing of the points sent;
    ``goal_time_tolerance`` [s] (> 0: 0 would be the controller's default, never checked);
    ``goal_position_tolerance`` and ``path_position_tolerance`` [rad] per joint (0: not
    checked by the controller); ``server_timeout`` [s] the wait for the action server and
    for its goal response; ``endpoint_source`` 'joint_states' (FK of the measured joints) or
    'endpoint_topic' (``endpoint_topic``, a PointStamped in the base frame);
    ``endpoint_time`` 'settled' (|qd| below ``settle_velocity`` [rad/s] over
    ``settle_window`` [s], or ``settle_timeout`` [s] passed) or 'at_final_time';
    ``reset_duration`` [s] the move back to q0 between trials, skipped when the arm is
    within ``reset_tolerance`` [rad] of q0; ``acceleration_limit`` [rad/s^2] (0: none);
    ``workspace_bounds`` [m] the tip's box ``[x_min, x_max, y_min, y_max, z_min, z_max]``
    (empty: none); ``dry_run``: plan and check, send nothing; ``reset_early``: the reset
    starts as soon as a trial is measured, while the learner plans the next one (so the arm
    also returns to q0 after a goal's last trial)."""

    controller: str = '/arm_controller'
    joint_states_topic: str = '/joint_states'
    trajectory_period: float = 0.01
    goal_time_tolerance: float = 0.5
    goal_position_tolerance: float = 0.05
    path_position_tolerance: float = 0.5
    server_timeout: float = 5.0
    endpoint_source: str = 'joint_states'
    endpoint_topic: str = ''
    endpoint_time: str = 'settled'
    settle_velocity: float = 1e-4
    settle_window: float = 0.1
    settle_timeout: float = 3.0
    reset_duration: float = 2.0
    reset_tolerance: float = 1e-4
    acceleration_limit: float = 0.0
    workspace_bounds: tuple = ()
    dry_run: bool = False
    reset_early: bool = True

    def __post_init__(self):
        if not self.controller.strip('/'):
            raise ValueError('controller must name the joint_trajectory_controller')
        if self.endpoint_source not in ENDPOINT_SOURCES:
            raise ValueError(f'endpoint_source must be one of {ENDPOINT_SOURCES}')
        if self.endpoint_source == 'endpoint_topic' and not self.endpoint_topic:
            raise ValueError("endpoint_source 'endpoint_topic' needs endpoint_topic")
        if self.endpoint_time not in ENDPOINT_TIMES:
            raise ValueError(f'endpoint_time must be one of {ENDPOINT_TIMES}')
        positive = ('trajectory_period', 'goal_time_tolerance', 'server_timeout',
                    'settle_velocity', 'settle_window', 'settle_timeout', 'reset_duration',
                    'reset_tolerance')
        bad = [name for name in positive
               if not (np.isfinite(getattr(self, name)) and getattr(self, name) > 0)]
        if bad:
            raise ValueError(f'parameters must be positive: {bad}')
        for name in ('goal_position_tolerance', 'path_position_tolerance',
                     'acceleration_limit'):
            if not (np.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f'{name} must be >= 0')
        bounds = np.asarray(self.workspace_bounds, dtype=float)
        if len(bounds) not in (0, 6) or not np.all(np.isfinite(bounds)) or (
                len(bounds) and np.any(bounds[0::2] >= bounds[1::2])):
            raise ValueError('workspace_bounds must be empty or [x_min, x_max, y_min, y_max, '
                             'z_min, z_max] with each min below its max')
        object.__setattr__(self, 'workspace_bounds', tuple(float(b) for b in bounds))

    def check_task(self, setup):
        """ValueError unless the task can run on a JTC: a rest-to-rest structure from rest
        (the JTC stops at the last point with zero velocity)."""
        if not setup.structure.rest_to_rest:
            raise ValueError(f"trial_backend 'joint_trajectory' needs a rest-to-rest "
                             f"structure (structure_family 'resttorest'), got "
                             f'{setup.structure.family!r}: a JTC rejects a trajectory that '
                             f'does not end at rest')
        if np.any(np.asarray(setup.qd0) != 0):
            raise ValueError("trial_backend 'joint_trajectory' starts every trial at rest: "
                             'qd0 must be 0')


def rest_to_rest(q_from, q_to, duration, period):
    """A quintic move from ``q_from`` to ``q_to`` [rad] at rest to rest in ``duration`` [s],
    sampled every ``period`` [s] after t = 0: (t, q, qd, qdd)."""
    count = max(1, int(np.ceil(duration / period)))
    t = np.linspace(0.0, duration, count + 1)[1:]
    s = t / duration
    shape = 10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5
    rate = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) / duration
    curvature = (60 * s - 180 * s ** 2 + 120 * s ** 3) / duration ** 2
    step = np.asarray(q_to, float) - np.asarray(q_from, float)
    q = np.asarray(q_from, float) + shape[:, None] * step
    qd, qdd = rate[:, None] * step, curvature[:, None] * step
    qd[-1], qdd[-1] = 0.0, 0.0  # exactly at rest (the JTC's test is |v| <= 1.2e-7)
    return t, q, qd, qdd


def _duration(seconds):
    nanoseconds = int(round(seconds * 1e9))
    return Duration(sec=nanoseconds // 1_000_000_000, nanosec=nanoseconds % 1_000_000_000)


def _stamp_s(stamp):
    return stamp.sec + 1e-9 * stamp.nanosec


class JointStates:
    """The task joints' measured states from ``sensor_msgs/JointState``, matched by name:
    a ring of (stamp [s], q [rad], qd [rad/s]), and from their arrivals by ``now()`` (the
    learner's clock [s]) the offset of the arm's clock, whose stamps these are."""

    def __init__(self, joint_names, logger, now, capacity=STATE_BUFFER):
        self.joint_names, self.logger, self.now = list(joint_names), logger, now
        self._lock = threading.Lock()
        self._states = collections.deque(maxlen=capacity)
        self._run = 0  # the newest states whose stamps never decrease (a clock that steps
        # back starts a new run): :meth:`since` reads those from the newest, not all
        self._lags = collections.deque(maxlen=CLOCK_SAMPLES)  # arrival - stamp [s]
        self._warned = False
        self.named = {}  # every joint of the latest message: name -> position [rad]

    def clock_offset(self):
        """The learner's clock less the arm's [s]: the least of the recent messages'
        arrival less stamp (the offset plus the quickest delivery); 0 before any."""
        with self._lock:
            return min(self._lags) if self._lags else 0.0

    def __call__(self, message):
        index = {name: i for i, name in enumerate(message.name)}
        if len(message.position) == len(message.name):
            self.named = dict(zip(message.name, message.position))
        try:
            rows = [index[name] for name in self.joint_names]
            q = np.array([message.position[i] for i in rows], dtype=float)
            qd = (np.array([message.velocity[i] for i in rows], dtype=float)
                  if len(message.velocity) == len(message.name) else np.full(len(rows), np.nan))
        except (KeyError, IndexError):
            if not self._warned:
                self._warned = True
                self.logger.warning(f'joint_states without the task joints {self.joint_names} '
                                    f'(got {list(message.name)}) ignored')
            return
        if not np.all(np.isfinite(q)):
            return
        stamp = _stamp_s(message.header.stamp)
        arrival = self.now()
        with self._lock:
            if self._states and stamp < self._states[-1][0]:
                self._run = 1
            else:
                self._run = min(self._run + 1, self._states.maxlen)
            self._states.append((stamp, q, qd))
            self._lags.append(arrival - stamp)

    def latest(self):
        with self._lock:
            return self._states[-1] if self._states else None

    def since(self, start):
        """The states stamped at or after ``start`` [s], in their order of arrival: (t, q,
        qd) arrays. The newest run of non-decreasing stamps is read from its end back to
        the first before ``start`` (a settling arm's wait asks every POLL_S, with a minute
        of states kept); the states before that run, if any, all."""
        with self._lock:
            states, run = self._states, self._run
            newest = []
            for state in itertools.islice(reversed(states), run):
                if state[0] < start:
                    break
                newest.append(state)
            rows = [s for s in itertools.islice(states, len(states) - run) if s[0] >= start]
            rows += newest[::-1]
        if not rows:
            return np.zeros(0), np.zeros((0, len(self.joint_names))), np.zeros(
                (0, len(self.joint_names)))
        return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                np.array([r[2] for r in rows]))


class _Results:
    """A goal's result, asked for once and again every RESULT_RESEND_S of wall time once the
    node's clock is past ``due`` [s] (the end of the goal's trajectory) without an answer."""

    def __init__(self, handle, clock, due):
        self.handle, self.clock, self.due = handle, clock, due
        self.futures = [handle.get_result_async()]
        self.asked = time.monotonic()

    def done(self):
        if any(future.done() for future in self.futures):
            return True
        now = time.monotonic()
        if now - self.asked >= RESULT_RESEND_S and \
                self.clock.now().nanoseconds * 1e-9 > self.due:
            self.futures.append(self.handle.get_result_async())
            self.asked = now
        return False

    def result(self):
        """The first answer (after done())."""
        return next(future for future in self.futures if future.done()).result()


class JointTrajectoryChannel(TrialChannel):
    """Trials on a ros2_control joint_trajectory_controller, for ``node`` (the learner).

    ``setup`` is the TaskSetup, ``backend`` the :class:`JointTrajectoryBackend`,
    ``trial_timeout`` [s] the wall-clock bound on one trial's wait for the controller,
    ``endpoint_noise`` [m] the sigma per axis of the endpoint sensor's readings that the
    learner assumes (checked against the scatter of the readings a trial's endpoint
    averages)."""

    def __init__(self, node, setup, backend, trial_timeout, endpoint_noise=0.0):
        backend.check_task(setup)
        self.node, self.setup, self.backend = node, setup, backend
        self.trial_timeout = trial_timeout
        self.endpoint_noise = float(endpoint_noise)
        self.endpoint_scatter = None  # [m] per axis: the last window's readings' deviation
        self._noise_noted = set()
        robot = setup.robot
        self.joint_names = list(robot.joint_names)
        self._closed_loop = ControllerSettings(robot, NOMINAL_STEP_S, 0.0, 0.0,
                                               backend.trajectory_period)
        self._closed = threading.Event()
        self.action_name = f"{backend.controller.rstrip('/')}/follow_joint_trajectory"
        self.action = ActionClient(node, FollowJointTrajectory, self.action_name)
        self.controller_joints = None  # from controller_state, once heard
        self._starts = {}  # trajectory starts [us] seen in controller_state: their count
        self._starts_lock = threading.Lock()
        self.controller_state_sub = node.create_subscription(
            JointTrajectoryControllerState, f"{backend.controller.rstrip('/')}/controller_state",
            self._on_controller_state, SENSOR_QOS)
        self.states = JointStates(self.joint_names, node.get_logger(), self._now)
        self.joint_states_sub = node.create_subscription(
            JointState, backend.joint_states_topic, self.states, SENSOR_QOS)
        self._points = collections.deque(maxlen=STATE_BUFFER)  # (stamp [s], point [m])
        if backend.endpoint_source == 'endpoint_topic':
            node.create_subscription(PointStamped, backend.endpoint_topic, self._on_point,
                                     SENSOR_QOS)
        self._goal = None  # the goal handle of the JTC goal in flight
        self._early_reset = None  # the thread of a reset started after a trial
        self._early_reset_error = None
        self._stop = threading.Event()  # stop_motion was called during this trial
        # the sign of each joint's last reset move into q0 (0: none yet), for the record
        self._approach = np.zeros(len(self.joint_names))
        self.sent = []  # every trajectory sent: (kind, t, q, qd, qdd), for inspection
        self.accepted = []  # (kind, the arm's time [s] its acceptance reached the learner)
        self._sent = None  # the arm's time [s] the last goal was sent
        self.cancels = []  # (goal id, cancel future) of goals whose acceptance never came

    @property
    def closed_loop(self):
        return self._closed_loop

    def _now(self):
        """The learner's clock [s] (the arm's with use_sim_time)."""
        return self.node.get_clock().now().nanoseconds * 1e-9

    def close(self):
        self._closed.set()
        self.stop_motion()

    def stop_motion(self):
        """Cancel the controller's goal in flight (the arm holds where it is); the trial in
        flight then fails as canceled."""
        self._stop.set()
        goal = self._goal
        if goal is not None:
            goal.cancel_goal_async()

    # ------------------------------------------------------------- a trial
    def run(self, problem, theta):
        b = self.backend
        self._stop.clear()
        reference = reference_from_theta(problem, theta, b.trajectory_period)
        t, q, qd, qdd = reference.t[1:], reference.q[1:], reference.qd[1:], reference.qdd[1:]
        self._check(problem.robot, t, q, qd, qdd, 'trial')
        if b.dry_run:
            self.node.get_logger().info('dry run: the trial is planned and checked, not sent')
            return TrialResult(np.asarray(theta, float), problem.robot.fk(q[-1]), q[-1],
                               qd[-1])
        self._wait_for_server()
        self._join_early_reset()
        self._reset(problem)
        q_start, approach = self._at_rest(), self._approach.copy()
        started = self._follow(t, q, qd, qdd, 'trial')
        T = problem.structure.T
        start = self._trajectory_start(started, earliest=self._sent)
        if b.endpoint_time == 'settled':
            end = self._settle(started + T)
            times, qs, qds = self.states.since(end - b.settle_window)
            q_final, qd_final = qs.mean(axis=0), qds[-1]
        else:
            end = start + T
            self._wait_for_state(end)
            times, qs, qds = self.states.since(started)
            q_final = np.array([np.interp(end, times, qs[:, j]) for j in range(qs.shape[1])])
            qd_final = np.array([np.interp(end, times, qds[:, j]) for j in range(qs.shape[1])])
        endpoint = self._endpoint(problem.robot, q_final, end)
        times, qs, qds = self.states.since(start - TRACE_BEFORE_S)
        keep = np.arange(len(times)) <= np.searchsorted(times, end)  # to the first at end
        record = TrackingRecord(times[keep] - start, qs[keep], qds[keep], q_start, approach,
                                q_final, b.endpoint_time == 'at_final_time')
        if b.reset_early:
            self._start_early_reset(problem)
        return TrialResult(np.asarray(theta, float), endpoint, q_final, qd_final, record)

    def _at_rest(self):
        """The joints [rad] averaged over the last settle_window of states (the arm at rest
        before a trial)."""
        latest = self._wait_for_state(None)
        _, qs, _ = self.states.since(latest[0] - self.backend.settle_window)
        return qs.mean(axis=0)

    def _start_early_reset(self, problem):
        """The move back to q0 started now, while the learner plans the next trial."""
        def reset():
            try:
                self._reset(problem)
            except TrialFailure as error:  # the next trial's own reset tries again
                self._early_reset_error = error
        self._early_reset_error = None
        self._early_reset = threading.Thread(target=reset, name='reset', daemon=True)
        self._early_reset.start()

    def _join_early_reset(self):
        """Wait for a reset started after the last trial; its failure is logged (the trial's
        own reset then runs, and fails with the reason if the arm is still not at q0)."""
        worker, self._early_reset = self._early_reset, None
        if worker is None:
            return
        worker.join()
        if self._early_reset_error is not None and not isinstance(self._early_reset_error,
                                                                  GoalCanceled):
            self.node.get_logger().warning(f'the reset after the last trial failed: '
                                           f'{self._early_reset_error}')

    def _check(self, robot, t, q, qd, qdd, what):
        """TrialFailure (nothing sent) when the trajectory breaks a limit, leaves the
        workspace or would be rejected by the JTC."""
        b = self.backend
        reason = check_joint_limits(q, qd, qdd, joint_names=self.joint_names,
                                    lower=robot.lower, upper=robot.upper,
                                    velocity_limit=robot.velocity_limit,
                                    acceleration_limit=b.acceleration_limit or None)
        if reason is None and b.workspace_bounds:
            reason = check_workspace(np.array([robot.tip_position(row) for row in q]),
                                     list(b.workspace_bounds))
        if reason is None:
            joints = self._controller_joints()
            reason = validate_trajectory(joints, t, *self._over(joints, q, qd, qdd),
                                         controller_joints=joints)
            if reason is not None:
                reason = f'a joint_trajectory_controller would reject it: {reason}'
        if reason is not None:
            raise TrialFailure(f'the {what} trajectory is refused before sending: {reason}; '
                               f'nothing was sent')

    def _wait_for_server(self):
        if not self._poll(self.action.server_is_ready, self.backend.server_timeout):
            raise TrialFailure(f'no joint_trajectory_controller serves '
                               f'{self.action_name} after '
                               f'{self.backend.server_timeout:g} s')

    def _reset(self, problem):
        """Back to q0 at rest unless already there (a real arm does not teleport)."""
        b = self.backend
        latest = self._wait_for_state(None)
        if np.max(np.abs(latest[1] - problem.q0)) <= b.reset_tolerance:
            return
        t, q, qd, qdd = rest_to_rest(latest[1], problem.q0, b.reset_duration,
                                     b.trajectory_period)
        self._check(problem.robot, t, q, qd, qdd, 'reset')
        self._approach = np.sign(problem.q0 - latest[1])
        try:
            earliest = self._follow(t, q, qd, qdd, 'reset') + b.reset_duration
        except GoalCanceled:
            raise
        except TrialFailure as error:  # the arm's position decides, not the controller's word
            self.node.get_logger().warning(f'reset: {error}; judged by the measured position')
            earliest = self._now() - self.states.clock_offset()  # on the arm's clock
        end = self._settle(earliest)
        _, qs, _ = self.states.since(end - b.settle_window)
        miss = float(np.max(np.abs(qs.mean(axis=0) - problem.q0)))
        if miss > b.goal_position_tolerance:
            raise TrialFailure(f'the reset left the arm {miss:.3g} rad from q0 (more than '
                               f'goal_position_tolerance {b.goal_position_tolerance:g} rad); '
                               f'the trial was not sent')

    def _goal_message(self, joints, t, q, qd, qdd):
        """The goal over the controller's ``joints``: the task joints' q, qd, qdd, every other
        joint held at its measured position (a JTC rejects goals that name only some of its
        joints unless it allows partial goals)."""
        b = self.backend
        q, qd, qdd = self._over(joints, q, qd, qdd)
        goal = FollowJointTrajectory.Goal()
        trajectory = JointTrajectory(joint_names=list(joints))  # header.stamp 0: now
        trajectory.points = [JointTrajectoryPoint(
            positions=q[k].tolist(), velocities=qd[k].tolist(), accelerations=qdd[k].tolist(),
            time_from_start=_duration(t[k])) for k in range(len(t))]
        goal.trajectory = trajectory
        goal.goal_time_tolerance = _duration(b.goal_time_tolerance)
        goal.goal_tolerance = [JointTolerance(name=name, position=b.goal_position_tolerance)
                               for name in joints]
        goal.path_tolerance = [JointTolerance(name=name, position=b.path_position_tolerance)
                               for name in joints]
        return goal

    def _over(self, joints, q, qd, qdd):
        """q, qd, qdd (samples x task joints) as samples x ``joints``: the others held."""
        if list(joints) == self.joint_names:
            return q, qd, qdd
        named = dict(self.states.named)
        held = [name for name in joints if name not in self.joint_names]
        absent = [name for name in held if name not in named]
        if absent:
            raise TrialFailure(f'no joint_states of the controller joints {absent}: they '
                               f'cannot be held; nothing was sent')
        rows = {name: k for k, name in enumerate(self.joint_names)}
        out = []
        for values, rest in ((q, None), (qd, 0.0), (qdd, 0.0)):
            columns = [values[:, rows[name]] if name in rows else np.full(
                len(values), named[name] if rest is None else rest) for name in joints]
            out.append(np.stack(columns, axis=1))
        return tuple(out)

    def _follow(self, t, q, qd, qdd, what):
        """Send one trajectory and wait for its result; the time [s] at which the
        controller's acceptance reached the learner (the trajectory's start, late by the
        answer's delivery), on the arm's clock: the learner's less the clock offset that the
        joint states show (the arm's stamps come from its own clock: another computer's, or
        a simulated arm's that falls behind)."""
        b = self.backend
        self.sent.append((what, t, q, qd, qdd))
        self._sent = self._now() - self.states.clock_offset()
        goal_id = UUID(uuid=list(uuid.uuid4().bytes))
        future = self.action.send_goal_async(
            self._goal_message(self._controller_joints(), t, q, qd, qdd), goal_uuid=goal_id)
        if not self._poll(future.done, b.server_timeout):
            self._cancel_unanswered(goal_id)
            raise TrialFailure(self._stop_reason() or
                               f'the controller did not answer the {what} goal within '
                               f'{b.server_timeout:g} s; its cancel was sent in case the '
                               f'controller took the goal and its answer was lost')
        handle = future.result()
        if handle is None or not handle.accepted:
            raise TrialFailure(f'the controller rejected the {what} trajectory at the goal '
                               f'response (a Jazzy JTC logs the reason only in its own log; '
                               f'the trajectory passed our check of its rules)')
        started = self._now()
        on_arm = started - self.states.clock_offset()
        self.accepted.append((what, on_arm))
        self._goal = handle
        if self._stop.is_set():
            handle.cancel_goal_async()
        try:
            due = started + t[-1] + b.goal_time_tolerance  # [s] of the learner's clock
            results = _Results(handle, self.node.get_clock(), due)
            wait = t[-1] + b.goal_time_tolerance + RESULT_MARGIN_S  # [s] of the arm's clock
            if not self._poll(results.done, self.trial_timeout, started + wait):
                handle.cancel_goal_async()
                raise TrialFailure(self._stop_reason() or
                                   f'the controller gave no result for the {what} '
                                   f'trajectory within {wait:g} s of its start (or '
                                   f'trial_timeout {self.trial_timeout:g} s); its goal was '
                                   f'canceled')
        finally:
            self._goal = None
        answer = results.result()
        status, code = answer.status, answer.result.error_code
        if self._stop.is_set():  # canceled, or done before the controller took the cancel
            raise GoalCanceled(f'canceled during the {what}: the controller\'s goal was '
                               f'canceled, the arm holds')
        if status == GoalStatus.STATUS_SUCCEEDED and code == 0:
            return on_arm
        text = answer.result.error_string
        name = ERROR_NAMES.get(code, str(code))
        if status not in (GoalStatus.STATUS_SUCCEEDED, GoalStatus.STATUS_CANCELED,
                          GoalStatus.STATUS_ABORTED):  # the result was lost on the way
            self.node.get_logger().warning(
                f'the controller answered the {what} goal with status {status} (its result '
                f'was lost); the arm is judged by what it measures')
            return on_arm
        if status == GoalStatus.STATUS_CANCELED:
            raise TrialFailure(f'the {what} goal was canceled or preempted by another goal '
                               f'(CANCELED, {name}{": " + text if text else ""})')
        if code == PATH_TOLERANCE_VIOLATED:
            raise TrialFailure(f'the arm left the path tolerance '
                               f'({b.path_position_tolerance:g} rad) during the {what}'
                               f'{": " + text if text else ""}')
        if code == GOAL_TOLERANCE_VIOLATED:
            raise TrialFailure(f'the arm missed the goal tolerance '
                               f'({b.goal_position_tolerance:g} rad within '
                               f'{b.goal_time_tolerance:g} s) at the end of the {what}'
                               f'{": " + text if text else ""}')
        if status == GoalStatus.STATUS_ABORTED and code == INVALID_GOAL:
            raise TrialFailure(f'the {what} goal was aborted: preempted by another goal (a '
                               f'Jazzy JTC since 4.41) or the controller is not active'
                               f'{": " + text if text else ""}')
        raise TrialFailure(f'the {what} goal ended {STATUS_NAMES.get(status, status)} with '
                           f'error {name}{": " + text if text else ""}')

    def _cancel_unanswered(self, goal_id):
        """Cancel the goal ``goal_id`` whose acceptance never arrived: a goal response can
        be dropped (asymmetric DDS discovery) while the controller runs the goal, and the
        arm must not go on with a trajectory the learner has given up on. The cancel's
        future is kept in ``self.cancels`` (for inspection); an unknown goal is refused
        by the controller, harmlessly."""
        accepted = FollowJointTrajectory.Impl.SendGoalService.Response(accepted=True)
        self.cancels.append((goal_id, ClientGoalHandle(self.action, goal_id,
                                                       accepted).cancel_goal_async()))

    def _settle(self, earliest):
        """The first time [s] from ``earliest`` on at which the arm has been still over
        settle_window, or ``settle_timeout`` after ``earliest``."""
        b = self.backend
        deadline = time.monotonic() + b.settle_timeout + self.trial_timeout
        while True:
            times, _, qds = self.states.since(earliest)
            if len(times) and times[-1] - earliest >= b.settle_timeout:
                return times[-1]
            if len(times) and times[-1] - times[0] >= b.settle_window:
                window = times >= times[-1] - b.settle_window
                speed = np.abs(qds[window])
                if np.all(np.isfinite(speed)) and np.all(speed <= b.settle_velocity):
                    return times[-1]
            if self._closed.is_set() or time.monotonic() > deadline:
                raise TrialFailure(self._stop_reason() or 'no joint_states while the arm '
                                   'settles')
            time.sleep(POLL_S)

    def _wait_for_state(self, at):
        """The latest state once one is stamped at or after ``at`` [s] (None: any)."""
        deadline = time.monotonic() + self.backend.server_timeout
        while True:
            latest = self.states.latest()
            if latest is not None and (at is None or latest[0] >= at):
                return latest
            if self._closed.is_set() or time.monotonic() > deadline:
                heard = ('none heard' if latest is None else
                         f'the latest stamped {latest[0]:.3f} s, none at {at:.3f} s or later')
                raise TrialFailure(self._stop_reason() or
                                   f'no joint_states with the joints {self.joint_names} on '
                                   f'{self.backend.joint_states_topic} ({heard})')
            time.sleep(POLL_S)

    def _on_controller_state(self, message):
        self.controller_joints = list(message.joint_names)
        stamp, elapsed = message.header.stamp, message.reference.time_from_start
        if elapsed.sec or elapsed.nanosec:  # on a trajectory: its start on the arm's clock
            start = ((stamp.sec - elapsed.sec) * 1_000_000
                     + (stamp.nanosec - elapsed.nanosec) // 1000)  # [us]
            with self._starts_lock:
                self._starts[start] = self._starts.get(start, 0) + 1
                while len(self._starts) > STATE_BUFFER:
                    self._starts.pop(next(iter(self._starts)))

    def _trajectory_start(self, estimate, earliest=None):
        """The start [s, the arm's clock] of the controller's trajectory nearest
        ``estimate`` (when its acceptance reached us: later by the messages' latency), as
        its controller_state says (stamp less the reference's time_from_start, seen in
        START_STATES states), within START_SEARCH_S of ``estimate`` or, where ``earliest``
        (when the goal was sent) is given, from START_SEARCH_S before it; ``estimate``
        where no controller_state says."""
        low = (estimate if earliest is None else min(earliest, estimate)) - START_SEARCH_S
        with self._starts_lock:
            found = [us * 1e-6 for us, count in self._starts.items()
                     if count >= START_STATES and low <= us * 1e-6 <= estimate + START_SEARCH_S]
        return min(found, key=lambda start: abs(start - estimate)) if found else estimate

    def _controller_joints(self):
        """The controller's joints (controller_state's, else the task's) and the rows of
        the extra ones: TrialFailure when the controller lacks a task joint."""
        joints = self.controller_joints or self.joint_names
        missing = [name for name in self.joint_names if name not in joints]
        if missing:
            raise TrialFailure(f'the controller {self.backend.controller} drives {joints}, '
                               f'not the task joints {missing}; nothing was sent')
        return joints

    def _on_point(self, message):
        point = np.array([message.point.x, message.point.y, message.point.z])
        if np.all(np.isfinite(point)):
            self._points.append((_stamp_s(message.header.stamp), point))

    def _endpoint(self, robot, q_final, end):
        """The task endpoint [m]: FK of ``q_final``, or the tracker's points stamped in the
        window before ``end`` averaged (they must arrive within server_timeout)."""
        if self.backend.endpoint_source == 'joint_states':
            return robot.fk(q_final)
        start = end - self.backend.settle_window
        axes = [('x', 'y', 'z').index(a) for a in robot.task_axes]

        def window():
            return [p for s, p in list(self._points) if start <= s <= end + POLL_S]
        deadline = time.monotonic() + self.backend.server_timeout
        while not any(s >= end for s, _ in list(self._points)):
            if self._closed.is_set() or time.monotonic() > deadline:
                raise TrialFailure(self._stop_reason() or
                                   f'no endpoint on {self.backend.endpoint_topic} after the '
                                   f'trial')
            time.sleep(POLL_S)
        points = np.array(window() or [self._points[-1][1]])[:, axes]
        self._check_noise(points)
        return points.mean(axis=0)

    def _check_noise(self, points):
        """Compare the scatter of the tracker's ``points`` [m] over the window (their standard
        deviation, the RMS over the axes) with the learner's endpoint_noise, and say once where
        the two disagree by more than NOISE_RATIO: below the scatter the learner would take
        noise for convergence; above it, it asks for trials the measurement does not need."""
        if len(points) < NOISE_CHECK_READINGS:
            return
        scatter = float(np.sqrt(np.mean(np.var(points, axis=0, ddof=1))))
        self.endpoint_scatter = scatter
        assumed = self.endpoint_noise
        topic = self.backend.endpoint_topic
        if scatter > max(NOISE_RATIO * assumed, NOISE_FLOOR_M) and 'low' not in self._noise_noted:
            self._noise_noted.add('low')
            self.node.get_logger().warning(
                f'the readings of {topic} scatter by {scatter:.2e} m per axis over the '
                f'settle window, above endpoint_noise {assumed:g} m: the learner would judge '
                f'noise as convergence; set endpoint_noise to at least {scatter:.2e}')
        elif NOISE_RATIO * scatter < assumed and 'high' not in self._noise_noted:
            self._noise_noted.add('high')
            self.node.get_logger().info(
                f'endpoint_noise {assumed:g} m is above the {scatter:.2e} m per axis that the '
                f'readings of {topic} scatter by: the learner asks for more trials than its '
                f'measurement needs')

    def endpoint_sigma(self, reading_noise):
        """The sigma per axis [m] of a trial's endpoint: from the tracker, the mean of the
        readings in settle_window, so ``reading_noise`` over the square root of their count
        at the tracker's rate (as heard: one reading until it is; white noise assumed, as in
        :meth:`_check_noise`); from the joint states, ``reading_noise``."""
        if self.backend.endpoint_source != 'endpoint_topic':
            return float(reading_noise)
        stamps = [s for s, _ in list(self._points)[-RATE_READINGS:]]
        if len(stamps) < NOISE_CHECK_READINGS:
            return float(reading_noise)
        interval = float(np.median(np.diff(stamps)))
        count = max(1, int(self.backend.settle_window / interval)) if interval > 0 else 1
        if reading_noise > 0 and ('sigma', count) not in self._noise_noted:
            self._noise_noted.add(('sigma', count))
            self.node.get_logger().info(
                f"a trial's endpoint is the mean of {count} readings of "
                f'{self.backend.endpoint_topic} (settle_window {self.backend.settle_window:g} '
                f's at {1.0 / interval:.4g} Hz): sigma {reading_noise / np.sqrt(count):.3g} m '
                f'per axis from endpoint_noise {reading_noise:g} m')
        return float(reading_noise) / np.sqrt(count)

    def _poll(self, condition, timeout, clock_deadline=None):
        """Until ``condition()`` holds; False after ``timeout`` [s] of wall time, or
        RESULT_GRACE_S of wall time after the node's clock (the arm's, with use_sim_time)
        passed ``clock_deadline`` [s], or when the channel closes."""
        deadline = time.monotonic() + timeout
        clock = self.node.get_clock()
        while not condition():
            now = time.monotonic()
            if self._closed.is_set() or now > deadline:
                return False
            if (clock_deadline is not None and deadline > now + RESULT_GRACE_S
                    and clock.now().nanoseconds * 1e-9 > clock_deadline):
                deadline = now + RESULT_GRACE_S
            time.sleep(POLL_S)
        return True

    def _stop_reason(self):
        return 'the learner is shutting down' if self._closed.is_set() else None
