"""jtc_arm: a simulated ros2_control arm behind a Jazzy joint_trajectory_controller (JTC).

It serves what a real ROS 2 arm offers, under the controller name ``controller_name``
(default ``arm_controller``; relative names, so a namespace applies):

- ``<controller>/follow_joint_trajectory`` (control_msgs/action/FollowJointTrajectory),
- ``<controller>/joint_trajectory`` (trajectory_msgs/JointTrajectory, the topic interface),
- ``<controller>/controller_state`` (control_msgs/msg/JointTrajectoryControllerState, every
  update or at ``state_publish_rate``),
- ``<controller>/query_state`` (control_msgs/srv/QueryTrajectoryState),
- ``joint_states_topic`` (default ``/joint_states``, sensor_msgs/JointState at
  ``joint_states_rate``; the locked joints, e.g. fingers, too, at their fixed positions),

and, for benchmarks only (no learner reads them), ``jtc_arm/limit_violations``
(diagnostic_msgs/DiagnosticArray, transient local: one report per accepted goal or topic
trajectory whose points break the URDF's position or velocity limits; the JTC executes it
all the same, as a real one does), ``jtc_arm/ground_truth``
(geometry_msgs/PointStamped, the true tip in the base frame) and, with ``tracker_rate`` >
0, ``jtc_arm/tracker`` (the true tip plus Gaussian noise of sigma ``endpoint_noise`` per
axis: a simulated motion-capture tracker). With ``real_time_factor`` other than 1 it
publishes ``/clock`` (rosgraph_msgs/Clock) and runs that much faster than the wall clock;
every stamp it sends is on that clock (which starts at the wall time the node starts).

The controller follows the Jazzy JTC (ros-controls/ros2_controllers, branch ``jazzy``,
4.42.1; :mod:`paramlearn_ros.jtc` holds its rules as pure functions, with the source lines):
goals validated at the goal response (a reject carries no reason: it is logged), the
goal's tolerances over the ``constraints.*`` defaults, preemption of the running goal by a
new one (``preempted_goal_status``: ``aborted`` with INVALID_GOAL as from 4.41.0, or
``canceled`` as before), a cancel holding the measured position, interpolation by the
fields given from the measured state, the last point held after a success and the
measured position after an abort, feedback at ``action_monitor_rate``. Its
``update_rate`` loop samples the trajectory at the update time (the desired state,
checked against the tolerances) and one period ahead (the command).

The robot is the configuration's (the task parameters: ``urdf``, ``joint_names``, ``q0``
...), made the true robot of the scenario parameters (``mass_scale``, ``tip_payload``,
``viscous_friction``, ``coulomb_friction``, ``link_scale``, ``torque_lag``,
``torque_delay``, ``encoder_noise``, ``velocity_filter``, ``torque_noise``,
``endpoint_noise``, ``noise_seed``, ``engine`` (default ``mujoco``), ``damping``,
``armature``, ``frictionloss``; :mod:`paramlearn_ros.core.sim.true_robot`), integrated
every ``physics_step``. ``command_interface``:

- ``position``: an ideal position-controlled joint (as ros2_control's mock hardware): the
  joint reaches the commanded position over the update period, moving linearly in it
  (``position_time_constant`` 0), or follows it through a first-order servo of that time
  constant [s]; the dynamics only give the efforts reported (the true robot's inverse
  dynamics);
- ``effort``: the JTC's PID (``gains.<joint>.p, i, d, i_clamp_min, i_clamp_max,
  u_clamp_min, u_clamp_max, ff_velocity_scale``) on the tracking error into torque, plus
  the hardware's gravity compensation from the nominal model scaled by ``1 +
  gravity_model_error`` (``gravity_compensation``), through the scenario's actuator lag
  and delay, saturated at the URDF's effort limits, on the true robot's dynamics
  (MuJoCo: one RK4 ``mj_step`` of the held torque; with Coulomb friction one
  ``implicitfast`` step whose joint damping holds the friction's slope at the step's
  start, so that the friction acts at the step's end velocity to first order, stable on
  light joints; Pinocchio: an explicit ABA step, without Coulomb friction).

The joints read by the controller and published are the measured ones: exact, or with
``encoder_noise`` the true positions plus noise and the velocities their backward
differences low-passed at ``velocity_filter`` (two first-order stages per physics step).
Joint position limits are not enforced by the physics (a leaving joint is logged).

Not modelled (their JTC defaults hold): ``cmd_timeout`` (0), ``decelerate_on_cancel``
(false), ``interpolation_method`` (splines), ``allow_integration_in_goal_trajectories``
(false), ``interpolate_from_desired_state`` (false), speed scaling (1), velocity and
acceleration command interfaces, continuous (wrapping) joints, the controller's lifecycle
(it is active from the start, holding its initial position).
"""

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np
import rclpy
from builtin_interfaces.msg import Duration, Time
from control_msgs.action import FollowJointTrajectory
from control_msgs.msg import JointTrajectoryControllerState
from control_msgs.srv import QueryTrajectoryState
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from .ros_common import declare, declare_task_setup, diagnostic, run_node
from ..core.sim.true_robot import SCENARIO_HELP, SCENARIO_SPEC, TrueRobot, check_scenario
from ..jtc import tolerances as tol
from ..jtc.control import PidGains, effort_command
from ..jtc.interpolation import NS, Trajectory, TrajectoryPoints, Waypoint, hold_points
from ..jtc.limits import check_joint_limits
from ..jtc.validation import validate_trajectory

COMMAND_INTERFACES = ('position', 'effort')
PREEMPTED_STATUSES = ('aborted', 'canceled')
GAIN_NAMES = ('p', 'i', 'd', 'i_clamp_min', 'i_clamp_max', 'u_clamp_min', 'u_clamp_max',
              'ff_velocity_scale')
GAIN_DEFAULTS = {'i_clamp_min': -np.inf, 'i_clamp_max': np.inf, 'u_clamp_min': -np.inf,
                 'u_clamp_max': np.inf}  # the JTC's parameter defaults (others 0)
EXECUTOR_THREADS = 4  # goal, cancel and two execute callbacks (a preemption) at once
CANCEL_WAIT = 2.0  # [s] an execute callback waits this long for a cancel request's state
# [s] a loop further behind the wall clock than this stops catching up (at real_time_factor
# 1 its clock then jumps to the wall time, as a stalled controller's would)
CATCH_UP_LIMIT = 1.0
# [s] on its own /clock (real_time_factor other than 1) a loop this far behind drops the
# backlog instead: catching up a longer stall would run the arm (and everything on its clock)
# several times faster than real_time_factor; shorter ones (a collection, a busy core) are
# made up
SIM_CLOCK_CATCH_UP_LIMIT = 0.1
LAG_WARNING = 0.05  # [s] a loop further behind than this is reported (once per 10 s)
DEFAULT_ENGINE = 'mujoco'  # the true robot's physics unless the scenario says otherwise
# jtc_arm/limit_violations: every report kept for subscribers that match late (a bench
# asks after its run)
VIOLATION_QOS = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


@dataclass(frozen=True)
class ArmConfig:
    """The validated parameters of a jtc_arm (module docstring: their meaning)."""

    controller_name: str
    joint_states_topic: str
    command_interface: str
    update_rate: float
    physics_step: float
    joint_states_rate: float
    state_publish_rate: float
    action_monitor_rate: float
    clock_rate: float
    ground_truth_rate: float
    tracker_rate: float
    real_time_factor: float
    allow_partial_joints_goal: bool
    allow_nonzero_velocity_at_trajectory_end: bool
    preempted_goal_status: str
    tolerances: tol.SegmentTolerances
    gains: PidGains
    gravity_compensation: bool
    gravity_model_error: float
    position_time_constant: float
    initial_positions: np.ndarray

    @property
    def effort(self):
        return self.command_interface == 'effort'

    @property
    def update_period_ns(self):
        """The JTC's update period: ``Duration(0, 1e9 / update_rate)`` [ns] (truncated)."""
        return int(1e9 / self.update_rate)

    @property
    def substeps(self):
        return int(round(self.update_period_ns / (self.physics_step * NS)))


def _rate(values, name, zero_allowed=True):
    value = float(values[name])
    if not np.isfinite(value) or value < 0 or (value == 0 and not zero_allowed):
        raise ValueError(f'{name} must be {">= 0" if zero_allowed else "> 0"}, got {value!r}')
    return value


def arm_config(values, joints, q0):
    """The :class:`ArmConfig` of parameter ``values`` for controller joints ``joints``
    (``q0`` [rad]: the initial positions unless ``initial_positions`` gives them);
    ValueError on any bad value."""
    interface = str(values['command_interface'])
    if interface not in COMMAND_INTERFACES:
        raise ValueError(f'command_interface must be one of {list(COMMAND_INTERFACES)}, '
                         f'got {interface!r}')
    preempted = str(values['preempted_goal_status'])
    if preempted not in PREEMPTED_STATUSES:
        raise ValueError(f'preempted_goal_status must be one of {list(PREEMPTED_STATUSES)}')
    name = str(values['controller_name']).strip('/')
    if not name:
        raise ValueError('controller_name must not be empty')
    rates = {key: _rate(values, key, key not in ('update_rate', 'joint_states_rate',
                                                 'action_monitor_rate', 'real_time_factor'))
             for key in ('update_rate', 'joint_states_rate', 'state_publish_rate',
                         'action_monitor_rate', 'clock_rate', 'ground_truth_rate',
                         'tracker_rate', 'real_time_factor')}
    step = float(values['physics_step'])
    if not (0 < step <= 0.01):
        raise ValueError(f'physics_step must be in (0, 0.01] s, got {step!r}')
    period = int(1e9 / rates['update_rate'])
    substeps = period / (step * NS)
    if round(substeps) < 1 or abs(substeps - round(substeps)) > 1e-6:
        raise ValueError(f'the update period {period / NS:g} s must be a whole multiple of '
                         f'physics_step {step:g} s')
    if rates['action_monitor_rate'] < 0.1:
        raise ValueError('action_monitor_rate must be >= 0.1 Hz (the JTC\'s bound)')
    goal_time = float(values['constraints.goal_time'])
    stopped = float(values['constraints.stopped_velocity_tolerance'])
    trajectory = {j: float(values[f'constraints.{j}.trajectory']) for j in joints}
    goal = {j: float(values[f'constraints.{j}.goal']) for j in joints}
    tolerances = tol.default_tolerances(joints, trajectory, goal, goal_time, stopped)
    gains = PidGains.of(len(joints), **{
        key: [float(values[f'gains.{j}.{key}']) for j in joints] for key in GAIN_NAMES})
    if interface == 'effort' and not np.all(gains.p > 0):
        raise ValueError('the effort interface needs gains.<joint>.p > 0 for every joint '
                         '(the JTC default 0 leaves the arm limp): see config/*_jtc_arm.yaml')
    error = float(values['gravity_model_error'])
    tau = float(values['position_time_constant'])
    if not (np.isfinite(error) and error > -1) or not (np.isfinite(tau) and tau >= 0):
        raise ValueError('gravity_model_error must be > -1 and position_time_constant >= 0')
    initial = [float(v) for v in values['initial_positions']]
    if initial and len(initial) != len(joints):
        raise ValueError(f'initial_positions must be empty or give {len(joints)} values')
    return ArmConfig(
        controller_name=name, joint_states_topic=str(values['joint_states_topic']),
        command_interface=interface, physics_step=step,
        allow_partial_joints_goal=bool(values['allow_partial_joints_goal']),
        allow_nonzero_velocity_at_trajectory_end=bool(
            values['allow_nonzero_velocity_at_trajectory_end']),
        preempted_goal_status=preempted, tolerances=tolerances, gains=gains,
        gravity_compensation=bool(values['gravity_compensation']),
        gravity_model_error=error, position_time_constant=tau,
        initial_positions=np.array(initial if initial else q0, dtype=float), **rates)


# name: (default, description); the per-joint constraints.* and gains.* are declared apart
ARM_PARAMETERS = {
    'controller_name': ('arm_controller', 'The JTC\'s name: its action, topics and service '
                                          'live under it.'),
    'joint_states_topic': ('/joint_states', 'Where the joint states are published.'),
    'command_interface': ('position', "'position' (an ideal position-controlled joint) or "
                                      "'effort' (the JTC's PID into torque)."),
    'update_rate': (500.0, 'The controller update rate [Hz] (controller_manager '
                           'update_rate).'),
    'physics_step': (0.001, 'The true robot\'s integration step [s]; the update period a '
                            'whole multiple of it.'),
    'joint_states_rate': (500.0, 'Rate of the joint states [Hz] (joint_state_broadcaster).'),
    'state_publish_rate': (0.0, 'Rate of controller_state [Hz]; 0: every update, as the '
                                'Jazzy JTC.'),
    'action_monitor_rate': (20.0, 'Rate of the action feedback and result delivery [Hz].'),
    'clock_rate': (200.0, 'Rate of /clock [Hz of the arm\'s clock] when real_time_factor '
                          'is not 1.'),
    'ground_truth_rate': (50.0, 'Rate of jtc_arm/ground_truth [Hz]; 0: none.'),
    'tracker_rate': (0.0, 'Rate of jtc_arm/tracker [Hz] (the true tip plus noise of sigma '
                          'endpoint_noise); 0: no tracker.'),
    'real_time_factor': (1.0, 'Speed against the wall clock; other than 1: /clock is '
                              'published, and every stamp is on it.'),
    'allow_partial_joints_goal': (False, 'Accept goals naming only some joints (the others '
                                         'hold).'),
    'allow_nonzero_velocity_at_trajectory_end': (False, 'Accept a last point whose '
                                                        'velocity is not zero.'),
    'preempted_goal_status': ('aborted', "A goal preempted by a new one ends 'aborted' "
                                         "(INVALID_GOAL, Jazzy >= 4.41.0) or 'canceled' "
                                         "(empty result, before)."),
    'constraints.goal_time': (0.0, 'Default goal time tolerance [s]; 0: a goal outside its '
                                   'goal tolerance waits forever.'),
    'constraints.stopped_velocity_tolerance': (tol.DEFAULT_STOPPED_VELOCITY_TOLERANCE,
                                               'Goal velocity tolerance [rad/s] (checked on '
                                               'the effort interface only).'),
    'gravity_compensation': (True, 'Effort interface: the hardware adds the nominal '
                                   'model\'s gravity torque.'),
    'gravity_model_error': (0.05, 'Effort interface: the compensated gravity is the '
                                  'nominal one times (1 + this).'),
    'position_time_constant': (0.0, 'Position interface: first-order servo time constant '
                                    '[s]; 0: the command is reached each update.'),
    'initial_positions': ([0.0], 'Initial joint positions [rad] in joint_names order; the '
                                 'default [0.0]: the task\'s q0.'),
}


def declare_arm(node, setup):
    """The jtc_arm's own parameters declared on ``node`` and checked for ``setup`` (the
    task's): its :class:`ArmConfig` and the true robot's scenario (validated); ValueError
    with the reason. The node's start-up uses it, and ``paramlearn up`` before it starts any
    node (a stand-in ``node`` answering the params file's values)."""
    robot = setup.robot
    joints = list(robot.joint_names)
    values = {}
    for name, (default, description) in ARM_PARAMETERS.items():
        values[name] = declare(node, name, default, description)
    initial = [float(v) for v in values['initial_positions']]
    if initial == [0.0]:  # the default: q0
        initial = []
    names = list(node.get_parameter('joint_names').value)
    if initial and len(initial) != len(names):
        raise ValueError(f'initial_positions must give {len(names)} values')
    values['initial_positions'] = (robot.vector(dict(zip(names, initial))) if initial
                                   else [])
    for joint in joints:
        for kind, text in (('trajectory', 'path'), ('goal', 'goal')):
            key = f'constraints.{joint}.{kind}'
            values[key] = declare(node, key, 0.0, f'Default {text} position tolerance '
                                  f'of {joint} [rad]; 0: not checked.')
        for gain in GAIN_NAMES:
            key = f'gains.{joint}.{gain}'
            values[key] = declare(node, key, float(GAIN_DEFAULTS.get(gain, 0.0)),
                                  f'Effort interface: PID {gain} of {joint}.')
    scenario = {}
    for name, (default, kind) in SCENARIO_SPEC.items():
        default = DEFAULT_ENGINE if name == 'engine' else default
        scenario[name] = node.declare_parameter(name, default, ParameterDescriptor(
            description=SCENARIO_HELP[name], dynamic_typing=kind.endswith('vector'))
        ).value
    config = arm_config(values, joints, setup.q0)
    if not robot.within_limits(config.initial_positions):
        raise ValueError('initial_positions are outside the joint limits')
    check_scenario(scenario, robot.nq)  # its reason now (TrueRobot.from_scenario checks too)
    return config, scenario


class _GoalRun:
    """An accepted goal: its handle, its end (``done``, ``outcome`` = (status, code,
    text)) and the latest feedback snapshot."""

    def __init__(self, handle):
        self.handle = handle
        self.done = threading.Event()
        self.outcome = None
        self.feedback = None


class ArmPlant:
    """The true robot's state, stepped by the arm's loop (one thread), and its sensors."""

    def __init__(self, true_robot, nominal, config, locked):
        self.robot = true_robot
        self.plant = true_robot.plant
        self.nominal = nominal
        self.config = config
        self.locked = locked
        n = nominal.nq
        self.q = np.array(config.initial_positions, dtype=float)
        self.qd = np.zeros(n)
        self.qdd = np.zeros(n)
        scenario = true_robot.scenario
        self.h = config.update_period_ns / config.substeps / NS
        self.encoder_noise = float(scenario['encoder_noise'])
        self.torque_noise = float(scenario['torque_noise'])
        self.endpoint_noise = float(scenario['endpoint_noise'])
        self.rng = np.random.default_rng(int(scenario['noise_seed']))
        self.q_meas, self.qd_meas = self.q.copy(), self.qd.copy()
        self.filter = [self.qd.copy(), self.qd.copy()]
        cutoff = float(scenario['velocity_filter'])
        self.filter_a = np.exp(-2 * np.pi * cutoff * self.h) if cutoff > 0 else 0.0
        if self.encoder_noise > 0 and cutoff >= 0.5 / self.h:
            raise ValueError(f'velocity_filter {cutoff:g} Hz must be below the Nyquist '
                             f'frequency {0.5 / self.h:g} Hz of the physics step')
        lag = float(scenario['torque_lag'])
        self.lag_a = np.exp(-self.h / lag) if lag > 0 else 0.0
        delay = int(round(float(scenario['torque_delay']) / self.h))
        self.effort_limit = np.where(self.plant.effort_limit > 0, self.plant.effort_limit,
                                     np.inf)
        self.applied = self.gravity(self.q) if config.effort else np.zeros(n)
        self.delayed = collections.deque([self.applied.copy()] * delay)
        self.tau = self.applied.copy()  # what the joints get [N m]
        self.engine = true_robot.engine
        if self.engine is not None:
            self.engine.model.opt.timestep = self.h  # one mj_step: one physics step
            dofs = list(self.engine.dofs)  # a slice where contiguous: faster to index
            contiguous = dofs == list(range(dofs[0], dofs[0] + len(dofs)))
            self.dofs = slice(dofs[0], dofs[0] + len(dofs)) if contiguous else dofs
            self.rubs = bool(np.any(self.engine.coulomb))
            if self.rubs:  # the Coulomb friction's slope as damping, implicit in MuJoCo
                model = self.engine.model
                model.opt.integrator = self.engine._mujoco.mjtIntegrator.mjINT_IMPLICITFAST
                self.damping = model.dof_damping[self.dofs].copy()
        if config.effort and self.engine is None and np.any(self.plant.coulomb_friction):
            raise ValueError('coulomb_friction on the effort interface needs engine mujoco '
                             '(an explicit step of the smoothed friction is unstable)')
        self.outside = np.zeros(n, dtype=bool)

    def gravity(self, q):
        """The hardware's gravity compensation [N m] at the measured ``q``."""
        if not self.config.gravity_compensation:
            return np.zeros(self.nominal.nq)
        zero = np.zeros(self.nominal.nq)
        return (1.0 + self.config.gravity_model_error) * self.nominal.inverse_dynamics(
            q, zero, zero)

    def step_position(self, start, command, fraction):
        """One physics step of the position interface towards ``command`` [rad] from
        ``start`` (the positions at the update), ``fraction`` of the period done after it."""
        previous = self.q
        tau = self.config.position_time_constant
        if tau == 0:
            self.q = start + fraction * (command - start)
        else:
            self.q = command + (previous - command) * np.exp(-self.h / tau)
        qd = (self.q - previous) / self.h
        self.qdd = (qd - self.qd) / self.h
        self.qd = qd
        self._measure()

    def step_effort(self, command):
        """One physics step of the effort interface with the JTC's ``command`` [N m]."""
        wanted = command + self.gravity(self.q_meas)
        if self.delayed:
            self.delayed.append(wanted)
            wanted = self.delayed.popleft()
        self.applied = (self.lag_a * self.applied + (1.0 - self.lag_a) * wanted
                        if self.lag_a else wanted)
        self.tau = np.minimum(np.maximum(self.applied, -self.effort_limit), self.effort_limit)
        qd_before = self.qd
        if self.engine is None:
            self.qdd = self.plant.forward_dynamics(self.q, self.qd, self.tau)
            self.q = self.q + self.h * self.qd + 0.5 * self.h ** 2 * self.qdd
            self.qd = self.qd + self.h * self.qdd
        else:
            engine, mujoco = self.engine, self.engine._mujoco
            dofs = self.dofs
            force = self.tau
            if self.rubs:
                # c tanh(qd' / v) ~ c tanh(qd / v) + k (qd' - qd), k = c / v sech^2(qd / v):
                # k as joint damping, which MuJoCo's implicit integrator takes at the step's
                # end velocity (explicitly, k h / M > 2 on light joints: it chatters)
                velocity = engine.coulomb_velocity
                shape = np.tanh(self.qd / velocity)
                slope = engine.coulomb / velocity * (1.0 - shape ** 2)  # sech^2: no overflow
                engine.model.dof_damping[dofs] = self.damping + slope
                force = self.tau - engine.coulomb * shape + slope * self.qd
            data = engine.data
            data.qpos[dofs], data.qvel[dofs] = self.q, self.qd
            data.qfrc_applied[dofs] = force
            mujoco.mj_step(engine.model, data)
            self.q, self.qd = data.qpos[dofs].copy(), data.qvel[dofs].copy()
            self.qdd = (self.qd - qd_before) / self.h
        if not np.all(np.isfinite(self.q)) or not np.all(np.isfinite(self.qd)):
            raise FloatingPointError('the arm\'s motion diverged')
        self._measure()

    def _measure(self):
        if self.encoder_noise <= 0:
            self.q_meas, self.qd_meas = self.q, self.qd
            return
        previous = self.q_meas
        self.q_meas = self.q + self.encoder_noise * self.rng.standard_normal(len(self.q))
        raw = (self.q_meas - previous) / self.h
        a = self.filter_a
        self.filter[0] = a * self.filter[0] + (1 - a) * raw
        self.filter[1] = a * self.filter[1] + (1 - a) * self.filter[0]
        self.qd_meas = self.filter[1]

    def efforts(self):
        """The joint torques a joint_state_broadcaster reports [N m]: the applied ones
        (effort interface) or the true robot's inverse dynamics (position interface)."""
        tau = (self.tau if self.config.effort
               else self.plant.inverse_dynamics(self.q, self.qd, self.qdd))
        if self.torque_noise > 0:
            tau = tau * (1.0 + self.torque_noise * self.rng.standard_normal(len(tau)))
        return tau

    def true_tip(self):
        """The true tip position [m] in the base frame."""
        return self.plant.tip_position(self.q)

    def tracked_tip(self):
        tip = self.true_tip()
        if self.endpoint_noise > 0:
            tip = tip + self.endpoint_noise * self.rng.standard_normal(3)
        return tip

    def limit_report(self):
        """Joints that have just left their position limits (names), once per excursion."""
        outside = (self.q < self.plant.lower) | (self.q > self.plant.upper)
        new = outside & ~self.outside
        self.outside = outside
        return [self.plant.joint_names[j] for j in np.flatnonzero(new)]


def _point(positions=None, velocities=None, accelerations=None, effort=None,
           time_from_start_ns=None):
    point = JointTrajectoryPoint()
    for name, values in (('positions', positions), ('velocities', velocities),
                         ('accelerations', accelerations), ('effort', effort)):
        if values is not None:
            setattr(point, name, [float(v) for v in values])
    if time_from_start_ns is not None:
        point.time_from_start = _duration(time_from_start_ns)
    return point


def _fill(point, positions, velocities=None, accelerations=None):
    """Set a JointTrajectoryPoint's positions (and velocities, accelerations) in place."""
    point.positions = positions.tolist()
    if velocities is not None:
        point.velocities = velocities.tolist()
    if accelerations is not None:
        point.accelerations = accelerations.tolist()


def _duration(ns):
    ns = int(ns)
    return Duration(sec=ns // NS, nanosec=ns % NS)


def _stamp(ns):
    ns = int(ns)
    return Time(sec=ns // NS, nanosec=ns % NS)


def _ns(stamp):
    return int(stamp.sec) * NS + int(stamp.nanosec)


class JtcArmNode(Node):
    """A simulated arm behind a Jazzy joint_trajectory_controller (module docstring)."""

    def __init__(self, **kwargs):
        super().__init__('jtc_arm', **kwargs)
        self.setup = declare_task_setup(self)
        robot = self.setup.robot
        self.joints = list(robot.joint_names)
        self.config, scenario = declare_arm(self, self.setup)
        config = self.config
        self.true_robot = TrueRobot.from_scenario(robot, scenario)
        self.locked = dict(robot.locked_joints)
        self.arm = ArmPlant(self.true_robot, robot, config, self.locked)
        self.base_frame = self.setup.base_frame
        controller = config.controller_name
        self._lock = threading.Lock()
        self._stop = threading.Event()
        group = ReentrantCallbackGroup()
        # the controller's state (guarded by _lock)
        self._new = None  # (TrajectoryPoints, stamp_ns) waiting for the next update
        self._points = None  # the current trajectory's points, stamp, and its start
        self._stamp_ns = 0
        self._trajectory = None
        self._traj_time = 0
        self._holding = True
        self._active = None  # the _GoalRun being executed
        self._runs = {}
        self._tolerances = config.tolerances
        self._i_term = np.zeros(len(self.joints))
        self._command = (np.zeros(len(self.joints)) if config.effort
                         else config.initial_positions.copy())
        self._current = Waypoint(config.initial_positions.copy(), np.zeros(len(self.joints)))
        self._origin_ns = time.time_ns()
        self._sim_ns = 0
        self._new = (hold_points(config.initial_positions, config.effort), 0)
        self._action = ActionServer(
            self, FollowJointTrajectory, f'{controller}/follow_joint_trajectory',
            execute_callback=self._execute, goal_callback=self._on_goal,
            handle_accepted_callback=self._on_accepted, cancel_callback=self._on_cancel,
            callback_group=group)
        self.create_subscription(JointTrajectory, f'{controller}/joint_trajectory',
                                 self._on_topic, 10, callback_group=group)
        self.create_service(QueryTrajectoryState, f'{controller}/query_state',
                            self._on_query, callback_group=group)
        self._state_msg = JointTrajectoryControllerState(joint_names=list(self.joints),
                                                         speed_scaling_factor=1.0)
        self.state_pub = self.create_publisher(JointTrajectoryControllerState,
                                               f'{controller}/controller_state', 10)
        self.joint_states_pub = self.create_publisher(JointState, config.joint_states_topic,
                                                      10)
        self.truth_pub = self.create_publisher(PointStamped, 'jtc_arm/ground_truth', 10)
        self.violations_pub = self.create_publisher(DiagnosticArray, 'jtc_arm/limit_violations',
                                                    VIOLATION_QOS)
        self.limit_violations = 0
        self.tracker_pub = (self.create_publisher(PointStamped, 'jtc_arm/tracker', 10)
                            if config.tracker_rate > 0 else None)
        self.clock_pub = (self.create_publisher(Clock, '/clock', 10)
                          if config.real_time_factor != 1.0 else None)
        self.get_logger().info(
            f'{controller}: {len(self.joints)} joints, {config.command_interface} interface '
            f'at {config.update_rate:g} Hz, x{config.real_time_factor:g} real time; true '
            f'robot: {self.true_robot.describe()}')
        self._thread = threading.Thread(target=self._loop, name='jtc_arm', daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ clock
    def now_ns(self):
        """The arm's clock [ns] (the wall time at start plus the simulated time)."""
        return self._origin_ns + self._sim_ns

    # ------------------------------------------------------------- the loop
    def _loop(self):
        config = self.config
        period = config.update_period_ns
        substeps = config.substeps
        step_ns = period // substeps
        due = {name: 0 for name in ('joint_states', 'state', 'clock', 'truth', 'tracker')}
        intervals = {'joint_states': config.joint_states_rate,
                     'state': config.state_publish_rate, 'clock': config.clock_rate,
                     'truth': config.ground_truth_rate, 'tracker': config.tracker_rate}
        intervals = {k: (int(NS / v) if v > 0 else None) for k, v in intervals.items()}
        if intervals['state'] is None:
            intervals['state'] = period  # every update
        wall_start, sim_start = time.monotonic(), self._sim_ns
        warned = -np.inf
        try:
            while not self._stop.is_set():
                now = self.now_ns()
                with self._lock:
                    state = self._update(now)
                if self._sim_ns >= due['state']:
                    due['state'] = self._sim_ns + intervals['state']
                    self.state_pub.publish(self._state_message(now, *state))
                start = self.arm.q.copy()
                command = self._command.copy()
                for k in range(substeps):
                    if config.effort:
                        self.arm.step_effort(command)
                    else:
                        self.arm.step_position(start, command, (k + 1) / substeps)
                    self._sim_ns += step_ns
                    self._publish_due(due, intervals)
                left = self.arm.limit_report()
                if left:
                    self.get_logger().warning(f'joints {left} left their position limits')
                target = wall_start + (self._sim_ns - sim_start) / NS / config.real_time_factor
                behind = time.monotonic() - target
                if behind < 0:
                    time.sleep(-behind)
                elif behind > (CATCH_UP_LIMIT if self.clock_pub is None
                               else SIM_CLOCK_CATCH_UP_LIMIT):
                    wall_start, sim_start = time.monotonic(), self._sim_ns
                    if self.clock_pub is None:  # on the wall clock: its stamps stay so
                        self._origin_ns += int(behind * NS)
                if behind > LAG_WARNING and time.monotonic() - warned > 10.0:
                    warned = time.monotonic()
                    self.get_logger().warning(
                        f'the arm runs {behind * 1e3:.0f} ms behind x'
                        f'{config.real_time_factor:g} real time (too few cores?)')
        except FloatingPointError as error:
            self.get_logger().error(f'{error}: the arm stops')
            with self._lock:
                if self._active is not None:
                    self._finish(self._active, 'aborted', tol.INVALID_GOAL,
                                 'the simulated arm diverged')
        except Exception as error:  # rclpy shut down under the loop: it ends
            if not self._stop.is_set() and rclpy.ok(context=self.context):
                raise
            self.get_logger().debug(f'loop ends: {error}')

    def _publish_due(self, due, intervals):
        now = self.now_ns()
        sim = self._sim_ns
        if sim >= due['joint_states']:
            due['joint_states'] = sim + intervals['joint_states']
            self.joint_states_pub.publish(self._joint_state_message(now))
        if self.clock_pub is not None and sim >= due['clock']:
            due['clock'] = sim + intervals['clock']
            self.clock_pub.publish(Clock(clock=_stamp(now)))
        if intervals['truth'] is not None and sim >= due['truth']:
            due['truth'] = sim + intervals['truth']
            self.truth_pub.publish(self._point_message(self.arm.true_tip(), now))
        if self.tracker_pub is not None and sim >= due['tracker']:
            due['tracker'] = sim + intervals['tracker']
            self.tracker_pub.publish(self._point_message(self.arm.tracked_tip(), now))

    # ------------------------------------------------------ the controller
    def _update(self, now):
        """One JTC update at ``now`` [ns] (joint_trajectory_controller.cpp ``update``,
        l. 239-582); returns (desired Sample or None, error positions, error velocities)
        for the controller_state."""
        config = self.config
        period = config.update_period_ns
        n = len(self.joints)
        if self._new is not None:  # a new trajectory replaces the current one
            self._points, self._stamp_ns = self._new
            self._new, self._trajectory = None, None
        q, qd = self.arm.q_meas.copy(), self.arm.qd_meas.copy()
        self._current = Waypoint(q, qd, None, self._command.copy() if config.effort else None)
        if self._points is None:
            return None, np.zeros(n), np.zeros(n)
        first_sample = self._trajectory is None
        if first_sample:
            self._trajectory = Trajectory.start(self._points, self._stamp_ns, now,
                                                self._current)
            self._traj_time = now
        else:
            self._traj_time += period
        trajectory = self._trajectory
        desired = trajectory.sample(self._traj_time)
        ahead = trajectory.sample(self._traj_time + period)
        if desired is None or ahead is None:
            return None, np.zeros(n), np.zeros(n)
        before_last_point = ahead.end_index != len(self._points)
        time_difference = (self._traj_time - trajectory.point_time_ns(ahead.start_index)) / NS
        error = desired.positions - q
        error_dot = desired.velocities - qd if config.effort else np.zeros(n)
        outcome = tol.update_outcome(error, error_dot, self._tolerances,
                                     before_last_point=before_last_point,
                                     first_sample=first_sample, holding=self._holding,
                                     time_difference=time_difference)
        if outcome.commands:
            if config.effort:
                self._command, self._i_term = effort_command(
                    config.gains, self._i_term, error, error_dot, period / NS,
                    ahead.velocities, ahead.effort)
            else:
                self._command = ahead.positions.copy()
        active = self._active
        if active is not None:
            active.feedback = (now, q, qd, desired, error, error_dot)
            if outcome.path_violated:
                self._finish(active, 'aborted', tol.PATH_TOLERANCE_VIOLATED,
                             'Aborted due to path tolerance violation')
                self._hold()
            elif outcome.at_end and not outcome.outside_goal:
                self._finish(active, 'succeeded', tol.SUCCESSFUL, 'Goal successfully reached!')
                self._new, self._holding = (self._points.last_point(), 0), True
            elif outcome.at_end and not outcome.within_goal_time:
                self._log_goal_errors(error, error_dot)
                self._finish(active, 'aborted', tol.GOAL_TOLERANCE_VIOLATED,
                             'Aborted due to goal_time_tolerance exceeding by '
                             f'{time_difference:f} seconds')
                self._hold()
        elif outcome.path_violated:
            self.get_logger().error('Holding position due to state tolerance violation')
            self._hold()
        elif outcome.at_end and not outcome.within_goal_time:
            self.get_logger().error('Exceeded goal_time_tolerance: holding position...')
            self._hold()
        return desired, error, error_dot

    def _log_goal_errors(self, error, error_dot):
        """Each joint outside its goal tolerance, with its errors and bounds (the Jazzy
        JTC's "State tolerances failed for joint ..." lines)."""
        bounds = self._tolerances.goal_bounds
        outside = ~tol.within(error, error_dot, None, bounds)  # as update_outcome
        for j in np.flatnonzero(outside):
            self.get_logger().error(
                f'State tolerances failed for joint {self.joints[j]}: position error '
                f'{error[j]:.6g} rad (tolerance {bounds[j, 0]:g}), velocity error '
                f'{error_dot[j]:.6g} rad/s (tolerance {bounds[j, 1]:g})')

    def _hold(self):
        """Hold the measured position (``set_hold_position``); call with _lock held."""
        self._new = (hold_points(self._current.positions, self.config.effort), 0)
        self._holding = True

    def _finish(self, run, status, code, text):
        """End goal ``run`` (call with _lock held); its execute callback delivers it."""
        if status == 'succeeded':  # (rclpy: one severity per call site)
            self.get_logger().info(f'goal {status}: {text}')
        else:
            self.get_logger().warning(f'goal {status}: {text}')
        run.outcome = (status, code, text)
        run.done.set()
        if self._active is run:
            self._active = None

    # ------------------------------------------------------------- interfaces
    def _validate(self, trajectory):
        """None, or why the JTC rejects ``trajectory`` (a JointTrajectory)."""
        points = trajectory.points
        return validate_trajectory(
            trajectory.joint_names, [_ns(p.time_from_start) / NS for p in points],
            [list(p.positions) for p in points], [list(p.velocities) for p in points],
            [list(p.accelerations) for p in points], [list(p.effort) for p in points],
            controller_joints=self.joints, stamp=_ns(trajectory.header.stamp) / NS,
            now=self.now_ns() / NS,
            allow_partial_joints_goal=self.config.allow_partial_joints_goal,
            allow_nonzero_velocity_at_trajectory_end=(
                self.config.allow_nonzero_velocity_at_trajectory_end),
            effort_command_interface=self.config.effort)

    def _points_of(self, trajectory):
        """The TrajectoryPoints of a validated JointTrajectory in the controller's order
        (a partial goal's other joints hold their commanded or measured positions)."""
        points = trajectory.points
        raw = TrajectoryPoints.from_fields(
            [_ns(p.time_from_start) for p in points], [list(p.positions) for p in points],
            [list(p.velocities) for p in points], [list(p.accelerations) for p in points],
            [list(p.effort) for p in points], time_in_ns=True)
        hold = self._command if not self.config.effort else self._current.positions
        return raw.reordered(trajectory.joint_names, self.joints, hold=hold)

    def _on_goal(self, goal):
        if not self._thread.is_alive():  # as a JTC that is not active
            self.get_logger().error("Can't accept new action goals. Controller is not "
                                    'running.')
            return GoalResponse.REJECT
        reason = self._validate(goal.trajectory)
        if reason is not None:
            self.get_logger().error(f'goal rejected: {reason}')
            return GoalResponse.REJECT
        self.get_logger().info('Accepted new action goal')
        return GoalResponse.ACCEPT

    def _on_accepted(self, handle):
        goal = handle.request
        run = _GoalRun(handle)
        with self._lock:
            if self._active is not None:  # preempt_active_goal, l. 1824-1837
                if self.config.preempted_goal_status == 'aborted':
                    self._finish(self._active, 'aborted', tol.INVALID_GOAL,
                                 'Current goal preempted by new incoming action.')
                else:
                    self._finish(self._active, 'preempted', tol.SUCCESSFUL, '')
            points = self._points_of(goal.trajectory)
            self._new = (points, _ns(goal.trajectory.header.stamp))
            self._holding = False
            self._active = run
            self._runs[bytes(handle.goal_id.uuid)] = run
            tolerances, problem = tol.goal_tolerances(
                self.config.tolerances, self.joints, _ns(goal.goal_time_tolerance) / NS,
                [(t.name, t.position, t.velocity, t.acceleration) for t in goal.path_tolerance],
                [(t.name, t.position, t.velocity, t.acceleration) for t in goal.goal_tolerance])
            self._tolerances = tolerances
        if problem:
            self.get_logger().error(problem)
        self._check_limits(points, 'action goal')
        handle.execute()

    def _on_cancel(self, handle):
        with self._lock:
            run = self._active
            if run is not None and bytes(run.handle.goal_id.uuid) == bytes(handle.goal_id.uuid):
                self.get_logger().info('Canceling active action goal because cancel '
                                       'callback received.')
                self._finish(run, 'canceled', tol.SUCCESSFUL, '')
                self._hold()
        return CancelResponse.ACCEPT

    def _on_topic(self, trajectory):
        reason = self._validate(trajectory)
        if reason is not None:
            self.get_logger().error(f'trajectory on the topic dropped: {reason}')
            return
        with self._lock:
            points = self._points_of(trajectory)
            self._new = (points, _ns(trajectory.header.stamp))
            self._holding = False
        self._check_limits(points, 'topic trajectory')

    def _check_limits(self, points, source):
        """Report a trajectory whose points break the URDF's position or velocity limits."""
        robot = self.setup.robot
        reason = check_joint_limits(
            points.positions, points.velocities[points.has_velocities], joint_names=self.joints,
            lower=robot.lower, upper=robot.upper, velocity_limit=robot.velocity_limit)
        if reason is None:
            return
        self.limit_violations += 1
        self.get_logger().error(f'the {source} breaks a limit (executed all the same): {reason}')
        self.violations_pub.publish(diagnostic(
            'jtc_arm', 'error', 'limit violation',
            {'count': self.limit_violations, 'source': source, 'reason': reason},
            _stamp(self.now_ns()), self.setup.robot_name))

    def _execute(self, handle):
        """Deliver the goal's feedback at action_monitor_rate and its end (the JTC's goal
        handle timer, ``RealtimeServerGoalHandle::runNonRealtime``)."""
        run = self._runs.get(bytes(handle.goal_id.uuid))
        result = FollowJointTrajectory.Result()
        if run is None:
            handle.abort()
            return result
        period = 1.0 / (self.config.action_monitor_rate * self.config.real_time_factor)
        sent = None
        while not run.done.wait(period):
            if self._stop.is_set() or not rclpy.ok(context=self.context):
                self._conclude(handle, 'aborted')
                return result
            snapshot = run.feedback
            if snapshot is not None and snapshot is not sent:
                sent = snapshot
                handle.publish_feedback(self._feedback_message(*snapshot))
        self._runs.pop(bytes(handle.goal_id.uuid), None)
        status, code, text = run.outcome
        result.error_code, result.error_string = int(code), text
        self._conclude(handle, status)
        return result

    def _conclude(self, handle, status):
        """Give the goal its terminal state for ``status`` ('succeeded', 'aborted',
        'canceled' or 'preempted'); nothing where the node is stopping or shut down
        meanwhile (its action server destroyed, or gone with its context: there is no one
        to tell; rclpy raises RCLError or InvalidHandle, both RuntimeErrors)."""
        try:
            self._terminal_state(handle, status)
        except RuntimeError:
            if rclpy.ok(context=self.context) and not self._stop.is_set():
                raise

    def _terminal_state(self, handle, status):
        """The goal handle's transition for ``status`` (rclpy's, as the JTC's)."""
        if status == 'succeeded':
            handle.succeed()
        elif status == 'aborted':
            handle.abort()
        else:  # canceled by a request, or preempted as before Jazzy 4.41.0
            if status == 'canceled':
                deadline = time.monotonic() + CANCEL_WAIT
                while not handle.is_cancel_requested and time.monotonic() < deadline:
                    time.sleep(0.001)  # the cancel request's state follows its callback
            if not handle.is_cancel_requested:
                # rclpy offers no public EXECUTING -> CANCELED: the rcl state machine
                # needs CANCEL_GOAL first, as rclcpp_action's goal handle destructor does
                handle._update_state(rclpy.action.server.GoalEvent.CANCEL_GOAL)
            handle.canceled()

    def _on_query(self, request, response):
        response.name = list(self.joints)
        with self._lock:
            trajectory = self._trajectory
            current = self._current
        response.position = [float(v) for v in current.positions]
        response.velocity = [float(v) for v in current.velocities]
        if trajectory is None:
            response.success, response.message = False, 'no trajectory'
            return response
        sample = trajectory.sample(_ns(request.time))
        if sample is None:
            response.success = False
            response.message = 'time before the trajectory\'s start'
        elif sample.end_index == len(trajectory.points):
            response.success = False
            response.message = 'time after the trajectory\'s end'
        else:
            response.success = True
            response.position = [float(v) for v in sample.positions]
            response.velocity = [float(v) for v in sample.velocities]
            response.acceleration = [float(v) for v in sample.accelerations]
        return response

    # ---------------------------------------------------------------- messages
    def _joint_state_message(self, now):
        message = JointState()
        message.header.stamp = _stamp(now)
        arm = self.arm
        message.name = self.joints + list(self.locked)
        message.position = arm.q_meas.tolist() + [float(v) for v in self.locked.values()]
        message.velocity = arm.qd_meas.tolist() + [0.0] * len(self.locked)
        message.effort = arm.efforts().tolist() + [0.0] * len(self.locked)
        return message

    def _point_message(self, tip, now):
        message = PointStamped()
        message.header.stamp = _stamp(now)
        message.header.frame_id = self.base_frame
        message.point.x, message.point.y, message.point.z = (float(v) for v in tip)
        return message

    def _state_message(self, now, desired, error, error_dot):
        """The controller_state (``publish_state``, l. 1351-1383), filled into one message
        kept for the purpose (the loop thread's alone: publishing copies it)."""
        message = self._state_msg
        message.header.stamp = _stamp(now)
        current = self._current
        if desired is not None:
            _fill(message.reference, desired.positions, desired.velocities,
                  desired.accelerations)
            elapsed = self._traj_time - self._trajectory.start_ns
            message.reference.time_from_start = _duration(elapsed)
        _fill(message.feedback, current.positions, current.velocities)
        _fill(message.error, error, error_dot)
        if self.config.effort:
            message.output.effort = self._command.tolist()
        else:
            message.output.positions = self._command.tolist()
        return message

    def _feedback_message(self, now, q, qd, desired, error, error_dot):
        feedback = FollowJointTrajectory.Feedback()
        feedback.header.stamp = _stamp(now)
        feedback.joint_names = list(self.joints)
        feedback.actual = _point(q, qd)
        feedback.desired = _point(desired.positions, desired.velocities,
                                  desired.accelerations, desired.effort)
        feedback.error = _point(error, error_dot)
        return feedback

    def destroy_node(self):
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        with self._lock:
            for run in list(self._runs.values()):
                if run.outcome is None:
                    run.outcome = ('aborted', tol.INVALID_GOAL, 'the arm shut down')
                run.done.set()
        super().destroy_node()


def _executor():
    return MultiThreadedExecutor(num_threads=EXECUTOR_THREADS)


def main(args=None):
    run_node(JtcArmNode, args, _executor)


if __name__ == '__main__':
    main()
