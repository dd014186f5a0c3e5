"""Task set-up from configuration: robot, structure, initial state and criterion weights.

The same parameters configure the nodes (``config/*.yaml`` via ``--params-file``) and the
offline tools. :func:`build_setup` turns a flat mapping of parameter values into a
:class:`TaskSetup`; :func:`node_parameters` reads one node's parameters from a params file
(merging the ``/**`` section). No ROS imports.
"""

import glob
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from .structure.basis import Structure
from .model.problem import PointToPoint, make_criterion
from .model.robot import RobotModel

PACKAGE = 'paramlearn_ros'
ROBOT_DATA_SCHEME = 'example-robot-data://'


def share_directory():
    """The package's share directory: colcon install, pip install, or the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory
        return Path(get_package_share_directory(PACKAGE))
    except (ImportError, LookupError, OSError, ValueError):
        pass
    source = Path(__file__).resolve().parents[2]
    if (source / 'config').is_dir():
        return source
    installed = Path(sys.prefix) / 'share' / PACKAGE
    if installed.is_dir():
        return installed
    raise FileNotFoundError(f'cannot find the share directory of {PACKAGE}')


def config_path(name):
    """``name`` as given if it exists, else under the package's ``config/``."""
    path = Path(name)
    if path.is_file():
        return path
    candidate = share_directory() / 'config' / name
    if candidate.is_file():
        return candidate
    raise FileNotFoundError(f'no configuration file {name!r} (looked in {candidate.parent})')


def resolve_urdf(urdf):
    """A URDF path: absolute, under ``config/urdf``, or ``example-robot-data://<path>``."""
    if urdf.startswith(ROBOT_DATA_SCHEME):
        relative = urdf[len(ROBOT_DATA_SCHEME):]
        roots = glob.glob(os.path.join(sys.prefix, 'lib', 'python*', 'site-packages',
                                       'cmeel.prefix', 'share', 'example-robot-data', 'robots'))
        for root in roots:
            if (Path(root) / relative).is_file():
                return Path(root) / relative
        raise ValueError(f'{urdf}: not found; install the optional robots with '
                         "pip install '.[robots]' (example-robot-data)")
    path = Path(urdf)
    if path.is_file():
        return path
    candidate = share_directory() / 'config' / 'urdf' / urdf
    if candidate.is_file():
        return candidate
    raise ValueError(f'URDF {urdf!r} not found (also looked in {candidate.parent})')


def node_parameters(params_file, node):
    """The parameters for ``node`` in a ROS params file: ``/**`` merged with the node's."""
    with open(config_path(params_file)) as stream:
        document = yaml.safe_load(stream) or {}
    merged = {}
    for section in ('/**', node, '/' + node, '/**/' + node):
        merged.update((document.get(section) or {}).get('ros__parameters', {}))
    return merged


# Parameters every node shares, with their types, defaults and descriptions.
TASK_PARAMETERS = {
    'robot_name': ('planar4', 'Name under which knowledge of this robot is stored.'),
    'urdf': ('planar4.urdf', 'URDF: a path, a file in config/urdf, or example-robot-data://…'),
    'tip_frame': ('tip', 'Frame whose position is the task point.'),
    'base_frame': ('base_link', 'Frame of goals and endpoints (goals in another are rejected).'),
    'task_axes': (['x', 'y'], 'Base-frame axes of the task point, e.g. [x, y] or [x, y, z].'),
    'locked_joints': ([''], 'Joints fixed at locked_positions (e.g. gripper fingers).'),
    'locked_positions': ([0.0], 'Positions [rad or m] of the locked joints.'),
    'joint_names': (['joint1', 'joint2', 'joint3', 'joint4'],
                    'Names of the joints that q0 and qd0 give values for.'),
    'q0': ([1.413716694115407, -2.827433388230814, 2.827433388230814, -2.827433388230814],
           'Initial joint positions [rad].'),
    'qd0': ([0.0, 0.0, 0.0, 0.0], 'Initial joint velocities [rad/s].'),
    'structure_family': ('monomial', 'Basis family of u(theta, t) = S(t) theta.'),
    'structure_size': (3, 'Basis functions per joint.'),
    'final_time': (1.0, 'Duration T of every motion [s].'),
    'cost_weighting': ('constant', "'constant' (Q = diag(cost_weights)) or 'inertia' "
                                   "(Q = diag M(q(t)))."),
    'cost_weights': ([4.0, 3.0, 2.0, 1.0], 'Diagonal of Q per joint, for constant weighting.'),
}


@dataclass(frozen=True, eq=False)
class TaskSetup:
    """Everything fixed about the tasks of one configuration."""

    robot_name: str
    robot: RobotModel
    structure: Structure
    q0: np.ndarray
    qd0: np.ndarray
    weights: object  # 'inertia' or the diagonal of Q
    base_frame: str

    @property
    def knowledge_key(self):
        """Identity under which knowledge is stored: the robot, its tip frame and task axes
        (tasks with another tip or other axes are other tasks)."""
        return f'{self.robot_name}|{self.robot.tip_frame}|{",".join(self.robot.task_axes)}'

    def problem(self, goal):
        return PointToPoint(self.robot, self.structure, self.q0, self.qd0, goal)

    def criterion(self, problem):
        return make_criterion(problem, self.weights)


def build_setup(values):
    """A :class:`TaskSetup` from parameter values (defaults from TASK_PARAMETERS)."""
    v = {name: default for name, (default, _) in TASK_PARAMETERS.items()}
    v.update(values)
    locked = [j for j in v['locked_joints'] if j]
    positions = list(v['locked_positions']) if locked else None
    if locked and len(positions) != len(locked):
        raise ValueError('locked_positions must give one value per locked joint')
    robot = RobotModel.from_urdf(resolve_urdf(str(v['urdf'])), str(v['tip_frame']),
                                 tuple(v['task_axes']), locked, positions,
                                 name=str(v['robot_name']))
    names = list(v['joint_names'])
    if sorted(names) != sorted(robot.joint_names):
        raise ValueError(f'joint_names {names} do not match the model joints '
                         f'{list(robot.joint_names)}')
    for key in ('q0', 'qd0'):
        if len(v[key]) != len(names):
            raise ValueError(f'{key} must give one value per joint name')
    q0 = robot.vector(dict(zip(names, v['q0'])))
    qd0 = robot.vector(dict(zip(names, v['qd0'])))
    if not robot.within_limits(q0):
        raise ValueError('q0 is outside the joint limits')
    base_frame = str(v['base_frame'])
    if not robot.model.existFrame(base_frame):
        raise ValueError(f'base_frame {base_frame!r} is not a frame of the model')
    robot.fk(q0)
    if not robot.data.oMf[robot.model.getFrameId(base_frame)].isIdentity(1e-9):
        raise ValueError(f'base_frame {base_frame!r} is not the model root: goals and '
                         'endpoints are positions in the root frame')
    structure = Structure(str(v['structure_family']), int(v['structure_size']),
                          float(v['final_time']), robot.nq)
    if v['cost_weighting'] == 'inertia':
        weights = 'inertia'
    elif v['cost_weighting'] == 'constant':
        if len(v['cost_weights']) != len(names):
            raise ValueError('cost_weights must give one value per joint name')
        weights = robot.vector(dict(zip(names, v['cost_weights'])))
        if np.any(weights <= 0):
            raise ValueError('cost_weights must be positive')
    else:
        raise ValueError(f"cost_weighting must be 'constant' or 'inertia', "
                         f"got {v['cost_weighting']!r}")
    return TaskSetup(str(v['robot_name']), robot, structure, q0, qd0, weights, base_frame)
