"""The simulator's true robot: what a real arm has and the controller's model has not.

A scenario (a mapping, e.g. one entry of ``config/scenarios.yaml`` or the simulator's
parameters) describes how the true robot differs from the nominal :class:`RobotModel`:

- ``mass_scale`` (link masses and inertias times this), ``tip_payload`` [kg] (a point mass
  at the tip frame), ``viscous_friction`` [N m s/rad] and ``coulomb_friction`` [N m],
  smoothed ``c tanh(qd / COULOMB_VELOCITY)`` (scalars or one per joint);
- ``link_scale``: link lengths times this (a scalar or one per joint: the link it moves),
  a kinematic calibration error (:meth:`RobotModel.with_link_scale`);
- ``torque_lag`` [s] (first order) and ``torque_delay`` [s] (whole steps) of the actuators;
- ``encoder_noise`` [rad], ``endpoint_noise`` [m per axis], ``torque_noise`` (relative)
  sigmas and ``noise_seed`` (:class:`~paramlearn_ros.core.sim.simulation.Effects` says how the
  controller sees them); ``velocity_filter`` [Hz]: the cutoff of the controller's velocity
  estimate from a noisy encoder (0: raw backward differences; below 1 / (2 step));
- ``engine``: ``pinocchio`` (simulation.simulate's integrator) or ``mujoco`` (the same URDF
  integrated by MuJoCo, :class:`MujocoPlant`) with joint ``damping`` [N m s/rad],
  ``armature`` [kg m^2] and ``frictionloss`` [N m] (MuJoCo only; scalars or per joint).

Unknown keys and bad values are a ``ValueError``. Pure numpy, Pinocchio and MuJoCo: no ROS.
"""

import array
import xml.etree.ElementTree as ElementTree
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
import yaml

from ..model.robot import AXES, COULOMB_VELOCITY, RobotModel
from ..config import config_path
from .simulation import VELOCITY_FILTER, Effects, simulate

# name: (default, kind); kinds: 'positive' / 'nonnegative' scalars, 'positive_vector' /
# 'vector' (non-negative) a scalar or one value per joint, 'seed' an int >= 0, 'engine'.
SCENARIO_SPEC = {
    'mass_scale': (1.0, 'positive'),
    'tip_payload': (0.0, 'nonnegative'),
    'viscous_friction': (0.0, 'vector'),
    'coulomb_friction': (0.0, 'vector'),
    'link_scale': (1.0, 'positive_vector'),
    'torque_lag': (0.0, 'nonnegative'),
    'torque_delay': (0.0, 'nonnegative'),
    'encoder_noise': (0.0, 'nonnegative'),
    'velocity_filter': (VELOCITY_FILTER, 'nonnegative'),
    'endpoint_noise': (0.0, 'nonnegative'),
    'torque_noise': (0.0, 'nonnegative'),
    'noise_seed': (0, 'seed'),
    'engine': ('pinocchio', 'engine'),
    'damping': (0.0, 'vector'),
    'armature': (0.0, 'vector'),
    'frictionloss': (0.0, 'vector'),
    'stiffness': (0.0, 'vector'),
}
SCENARIO_KEYS = tuple(SCENARIO_SPEC)
SCENARIO_HELP = {
    'mass_scale': 'True robot: link masses and inertias times this factor.',
    'tip_payload': 'True robot: point mass at the tip frame [kg].',
    'viscous_friction': 'True robot: viscous friction [N m s/rad], a scalar or per joint.',
    'coulomb_friction': 'True robot: Coulomb friction c tanh(qd / 0.01) [N m], a scalar or '
                        'per joint.',
    'link_scale': 'True robot: link lengths times this (joint placements, tip, centres of '
                  'mass; inertias times its square), a scalar or per joint.',
    'torque_lag': 'True robot: first-order actuator lag [s].',
    'torque_delay': 'True robot: actuator delay [s], rounded to whole steps.',
    'encoder_noise': 'Sensors: sigma of the encoder positions [rad]; velocities are then '
                     'backward differences of the encoder, low-passed (velocity_filter).',
    'velocity_filter': 'Controller: cutoff of the critically damped low-pass on the '
                       'velocity from a noisy encoder [Hz] (0: raw differences; below '
                       '1 / (2 step)).',
    'endpoint_noise': 'Sensors: sigma of the measured endpoint per axis [m].',
    'torque_noise': 'Sensors: relative sigma of the recorded torques.',
    'noise_seed': 'Sensors: the noise of trial k is drawn from (noise_seed, k).',
    'engine': "True robot's physics: 'pinocchio' or 'mujoco' (the URDF in MuJoCo).",
    'damping': 'MuJoCo joint damping [N m s/rad], a scalar or per joint (engine mujoco).',
    'armature': 'MuJoCo joint armature [kg m^2], a scalar or per joint (engine mujoco).',
    'frictionloss': 'MuJoCo joint friction loss [N m], a scalar or per joint (engine mujoco).',
    'stiffness': 'MuJoCo joint spring -k q about the zero position [N m/rad], a scalar or '
                 'per joint (engine mujoco).',
}
ENGINES = ('pinocchio', 'mujoco')
MUJOCO_KEYS = ('damping', 'armature', 'frictionloss', 'stiffness')
EFFECT_KEYS = ('torque_lag', 'torque_delay', 'encoder_noise', 'torque_noise',
               'endpoint_noise', 'noise_seed', 'velocity_filter')


def _number(name, value):
    if isinstance(value, (bool, str)) or not np.isscalar(value):
        raise ValueError(f'{name} must be a number, got {value!r}')
    value = float(value)
    if not np.isfinite(value):
        raise ValueError(f'{name} must be finite, got {value!r}')
    return value


def _check_value(name, value, size=None):
    """One scenario value, normalised (float, list of floats, int or str) and checked."""
    kind = SCENARIO_SPEC[name][1]
    if kind == 'engine':
        if value not in ENGINES:
            raise ValueError(f'engine must be one of {list(ENGINES)}, got {value!r}')
        return str(value)
    if kind == 'seed':
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
            raise ValueError(f'noise_seed must be an integer >= 0, got {value!r}')
        return int(value)
    sequence = isinstance(value, (list, tuple, np.ndarray, array.array))
    if kind.endswith('vector') and sequence:
        values = [_number(name, v) for v in value]
        if not values or (size is not None and len(values) != size):
            raise ValueError(f'{name} must be a scalar or {size or "one per joint"} values, '
                             f'got {len(values)}')
    else:
        values = [_number(name, value)]
    if any(v <= 0 if kind.startswith('positive') else v < 0 for v in values):
        raise ValueError(f'{name} must be {"> 0" if kind.startswith("positive") else ">= 0"},'
                         f' got {value!r}')
    return values if sequence else values[0]


def check_scenario(values, size=None, name='scenario'):
    """The validated scenario ``values`` (only the keys given), lists sized ``size`` if
    given; ValueError on unknown keys, wrong types, NaN, negative values or sizes."""
    if not isinstance(values, dict):
        raise ValueError(f'{name} must be a mapping of scenario keys, got {values!r}')
    unknown = set(values) - set(SCENARIO_KEYS)
    if unknown:
        raise ValueError(f'{name}: unknown keys {sorted(unknown)}; known: {list(SCENARIO_KEYS)}')
    try:
        checked = {key: _check_value(key, value, size) for key, value in values.items()}
    except ValueError as error:
        raise ValueError(f'{name}: {error}') from None
    if checked.get('engine', 'pinocchio') != 'mujoco':
        given = [key for key in MUJOCO_KEYS if np.any(checked.get(key, 0.0))]
        if given:
            raise ValueError(f'{name}: {given} apply to engine mujoco only')
    return checked


def load_scenarios(path='scenarios.yaml'):
    """{name: validated scenario} from a scenarios file (config/scenarios.yaml format)."""
    with open(config_path(path)) as stream:
        document = yaml.safe_load(stream) or {}
    if not isinstance(document, dict):
        raise ValueError(f'{path}: expected a mapping of scenario names')
    return {str(name): check_scenario(values or {}, name=f'scenario {name!r}')
            for name, values in document.items()}


# ---------------------------------------------------------------- MuJoCo engine
def _urdf_for_mujoco(robot, mass_scale, tip_payload, link_scale):
    """The URDF text of ``robot`` for MuJoCo: visuals and collisions dropped, locked joints
    fixed at their positions, masses, link lengths and a tip payload applied as for the
    Pinocchio true robot, static bodies kept (the tip is a body)."""
    if robot.urdf is None:
        raise ValueError('engine mujoco needs a robot loaded from a URDF file')
    root = ElementTree.parse(robot.urdf).getroot()
    for link in root.iter('link'):
        for tag in ('visual', 'collision'):
            for element in link.findall(tag):
                link.remove(element)
    joints = {joint.get('name'): joint for joint in root.iter('joint')}
    for name, position in robot.locked_joints.items():
        _fix_joint(joints[name], position)
    children = {}
    for joint in joints.values():
        children.setdefault(joint.find('parent').get('link'), []).append(joint)
    links = {link.get('name'): link for link in root.iter('link')}
    for index, name in enumerate(robot.joint_names):
        scale, stack = link_scale[index], [joints[name].find('child').get('link')]
        while stack:  # the links this joint moves rigidly (Pinocchio merges them)
            link = links[stack.pop()]
            inertial = link.find('inertial')
            if inertial is not None:
                _scale_attribute(inertial.find('origin'), 'xyz', scale)
                inertial.find('mass').set('value', _text(
                    mass_scale * float(inertial.find('mass').get('value'))))
                tensor = inertial.find('inertia')
                for key, text in tensor.attrib.items():
                    tensor.set(key, _text(mass_scale * scale ** 2 * float(text)))
            for joint in children.get(link.get('name'), ()):
                _scale_attribute(joint.find('origin'), 'xyz', scale)
                if joint.get('type') == 'fixed':
                    stack.append(joint.find('child').get('link'))
    tip = robot.tip_frame if robot.tip_frame in links else None
    if tip is None and robot.tip_frame in joints:
        tip = joints[robot.tip_frame].find('child').get('link')
    if tip is None:
        raise ValueError(f'tip frame {robot.tip_frame!r} is neither a link nor a joint')
    if tip_payload > 0:
        ElementTree.SubElement(root, 'link', name='paramlearn_payload').append(
            ElementTree.fromstring(f'<inertial><origin xyz="0 0 0"/><mass value='
                                   f'"{_text(tip_payload)}"/><inertia ixx="0" ixy="0" ixz="0" '
                                   f'iyy="0" iyz="0" izz="0"/></inertial>'))
        joint = ElementTree.SubElement(root, 'joint', name='paramlearn_payload_joint',
                                       type='fixed')
        ElementTree.SubElement(joint, 'parent', link=tip)
        ElementTree.SubElement(joint, 'child', link='paramlearn_payload')
    extension = ElementTree.SubElement(root, 'mujoco')
    ElementTree.SubElement(extension, 'compiler', fusestatic='false', discardvisual='true')
    return ElementTree.tostring(root, encoding='unicode'), tip


def _text(value):
    return format(float(value), '.17g')


def _scale_attribute(element, name, scale):
    if element is not None and element.get(name):
        element.set(name, ' '.join(_text(scale * float(v)) for v in element.get(name).split()))


def _fix_joint(joint, position):
    """Turn a revolute or prismatic URDF joint into a fixed one at ``position``."""
    origin = joint.find('origin')
    if origin is None:
        origin = ElementTree.SubElement(joint, 'origin')
    axis = joint.find('axis')
    axis = np.array([float(v) for v in (axis.get('xyz') if axis is not None
                                        else '1 0 0').split()])
    xyz = np.array([float(v) for v in origin.get('xyz', '0 0 0').split()])
    rotation = pin.rpy.rpyToMatrix(*[float(v) for v in origin.get('rpy', '0 0 0').split()])
    if joint.get('type') == 'prismatic':
        xyz = xyz + rotation @ axis * position
    else:
        rotation = rotation @ pin.AngleAxis(position, axis / np.linalg.norm(axis)).matrix()
    origin.set('xyz', ' '.join(_text(v) for v in xyz))
    origin.set('rpy', ' '.join(_text(v) for v in pin.rpy.matrixToRpy(rotation)))
    joint.set('type', 'fixed')


class MujocoPlant:
    """The true robot integrated by MuJoCo (RK4 at the controller's step, the torque held
    over the step), from the robot's URDF, for
    :func:`~paramlearn_ros.core.sim.simulation.simulate`.

    The scenario's ``mass_scale``, ``tip_payload`` and ``link_scale`` are applied to the URDF
    before MuJoCo compiles it, link by link as :meth:`RobotModel.perturbed` and
    :meth:`RobotModel.with_link_scale` do (the base's links and the payload are not
    scaled); locked joints become fixed ones at their positions; meshes are dropped (only
    inertial data matters, there are no contacts). Joint position limits are not enforced
    (simulate reports them, as on the Pinocchio engine); viscous friction adds to the joint
    damping; ``stiffness`` is MuJoCo's joint spring (a passive torque ``-k q``); Coulomb
    friction ``c tanh(qd / COULOMB_VELOCITY)`` is evaluated at the start of a step and held
    like the torque. ``model``, ``data`` (one: one plant per thread),
    ``dofs`` (each joint's index in ``qpos``, ``qvel``) and ``coulomb`` [N m] are what the
    simulator's loop steps (``mj_step``).
    """

    def __init__(self, robot, scenario):
        import mujoco
        self._mujoco = mujoco
        size = robot.nq
        link_scale = np.broadcast_to(scenario['link_scale'], (size,))
        text, tip = _urdf_for_mujoco(robot, scenario['mass_scale'], scenario['tip_payload'],
                                     link_scale)
        try:
            model = mujoco.MjModel.from_xml_string(text)
        except ValueError as error:
            raise ValueError(f'MuJoCo cannot load {robot.urdf}: {error}') from error
        model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
        model.opt.gravity[:] = robot.model.gravity.linear
        model.jnt_limited[:] = 0
        try:
            self.dofs = tuple(int(model.jnt_dofadr[model.joint(name).id])
                              for name in robot.joint_names)
        except KeyError as error:
            raise ValueError(f'MuJoCo model lacks a joint of the robot: {error}') from error
        if model.nv != size:
            raise ValueError(f'MuJoCo model has {model.nv} degrees of freedom, the robot '
                             f'{size}')
        vector = {key: np.broadcast_to(scenario[key], (size,)) for key in
                  ('viscous_friction', 'coulomb_friction') + MUJOCO_KEYS}
        dofs = list(self.dofs)
        model.dof_damping[dofs] = vector['damping'] + vector['viscous_friction']
        model.dof_armature[dofs] = vector['armature']
        model.dof_frictionloss[dofs] = vector['frictionloss']
        joints = [model.joint(name).id for name in robot.joint_names]
        model.jnt_stiffness[joints] = vector['stiffness']
        model.qpos_spring[model.jnt_qposadr[joints]] = 0.0  # its rest position: the URDF's 0
        self.model, self.data = model, mujoco.MjData(model)
        self._tip = model.body(tip).id
        self.coulomb = np.array(vector['coulomb_friction'], dtype=float)
        self.coulomb_velocity = COULOMB_VELOCITY  # [rad/s] the scenarios' smoothing
        self.robot = robot
        self.nq, self.joint_names = robot.nq, robot.joint_names
        self.lower, self.upper = robot.lower, robot.upper
        self.effort_limit, self.check_q = robot.effort_limit, robot.check_q
        self._rows = [AXES[axis] for axis in robot.task_axes]

    def tip_position(self, q):
        """The tip body's origin [m] in the base frame at joints ``q``."""
        self.data.qpos[list(self.dofs)] = self.check_q(q)
        self._mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self._tip].copy()

    def fk(self, q):
        """Task position [m] along the robot's task axes."""
        return self.tip_position(q)[self._rows]


# ---------------------------------------------------------------- the true robot
@dataclass(frozen=True, eq=False)
class TrueRobot:
    """The robot a trial really runs on: ``plant`` (a Pinocchio RobotModel with the
    scenario's masses, payload, friction and link lengths), the engine that integrates it
    (``engine``: None for Pinocchio, else a :class:`MujocoPlant`) and the sensors and
    actuators of the scenario (``scenario``, every key with its default filled in)."""

    plant: RobotModel
    scenario: dict = field(default_factory=dict)
    engine: object = None

    def __post_init__(self):
        object.__setattr__(self, 'scenario', {
            key: self.scenario.get(key, default) for key, (default, _) in SCENARIO_SPEC.items()})

    @classmethod
    def from_scenario(cls, nominal, scenario=None):
        """The true robot of ``scenario`` (validated, lists one per joint) for ``nominal``."""
        checked = check_scenario(dict(scenario or {}), nominal.nq)
        full = cls(nominal, checked).scenario
        plant = nominal
        if np.any(np.asarray(full['link_scale']) != 1.0):
            plant = plant.with_link_scale(full['link_scale'])
        plant = plant.perturbed(full['mass_scale'], full['tip_payload'],
                                full['viscous_friction'], full['coulomb_friction'])
        engine = MujocoPlant(nominal, full) if full['engine'] == 'mujoco' else None
        return cls(plant, checked, engine)

    @property
    def effects(self):
        """The scenario's sensor and actuator values (simulation.Effects arguments)."""
        return {key: self.scenario[key] for key in EFFECT_KEYS}

    def describe(self):
        """One line: the engine and every scenario value that differs from its default."""
        changed = [f'{key} {value}' for key, value in self.scenario.items()
                   if key != 'engine' and np.any(np.asarray(value)
                                                 != np.asarray(SCENARIO_SPEC[key][0]))]
        return (f'{self.plant.name} on {self.scenario["engine"]}: '
                + (', '.join(changed) if changed else 'the nominal model'))

    def run(self, controller, reference, q0, qd0, dt=1e-3, kp=0.0, kd=0.0, record_every=1,
            check_limits=True, trial_index=0):
        """One trial of ``reference`` under ``controller`` (a simulation.SimulationResult:
        the measured values and the ground truth); noise drawn for ``trial_index``."""
        if controller.nq != self.plant.nq:
            raise ValueError('the controller and the true robot have different joints')
        return simulate(controller, self.engine or self.plant, reference, q0, qd0, dt, kp, kd,
                        record_every, check_limits,
                        Effects(**self.effects, trial_index=int(trial_index)))
