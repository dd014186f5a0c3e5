"""What the three nodes share: task parameters and message conversions at the boundary.

Conventions (README "The ROS graph" documents them for users):

- theta entries are named ``<joint>/<family>/<k>``, the k-th basis coefficient of that joint
  (:func:`theta_labels`): QueryKnowledge and StoreTask carry these names with the values.
- Ids: the ``header.stamp`` of a goal on the topic or of a trial is its id; :func:`stamp_id`
  prints it. Helpers without Pinocchio live in :mod:`.ros_messages` (re-exported here).
"""

import signal
import sys

import numpy as np
import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy._rclpy_pybind11 import RCLError
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from . import cdr
from ..core.knowledge.persistence import StorageError
from ..core.knowledge.tasks import KnowledgeError
from .diagnostics import diagnostic  # noqa: F401 (re-exported with the conversions)
from .dds_profile import use_discovery_profile
from .ros_messages import (  # noqa: F401 (re-exported: the nodes' conversions in one place)
    StampSequence, diagnostic_values, goal_coordinates, point_message, stamp_id, stamp_key)
from ..core.config import TASK_PARAMETERS, build_setup
from ..core.structure.basis import Structure
from ..core.sim.simulation import Reference, TrialRecord
from .supervision import configuration_error, die_with_parent, hang_up, spin

# What a node's constructor raises for a configuration it refuses (parameters validated,
# their types, files named by them, a database that is not ours).
CONFIGURATION_ERRORS = (ValueError, FileNotFoundError, KnowledgeError,
                        InvalidParameterTypeException, InvalidParameterValueException)

# The simulator's per-trial replies (trial_record, trial_state, endpoint, simulator/status,
# simulator/ground_truth):
# reliable and kept for subscribers that match late, so a watcher whose subscription is
# matched after a trial was published still receives it. Volatile subscribers (the learner)
# are compatible.
TRIAL_REPLY_QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
TRIAL_REPLY_TOPICS = ('trial_record', 'trial_state', 'endpoint', 'simulator/status',
                      'simulator/ground_truth')


def declare(node, name, default, description):
    """Declare a typed parameter with a description and return its value."""
    return node.declare_parameter(
        name, default, ParameterDescriptor(description=description)).value


def declare_task_setup(node):
    """Declare the shared task parameters and build the :class:`TaskSetup` (fail fast)."""
    values = {name: declare(node, name, default, description)
              for name, (default, description) in TASK_PARAMETERS.items()}
    return build_setup(values)


# ---------------------------------------------------------------- points
def task_point(message, axes):
    """The task coordinates of a PointStamped along ``axes`` [m]."""
    return np.array([getattr(message.point, a) for a in axes], dtype=float)


# ------------------------------------------------------------- theta names
def theta_labels(joint_names, structure):
    """Names of theta's entries: ``<joint>/<family>/<k>``, the k-th basis coefficient."""
    return [f'{joint}/{structure.family}/{k}' for joint in joint_names
            for k in range(structure.size)]


def theta_from_named(values, joint_names, T):
    """(Structure, theta) of the ``<joint>/<family>/<k>`` entries of {name: value}.

    The family and size are read from the names; ValueError unless every joint has the
    same contiguous coefficients 0 .. size-1 of one family.
    """
    joints = set(joint_names)
    entries = [name.split('/') for name in values]
    entries = [e for e in entries if len(e) == 3 and e[0] in joints]
    families = {family for _, family, _ in entries}
    if len(families) != 1:
        raise ValueError(f'theta entries must name one basis family, found {sorted(families)}')
    family = families.pop()
    size = len(entries) // len(joint_names)
    structure = Structure(family, max(size, 1), T, len(joint_names))
    labels = theta_labels(joint_names, structure)
    if size < 1 or len(entries) != len(labels):
        raise ValueError(f'theta entries must give {family} coefficients 0 .. k-1 for every '
                         'joint')
    return structure, pick(values, labels)


def pick(values, labels):
    """Values for ``labels`` from a {name: value} mapping, in that order."""
    missing = [label for label in labels if label not in values]
    if missing:
        raise ValueError(f'missing entries {missing[:4]}{"…" if len(missing) > 4 else ""}')
    vector = np.array([values[label] for label in labels], dtype=float)
    if not np.all(np.isfinite(vector)):
        raise ValueError('entries must be finite')
    return vector


# ---------------------------------------------------------- trajectories
def trajectory_bytes(joint_names, t, q, qd, qdd, stamp, frame_id='', effort=None):
    """A serialized JointTrajectory (bytes, :mod:`.cdr`) with positions, velocities,
    accelerations (and efforts) per knot; what the nodes publish."""
    return cdr.encode_trajectory(stamp.sec, stamp.nanosec, frame_id, joint_names, t,
                                 (q, qd, qdd, effort))


def trajectory_message(joint_names, t, q, qd, qdd, stamp, frame_id='', effort=None):
    """The JointTrajectory message of :func:`trajectory_bytes`."""
    return deserialize_message(trajectory_bytes(joint_names, t, q, qd, qdd, stamp, frame_id,
                                                effort), JointTrajectory)


def _joint_order(names, joint_names):
    """Indices of ``joint_names`` in ``names``; ValueError unless they are the same joints."""
    if len(set(names)) != len(names):
        raise ValueError('joint_names repeats a joint')
    if sorted(names) != sorted(joint_names):
        raise ValueError(f'joint_names {names} do not match the robot joints {list(joint_names)}')
    return [names.index(j) for j in joint_names]


def _fields(trajectory, fields, n):
    for field in fields:
        values = getattr(trajectory, field)
        if values.shape[1] != n:
            raise ValueError(f'the points have {values.shape[1]} {field}, expected {n}')


def reference_from_bytes(data, joint_names):
    """A validated :class:`Reference` in ``joint_names`` order from a serialized
    JointTrajectory; ValueError if malformed."""
    trajectory = cdr.decode_trajectory(data)
    order = _joint_order(trajectory.joint_names, joint_names)
    if len(trajectory.t) < 2:
        raise ValueError('a feedforward needs at least two points')
    _fields(trajectory, cdr.FIELDS[:3], len(order))
    return Reference(trajectory.t, trajectory.positions[:, order],
                     trajectory.velocities[:, order], trajectory.accelerations[:, order])


def record_from_bytes(data, joint_names):
    """Measured trial record (t, q, qd, qdd, tau) from a serialized JointTrajectory with
    efforts; ValueError if malformed."""
    trajectory = cdr.decode_trajectory(data)
    if sorted(trajectory.joint_names) != sorted(joint_names) or not len(trajectory.t):
        raise ValueError('trial record has other joints or no points')
    order = _joint_order(trajectory.joint_names, joint_names)
    _fields(trajectory, cdr.FIELDS, len(order))
    return TrialRecord(trajectory.t, *(getattr(trajectory, f)[:, order] for f in cdr.FIELDS))


def message_from_bytes(data, message_type):
    """A message of ``message_type`` from its serialized form; ValueError if it is not one."""
    try:
        return deserialize_message(data, message_type)
    except RuntimeError as error:  # rclpy's RMWError
        raise ValueError(f'not a serialized {message_type.__name__} ({error})') from None


def record_from_message(message, joint_names):
    """:func:`record_from_bytes` of a JointTrajectory message."""
    return record_from_bytes(serialize_message(message), joint_names)


def joint_state_message(joint_names, q, qd, effort, stamp):
    message = JointState()
    message.header.stamp = stamp
    message.name = list(joint_names)
    message.position = [float(v) for v in q]
    message.velocity = [float(v) for v in qd]
    message.effort = [float(v) for v in effort]
    return message


def joint_state_vectors(message, joint_names):
    """(q, qd) in ``joint_names`` order from a JointState, looked up by name."""
    index = {name: i for i, name in enumerate(message.name)}
    missing = [j for j in joint_names if j not in index]
    if missing or len(message.velocity) != len(message.name):
        raise ValueError(f'joint state lacks joints {missing} or velocities')
    q = np.array([message.position[index[j]] for j in joint_names])
    qd = np.array([message.velocity[index[j]] for j in joint_names])
    return q, qd


# ------------------------------------------------------------ diagnostics
STARTUP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)  # held while a node starts


def run_node(node_class, args=None, executor=None):
    """The Jazzy main(): spin ``node_class()`` (on ``executor()``, a factory called once
    rclpy is up; default the global executor). A configuration the node refuses while it is
    constructed (CONFIGURATION_ERRORS, a StorageError aside) exits with
    supervision.CONFIGURATION_EXIT and its reason (:func:`.supervision.configuration_error`),
    as does an rclpy.init that refuses the arguments (a params file rcl cannot parse); such
    an error raised later, or a storage fault at start-up, exits with status 1.
    The node dies with its parent and stops on SIGHUP as on SIGINT and SIGTERM, which wait
    (STARTUP_SIGNALS blocked) until it is made: rclpy's handler shuts the context down from
    a thread of its own, and one that does so while the node's DDS participant is being
    created can leave a half-made shared-memory port in /dev/shm, on which every later
    participant that picks it hangs (Fast DDS 2.14). It uses the package's Fast DDS profile
    unless the environment names one."""
    die_with_parent()
    use_discovery_profile()
    signal.pthread_sigmask(signal.SIG_BLOCK, STARTUP_SIGNALS)
    try:
        rclpy.init(args=args)
    except RCLError as error:  # its arguments, params files or ROS environment
        configuration_error(f'{node_class.__name__}: {error}')
    node = None
    try:
        try:
            node = node_class()
        except CONFIGURATION_ERRORS as error:  # the same on every start: not restarted
            if isinstance(error, StorageError):  # the environment's fault: may pass
                raise
            configuration_error(f'{node_class.__name__}: {error}')
        finally:
            signal.signal(signal.SIGHUP, hang_up)  # a SIGHUP held meanwhile ends it so
            signal.pthread_sigmask(signal.SIG_UNBLOCK, STARTUP_SIGNALS)
        try:
            spin(node, executor=executor() if executor else None)
        except RCLError:
            if rclpy.ok():
                raise  # else a stop signal shut the context down as the spin began
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, KnowledgeError, FileNotFoundError) as error:
        print(f'{node_class.__name__}: {error}', file=sys.stderr)
        sys.exit(1)
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
