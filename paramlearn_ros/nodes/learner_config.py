"""The learner's parameters as one typed, validated configuration.

:data:`LEARNER_PARAMETERS` names every parameter of the ``learner`` node with its typed
default and description (as a ros2_controllers parameter file does); :func:`declare_learner`
declares them on a node and returns a :class:`LearnerConfig`, whose construction checks every
value (``ValueError`` with the parameter's name: the node fails fast at start).
"""

from dataclasses import dataclass, field

import numpy as np
from rclpy.parameter import Parameter

from ..core.learning.paper import FEASIBLE_METHODS
from .joint_trajectory_channel import JointTrajectoryBackend
from .ros_common import declare

METHODS = ('ours', 'plain', 'paper')
COLD_STARTS = ('feedback', 'initial_theta')
TRIAL_BACKENDS = ('simulator', 'joint_trajectory')

# The joint_trajectory backend's defaults are JointTrajectoryBackend's (it documents each).
_JT = {name: spec.default for name, spec in JointTrajectoryBackend.__dataclass_fields__.items()}
# name -> (default, description): each default once, here (LearnerConfig and SimulatorBackend
# take theirs from it, the joint_trajectory backend's from JointTrajectoryBackend);
# initial_theta's default is d zeros (see declare_learner).
LEARNER_PARAMETERS = {
    'method': ('ours', "'ours' (global plan, measured corrections), 'plain' (endpoint "
                       "learning from the model optimum) or 'paper' (gradient feasibility, "
                       'then gradient projection).'),
    'feasible_method': ('gradient', f'Positional algorithm of the paper method: '
                                    f'{", ".join(FEASIBLE_METHODS)}.'),
    'endpoint_tolerance': (1e-4, 'Converged when the measured endpoint error is below [m].'),
    'endpoint_noise': (0.0, "Sigma per axis of the endpoint sensor's readings [m]: 'ours' "
                            "and 'plain' judge the endpoint error against it (a tracker's "
                            'endpoint averages the readings in settle_window: sigma / '
                            'sqrt(n); docs/method.md: the tolerance and sensor noise).'),
    'max_trials': (30, 'Trials allowed per goal.'),
    'trial_timeout': (5.0, 'Wait for the simulator per trial [s].'),
    'query_timeout': (1.0, 'Wait for the knowledge store [s].'),
    'initial_theta': (None, 'theta0 for a cold start without knowledge.'),
    'cold_start': ('feedback', "Without knowledge: 'feedback' (curve fit of a feedback "
                               "controller, §3.2.2) or 'initial_theta'."),
    'random_starts': (32, 'Random seeds of the global plan on a cold start.'),
    'warm_random_starts': (4, 'Random seeds added when knowledge is available (the neighbours '
                              'alone can seed a worse local optimum on a robot unlike its '
                              'model).'),
    'queue_size': (16, 'Goals waiting beyond this are rejected.'),
    'feedforward_period': (0.01, 'Knot spacing of the published feedforward [s].'),
    'step': (0.001, "The simulator's control step [s]."),
    'kp': (0.0, "The simulator's PD stiffness [1/s^2]."),
    'kd': (0.0, "The simulator's PD damping [1/s]."),
    'robot_memory_file': ('', "Where 'ours' keeps what the robot taught it (identified plant, "
                              'aim offsets) across restarts, saved after every goal; one file '
                              "per robot and controller; '' keeps it in memory only."),
    'outbox_file': ('', 'Local SQLite file of learned tasks the knowledge store has not '
                        'acknowledged, sent again with backoff until it does (stored: pending '
                        "meanwhile); '' sends each once."),
    'reply_tolerance': (0.05, "A trial's endpoint may differ from the model FK of its reported "
                              'final joints by this fraction of the reach (the true robot '
                              'differs from the model).'),
    'trial_backend': ('simulator', "Where trials run: 'simulator' (our simulator node's "
                                   "feedforward protocol) or 'joint_trajectory' (a ros2_control "
                                   'joint_trajectory_controller: FollowJointTrajectory goals).'),
    # joint_trajectory backend (JointTrajectoryBackend documents each)
    'controller': (_JT['controller'],
                   'The joint_trajectory_controller: its follow_joint_trajectory action is under '
                   'this name.'),
    'joint_states_topic': (_JT['joint_states_topic'],
                           'sensor_msgs/JointState of the arm (joints matched by name).'),
    'trajectory_period': (_JT['trajectory_period'],
                          'Spacing of the trajectory points sent to the controller [s].'),
    'goal_time_tolerance': (_JT['goal_time_tolerance'],
                            'The goal_time_tolerance of every goal [s], > 0 (0 would be the '
                            "controller's default: never checked)."),
    'goal_position_tolerance': (_JT['goal_position_tolerance'],
                                'Goal position tolerance per joint [rad] sent with every goal (a '
                                "Jazzy JTC's default 0 checks nothing)."),
    'path_position_tolerance': (_JT['path_position_tolerance'],
                                'Path position tolerance per joint [rad] sent with every goal (0: '
                                'not checked).'),
    'server_timeout': (_JT['server_timeout'],
                       'Wait for the action server and for its goal response [s].'),
    'endpoint_source': (_JT['endpoint_source'],
                        "'joint_states' (FK of the measured joints) or 'endpoint_topic' (an "
                        "external tracker's PointStamped in the base frame)."),
    'endpoint_topic': (_JT['endpoint_topic'],
                       "The tracker's topic with endpoint_source 'endpoint_topic'."),
    'endpoint_time': (_JT['endpoint_time'],
                      "'settled' (the arm has stopped) or 'at_final_time' (the paper's: the joint "
                      'states at T).'),
    'settle_velocity': (_JT['settle_velocity'],
                        'Settled: every |qd| below this over settle_window [rad/s] (an arm '
                        'creeping faster moves its tip by more than the 1e-4 m tolerance within a '
                        'second).'),
    'settle_window': (_JT['settle_window'],
                      'Settled: the window [s] (the endpoint averages over it).'),
    'settle_timeout': (_JT['settle_timeout'],
                       'Settling ends at the latest this long after T [s].'),
    'reset_duration': (_JT['reset_duration'],
                       'Duration of the rest-to-rest move back to q0 between trials [s].'),
    'reset_tolerance': (_JT['reset_tolerance'],
                        'No reset move when every joint is this close to q0 [rad].'),
    'acceleration_limit': (_JT['acceleration_limit'],
                           'Largest |qdd| sent to the arm [rad/s^2] (0: none; position and '
                           'velocity limits come from the URDF).'),
    'workspace_bounds': (None, "The tip's box in the base frame [m]: [x_min, x_max, y_min, "
                               'y_max, z_min, z_max]; unset or empty: none.'),
    'dry_run': (_JT['dry_run'],
                "Plan and check every trajectory, send nothing (each trial reports the model's "
                'prediction).'),
    'reset_early': (_JT['reset_early'],
                    'Start the reset to q0 as soon as a trial is measured, while the learner plans'
                    " the next trial (the arm also returns to q0 after a goal's last trial); "
                    'false: reset just before each trial.'),
}
JOINT_TRAJECTORY_PARAMETERS = tuple(JointTrajectoryBackend.__dataclass_fields__)


def _default(name):
    """The default of the learner parameter ``name`` (LEARNER_PARAMETERS)."""
    return LEARNER_PARAMETERS[name][0]


@dataclass(frozen=True)
class SimulatorBackend:
    """What the learner knows of the simulator's controller and how it checks its replies.

    ``step`` is the simulator's control step [s], ``kp`` [1/s^2] and ``kd`` [1/s] its PD
    gains on the reference; ``reply_tolerance`` the fraction of the reach by which a trial's
    endpoint may differ from the model FK of its reported final joints."""

    step: float = _default('step')
    kp: float = _default('kp')
    kd: float = _default('kd')
    reply_tolerance: float = _default('reply_tolerance')


@dataclass(frozen=True)
class LearnerConfig:
    """The learner node's parameters, checked on construction (see LEARNER_PARAMETERS for
    each one's meaning and unit)."""

    method: str = _default('method')
    feasible_method: str = _default('feasible_method')
    endpoint_tolerance: float = _default('endpoint_tolerance')
    endpoint_noise: float = _default('endpoint_noise')
    max_trials: int = _default('max_trials')
    trial_timeout: float = _default('trial_timeout')
    query_timeout: float = _default('query_timeout')
    initial_theta: np.ndarray = field(default_factory=lambda: np.zeros(0))
    cold_start: str = _default('cold_start')
    random_starts: int = _default('random_starts')
    warm_random_starts: int = _default('warm_random_starts')
    queue_size: int = _default('queue_size')
    feedforward_period: float = _default('feedforward_period')
    robot_memory_file: str = _default('robot_memory_file')
    outbox_file: str = _default('outbox_file')
    trial_backend: str = _default('trial_backend')
    simulator: SimulatorBackend = SimulatorBackend()
    joint_trajectory: JointTrajectoryBackend = JointTrajectoryBackend()
    dim: int = 0  # the structure's parameter count d

    def __post_init__(self):
        if self.trial_backend not in TRIAL_BACKENDS:
            raise ValueError(f'trial_backend must be one of {TRIAL_BACKENDS}, got '
                             f'{self.trial_backend!r}')
        if self.method not in METHODS:
            raise ValueError(f'method must be one of {METHODS}, got {self.method!r}')
        if self.feasible_method not in FEASIBLE_METHODS:
            raise ValueError(f'feasible_method must be one of {FEASIBLE_METHODS}')
        if self.cold_start not in COLD_STARTS:
            raise ValueError(f'cold_start must be one of {COLD_STARTS}')
        if self.cold_start == 'initial_theta' and len(self.initial_theta) != self.dim:
            raise ValueError(f'initial_theta needs {self.dim} values')
        positive = {'endpoint_tolerance': self.endpoint_tolerance,
                    'max_trials': self.max_trials, 'trial_timeout': self.trial_timeout,
                    'query_timeout': self.query_timeout, 'queue_size': self.queue_size,
                    'feedforward_period': self.feedforward_period,
                    'reply_tolerance': self.simulator.reply_tolerance}
        bad = [name for name, value in positive.items() if not value > 0]
        if bad or self.random_starts < 0 or self.warm_random_starts < 0:
            raise ValueError(f'parameters must be positive: {bad or "random starts"}')
        if not (np.isfinite(self.endpoint_noise) and self.endpoint_noise >= 0):
            raise ValueError(f'endpoint_noise must be >= 0 [m], got {self.endpoint_noise!r}')


def declare_learner(node, dim):
    """Declare the learner's parameters on ``node`` (``dim``: the structure's d, the size of
    initial_theta's default) and return them as a checked :class:`LearnerConfig`."""
    values = {}
    for name, (default, description) in LEARNER_PARAMETERS.items():
        if name == 'initial_theta':
            default = [0.0] * dim
        elif name == 'workspace_bounds':  # typed, no default: an empty list has no type
            default = Parameter.Type.DOUBLE_ARRAY
        values[name] = declare(node, name, default, description)
    simulator = SimulatorBackend(
        **{name: values.pop(name) for name in ('step', 'kp', 'kd', 'reply_tolerance')})
    joint_trajectory = {name: values.pop(name) for name in JOINT_TRAJECTORY_PARAMETERS}
    joint_trajectory['workspace_bounds'] = tuple(joint_trajectory['workspace_bounds'] or ())
    values['initial_theta'] = np.array(values['initial_theta'])
    return LearnerConfig(**values, simulator=simulator,
                         joint_trajectory=JointTrajectoryBackend(**joint_trajectory), dim=dim)
