"""simulator: computed-torque trials on the true robot (true_robot.TrueRobot: a Pinocchio
or MuJoCo model of the possibly different robot, its actuators and sensors).

Subscribes ``feedforward`` (JointTrajectory: one trial, ``header.stamp`` the trial id, the
first point the initial state). Publishes, stamped with the trial id, what the controller
measured: ``trial_record`` (JointTrajectory of the measured q, qd, qdd and recorded
torques), ``trial_state`` (JointState at T) and ``endpoint`` (PointStamped tip position in
the base frame); the ground truth ``simulator/ground_truth`` (PointStamped true tip at T,
for benchmarks and tests: no learner reads it); then
``simulator/status`` (DiagnosticArray: ok, limit warnings, or the reason a trial was
rejected). With ``real_time`` the motion is replayed on ``joint_states`` at its own pace.
The feedforward is taken and the three replies are published serialized, read and written
in bulk (:mod:`.cdr`); the status signs the digests of those bytes (:mod:`.trial_auth`).
"""

import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from builtin_interfaces.msg import Time

from . import cdr
from .ros_common import (TRIAL_REPLY_QOS, declare, declare_task_setup, diagnostic,
                         joint_state_message, point_message, reference_from_bytes, run_node,
                         stamp_id, trajectory_bytes)
from ..core.sim.true_robot import SCENARIO_HELP, SCENARIO_SPEC, TrueRobot, check_scenario
from .ros_messages import fast_executor, xyz
from .trial_auth import signed_values, trial_key


def declare_simulator(node, nq):
    """The simulator's own parameters declared on ``node`` and checked for a robot of
    ``nq`` joints: {name: value}, 'scenario' the true robot's (validated); ValueError with
    the reason. The node's start-up uses it, and ``paramlearn up`` before it starts any node
    (a stand-in ``node`` answering the params file's values)."""
    values = {name: declare(node, name, default, description)
              for name, (default, description) in SIMULATOR_PARAMETERS.items()}
    scenario = {name: node.declare_parameter(name, default, ParameterDescriptor(
        description=SCENARIO_HELP[name], dynamic_typing=kind.endswith('vector'))).value
        for name, (default, kind) in SCENARIO_SPEC.items()}
    step = values['step']
    if not (0 < step <= 0.1 and values['record_period'] >= step):
        raise ValueError('need 0 < step <= 0.1 s and record_period >= step')
    if (values['kp'] < 0 or values['kd'] < 0 or values['joint_states_rate'] <= 0
            or values['max_duration'] <= 0):
        raise ValueError('kp, kd must be >= 0; joint_states_rate and max_duration > 0')
    used = check_scenario(scenario, nq)  # the filter acts on a noisy encoder only
    if used['encoder_noise'] > 0 and used['velocity_filter'] >= 0.5 / step:
        raise ValueError('velocity_filter must be below the Nyquist frequency '
                         f'{0.5 / step:g} Hz of the step')
    return dict(values, scenario=scenario)


# name: (default, description); the true robot's (scenario) parameters are declared apart
SIMULATOR_PARAMETERS = {
    'step': (0.001, 'Integration and control step [s].'),
    'kp': (0.0, 'PD feedback stiffness on the reference [1/s^2].'),
    'kd': (0.0, 'PD feedback damping on the reference [1/s].'),
    'record_period': (0.01, 'Sampling period of trial_record [s].'),
    'check_limits': (True, 'Saturate torques at the effort limits and report limits.'),
    'real_time': (False, 'Replay each trial on joint_states at real-time pace.'),
    'joint_states_rate': (50.0, 'Rate of joint_states in real-time replay [Hz].'),
    'max_duration': (60.0, 'Longer feedforwards are rejected [s].'),
}


class SimulatorNode(Node):
    """Runs every received feedforward as one trial and reports what it measured."""

    def __init__(self, **kwargs):
        super().__init__('simulator', **kwargs)
        self.setup = declare_task_setup(self)
        settings = declare_simulator(self, self.setup.robot.nq)
        self.step, self.kp, self.kd = settings['step'], settings['kp'], settings['kd']
        self.record_period = settings['record_period']
        self.check_limits, self.real_time = settings['check_limits'], settings['real_time']
        self.joint_states_rate = settings['joint_states_rate']
        self.max_duration = settings['max_duration']
        self.key = trial_key()  # signs every trial's status (trial_auth)
        self.controller = self.setup.robot
        self.true_robot = TrueRobot.from_scenario(self.controller, settings['scenario'])
        self.names = self.controller.joint_names
        self.record_pub = self.create_publisher(JointTrajectory, 'trial_record',
                                                TRIAL_REPLY_QOS)
        self.state_pub = self.create_publisher(JointState, 'trial_state', TRIAL_REPLY_QOS)
        self.endpoint_pub = self.create_publisher(PointStamped, 'endpoint', TRIAL_REPLY_QOS)
        self.status_pub = self.create_publisher(DiagnosticArray, 'simulator/status',
                                                TRIAL_REPLY_QOS)
        self.truth_pub = self.create_publisher(PointStamped, 'simulator/ground_truth',
                                               TRIAL_REPLY_QOS)
        self.joint_states_pub = self.create_publisher(JointState, 'joint_states', 10)
        self.create_subscription(JointTrajectory, 'feedforward', self.on_feedforward, 10,
                                 raw=True)  # serialized: read in bulk (cdr)
        self.trials = 0
        self.get_logger().info(f'simulating {self.setup.robot_name} at {self.step * 1e3:g} ms;'
                               f' true robot: {self.true_robot.describe()}')

    def on_feedforward(self, data):
        """One trial from a serialized JointTrajectory; its replies are published serialized
        (bytes built in bulk, :mod:`.cdr`) and signed with the digests of those bytes."""
        try:
            sec, nanosec = cdr.header_stamp(data)
        except ValueError as error:
            self.get_logger().error(f'a feedforward without a trial id ignored: {error}')
            return
        stamp = Time(sec=sec, nanosec=nanosec)
        trial = stamp_id(stamp)
        try:
            reference = reference_from_bytes(data, self.names)
            if reference.t[0] != 0.0:
                raise ValueError('the first point must be at time_from_start 0')
            if reference.duration > self.max_duration:
                raise ValueError(f'the feedforward lasts {reference.duration:g} s, more than '
                                 f'max_duration {self.max_duration:g} s')
            if not self.controller.within_limits(reference.q[0]):
                raise ValueError('the initial state is outside the joint limits')
        except ValueError as error:
            self.get_logger().error(f'trial {trial} rejected: {error}')
            self._status('error', 'rejected', trial, stamp, reason=str(error))
            return
        started = time.perf_counter()
        try:
            with np.errstate(over='raise', invalid='raise'):
                result = self.true_robot.run(
                    self.controller, reference, reference.q[0], reference.qd[0], self.step,
                    self.kp, self.kd, max(1, int(round(self.record_period / self.step))),
                    self.check_limits, trial_index=self.trials)
        except (ValueError, FloatingPointError, RuntimeError) as error:
            self.get_logger().error(f'trial {trial} rejected: the motion diverged ({error})')
            self._status('error', 'rejected', trial, stamp,
                         reason=f'the motion diverged: {error}')
            return
        elapsed = time.perf_counter() - started
        self.trials += 1
        record, frame = result.record, self.setup.base_frame
        replies = (trajectory_bytes(self.names, record.t, record.q, record.qd, record.qdd,
                                    stamp, frame, effort=record.tau),
                   cdr.encode_joint_state(sec, nanosec, self.names, result.q_final,
                                          result.qd_final, record.tau[-1]),
                   cdr.encode_point(sec, nanosec, frame, xyz(result.tip)))
        for publisher, reply in zip((self.record_pub, self.state_pub, self.endpoint_pub),
                                    replies):
            publisher.publish(reply)
        self.truth_pub.publish(point_message(result.true_tip, frame, stamp))
        level = 'warn' if result.limit_violations else 'ok'
        self._status(level, 'limits exceeded' if result.limit_violations else 'executed',
                     trial, stamp, replies, reason='; '.join(result.limit_violations),
                     sim_s=elapsed, real_time_factor=reference.duration / max(elapsed, 1e-9))
        if result.limit_violations:
            self.get_logger().warning(f'trial {trial}: ' + '; '.join(result.limit_violations))
        if self.real_time:
            self._replay(record)
        else:
            self.joint_states_pub.publish(joint_state_message(
                self.names, result.q_final, result.qd_final, record.tau[-1],
                self.get_clock().now().to_msg()))

    def _replay(self, record):
        period = 1.0 / self.joint_states_rate
        start = time.monotonic()
        for t in np.arange(0.0, record.t[-1] + 1e-9, period):
            k = min(int(np.searchsorted(record.t, t)), len(record.t) - 1)
            time.sleep(max(0.0, start + t - time.monotonic()))
            self.joint_states_pub.publish(joint_state_message(
                self.names, record.q[k], record.qd[k], record.tau[k],
                self.get_clock().now().to_msg()))

    def _status(self, level, text, trial, stamp, replies=(), **values):
        """simulator/status of a trial, signed with the replies' digests when keyed."""
        signed = signed_values(self.key, trial, text, values.get('reason', ''), replies)
        self.status_pub.publish(diagnostic('simulator', level, text,
                                           {'trial_id': trial, **values, **signed},
                                           stamp, self.setup.robot_name))


def main(args=None):
    run_node(SimulatorNode, args, fast_executor)  # a trial starts ~0.2 ms sooner


if __name__ == '__main__':
    main()
