"""Robot model: kinematics and dynamics from a URDF through Pinocchio.

A :class:`RobotModel` wraps an immutable Pinocchio model with the tip frame and the task
axes of a point-to-point task, and owns one ``pinocchio.Data`` (so one model per thread).
Joint vectors are in the model's joint order, given by :attr:`RobotModel.joint_names`;
convert named values with :meth:`RobotModel.vector`.
"""

import copy
from pathlib import Path

import numpy as np
import pinocchio as pin

AXES = {'x': 0, 'y': 1, 'z': 2}
COULOMB_VELOCITY = 0.01  # [rad/s] smoothing of Coulomb friction, c tanh(qd / COULOMB_VELOCITY)
# (a model's own: RobotModel.coulomb_velocity; the scenarios' is this one)
# How simulation.simulate integrates a model as a plant (RobotModel.integrator): 'euler', the
# step with the acceleration at its start; 'rk4', classical Runge-Kutta (a continuous arm)
INTEGRATORS = ('euler', 'rk4')


_LEVI_CIVITA = np.zeros((3, 3, 3))  # [i, a, b]: (x cross y)_i = sum eps_iab x_a y_b
_LEVI_CIVITA[[0, 1, 2], [1, 2, 0], [2, 0, 1]] = 1.0
_LEVI_CIVITA[[0, 1, 2], [2, 0, 1], [1, 2, 0]] = -1.0


def coulomb_shape(y, saturated):
    """s(y) of a Coulomb friction law c s(y): clip(y, -1, 1) (a linear zone, then saturated:
    a soft stick, as MuJoCo's friction loss has it) where ``saturated``, else tanh(y)."""
    y = np.asarray(y, dtype=float)
    return np.where(saturated, np.clip(y, -1.0, 1.0), np.tanh(y))


def _load_urdf(urdf, mesh_dir=None):
    path = Path(urdf)
    if not path.is_file():
        raise ValueError(f'URDF file not found: {path}')
    try:
        return pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as error:
        raise ValueError(f'cannot parse URDF {path}: {error}') from error


class RobotModel:
    """A fixed-base arm with revolute or prismatic joints, a tip frame and task axes."""

    def __init__(self, model, tip_frame, task_axes=('x', 'y'), name=None):
        if model.nq != model.nv:
            raise ValueError('only joints with nq == nv (revolute, prismatic) are supported; '
                             'lock or replace continuous and free joints')
        if not model.existFrame(tip_frame):
            raise ValueError(f'tip frame {tip_frame!r} is not in the model')
        axes = tuple(task_axes)
        if not axes or len(set(axes)) != len(axes) or not set(axes) <= set(AXES):
            raise ValueError(f'task axes must be distinct names among x, y, z; got {task_axes!r}')
        self.model = model
        self.data = model.createData()
        self.name = name or model.name
        self.tip_frame = tip_frame
        self.task_axes = axes
        self._frame_id = model.getFrameId(tip_frame)
        self._rows = [AXES[a] for a in axes]
        self._support = np.zeros(model.nv)  # 1 for the columns of the joints carrying the tip
        for joint in model.supports[model.frames[self._frame_id].parentJoint]:
            if joint > 0:
                self._support[model.idx_vs[joint]] = 1.0
        self._nearer = np.triu(np.ones((model.nv, model.nv), dtype=bool))  # j <= k: j carries k
        self.joint_names = tuple(model.names[1:])
        self.lower = np.array(model.lowerPositionLimit, dtype=float)
        self.upper = np.array(model.upperPositionLimit, dtype=float)
        self.effort_limit = np.array(model.effortLimit, dtype=float)
        self.velocity_limit = np.array(model.velocityLimit, dtype=float)
        self.viscous_friction = np.zeros(model.nv)
        self.coulomb_friction = np.zeros(model.nv)
        self.coulomb_velocity = np.full(model.nv, COULOMB_VELOCITY)  # [rad/s] its smoothing
        self.coulomb_lead = np.zeros(model.nv)  # [s] as a plant: how far ahead it acts
        self.coulomb_saturated = np.zeros(model.nv, dtype=bool)  # clip, not tanh (below)
        self.integrator = INTEGRATORS[0]  # as a plant (INTEGRATORS)
        self.urdf, self.locked_joints = None, {}  # the source of from_urdf, for other engines

    @classmethod
    def from_urdf(cls, urdf, tip_frame, task_axes=('x', 'y'), locked_joints=(),
                  locked_positions=None, name=None):
        """Load ``urdf``; joints in ``locked_joints`` are fixed (at ``locked_positions`` or 0)."""
        model = _load_urdf(urdf)
        if locked_joints:
            missing = [j for j in locked_joints if not model.existJointName(j)]
            if missing:
                raise ValueError(f'joints to lock are not in the URDF: {missing}')
            reference = pin.neutral(model)
            for joint, value in zip(locked_joints, locked_positions or [0.0] * len(locked_joints)):
                jid = model.getJointId(joint)
                reference[model.joints[jid].idx_q] = value
            model = pin.buildReducedModel(model, [model.getJointId(j) for j in locked_joints],
                                          reference)
        robot = cls(model, tip_frame, task_axes, name=name or Path(urdf).stem)
        robot.urdf = str(urdf)
        robot.locked_joints = dict(zip(locked_joints,
                                       locked_positions or [0.0] * len(locked_joints)))
        return robot

    # ------------------------------------------------------------------ naming
    @property
    def nq(self):
        return self.model.nq

    @property
    def task_dim(self):
        return len(self.task_axes)

    def kinematics_spec(self):
        """What the compiled kernels (``core/sim/_tangent``) need of the tip's kinematics:
        the Pinocchio model, the tip frame's id, nq, the task dimension m and the task
        rows (the base-frame axes kept, as indices)."""
        return {'model': self.model, 'frame': self._frame_id, 'n': self.nq,
                'm': self.task_dim, 'rows': np.array(self._rows, dtype=float)}

    def simulation_key(self):
        """Bytes that differ between two models a simulation tells apart: the joints' types
        and tree, placements, inertias, armature and gravity, the tip frame's placement and
        the task axes, the limits, the friction laws and the integrator (everything
        ``simulation.simulate`` reads of a plant or a controller). A copy made by
        :meth:`perturbed` or :meth:`with_inertial_parameters` has its own; one model
        changed in place changes its key."""
        model = self.model
        numbers = [np.array([inertia.toDynamicParameters() for inertia in model.inertias]),
                   np.array([placement.homogeneous for placement in model.jointPlacements]),
                   model.frames[self._frame_id].placement.homogeneous,
                   np.asarray(model.armature, float), np.asarray(model.gravity.linear, float),
                   self.lower, self.upper, self.effort_limit, self.viscous_friction,
                   self.coulomb_friction, self.coulomb_velocity, self.coulomb_lead,
                   self.coulomb_saturated.astype(float)]
        names = ' '.join([joint.shortname() for joint in model.joints]
                         + [str(parent) for parent in model.parents]
                         + list(self.task_axes) + [self.integrator])
        return names.encode() + b''.join(np.ascontiguousarray(value, float).tobytes()
                                         for value in numbers)

    def vector(self, named):
        """Joint vector in model order from a {joint_name: value} mapping (all joints)."""
        missing = [j for j in self.joint_names if j not in named]
        if missing:
            raise ValueError(f'missing values for joints {missing}')
        return np.array([float(named[j]) for j in self.joint_names])

    def check_q(self, q):
        q = np.asarray(q, dtype=float)
        if q.shape != (self.nq,) or not np.all(np.isfinite(q)):
            raise ValueError(f'joint vector must be {self.nq} finite values, got {q!r}')
        return q

    # -------------------------------------------------------------- kinematics
    def tip_position(self, q):
        """Full 3-D tip position [m] in the base frame."""
        q = self.check_q(q)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self._frame_id].translation.copy()

    def fk(self, q):
        """Task position p = h(q) [m] along the task axes (eqn 3)."""
        return self.tip_position(q)[self._rows]

    def jacobian(self, q):
        """Task Jacobian J(q) = dh/dq (m x n) [m/rad] (eqn 4)."""
        q = self.check_q(q)
        jac = pin.computeFrameJacobian(self.model, self.data, q, self._frame_id,
                                       pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return jac[:3][self._rows].copy()

    def task_derivatives(self, q):
        """(h(q) [m], J(q) [m/rad], d2h/dq2 (m x n x n) [m/rad^2]) from one kinematics pass.

        With the world-frame motion axis (v_j, w_j) of each joint j carrying the tip (zero
        for the others) and p the tip, J_k = v_k + w_k x p; a joint j moves what joint k
        carries (the axis of k too) when j carries k, so d J_k / d q_j = w_j x J_k for j
        carrying k (j = k included) and w_k x J_j otherwise: the Hessian is
        w_a x J_b with a the joint nearer the base. ``q`` is not checked (the planners'
        inner loops pass their own iterates).
        """
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacement(self.model, self.data, self._frame_id)
        p = self.data.oMf[self._frame_id].translation
        axes = self.data.J * self._support  # (6, n): world frame, tip-carrying joints
        skew = _LEVI_CIVITA @ axes[3:]  # (3, 3, n): [i, a, j] = -(w_j x)_ia
        jacobian = axes[:3] - p @ skew  # v + w x p
        crossed = -(skew.transpose(0, 2, 1) @ jacobian)  # [i, j, k] = (w_j x J_k)_i
        hessian = np.where(self._nearer, crossed, crossed.transpose(0, 2, 1))
        rows = self._rows
        return p[rows], jacobian[rows], hessian[rows]

    def within_limits(self, q, margin=0.0):
        q = np.asarray(q, dtype=float)
        return bool(np.all(q >= self.lower + margin) and np.all(q <= self.upper - margin))

    # ---------------------------------------------------------------- dynamics
    def inertia(self, q):
        """Joint-space inertia M(q) (n x n) [kg m^2]."""
        mass = pin.crba(self.model, self.data, self.check_q(q))
        return np.triu(mass) + np.triu(mass, 1).T

    def inertia_diagonal(self, q):
        """diag M(q) [kg m^2] — the 'energy' weights of §4.2.1 (the diagonal of CRBA's upper
        triangle: :meth:`inertia`'s, without filling in the lower one)."""
        return np.diag(pin.crba(self.model, self.data, self.check_q(q))).copy()

    def friction_torque(self, qd):
        """Joint friction [N m] at velocities qd [rad/s]: viscous b qd plus Coulomb
        c s(qd / v), v = :attr:`coulomb_velocity` (:meth:`coulomb_shape` s)."""
        qd = np.asarray(qd, dtype=float)
        return (self.viscous_friction * qd
                + self.coulomb_friction * self.coulomb_shape(qd / self.coulomb_velocity))

    def coulomb_shape(self, y):
        """s(y) of each joint's Coulomb friction c s(y) (:func:`coulomb_shape` of its
        :attr:`coulomb_saturated`)."""
        return coulomb_shape(y, self.coulomb_saturated)

    def coulomb_slope(self, y):
        """ds/dy of :meth:`coulomb_shape` at y."""
        y = np.asarray(y, dtype=float)
        return np.where(self.coulomb_saturated, (np.abs(y) < 1.0).astype(float),
                        1.0 - np.tanh(y) ** 2)

    def inverse_dynamics(self, q, qd, qdd):
        """tau = M(q) qdd + n(q, qd) + friction [N m] (eqn 2 with the paper's sign of n)."""
        tau = pin.rnea(self.model, self.data, q, qd, qdd)
        return tau + self.friction_torque(qd)

    def forward_dynamics(self, q, qd, tau):
        """qdd [rad/s^2] for joint torques tau [N m], with viscous and Coulomb friction."""
        return pin.aba(self.model, self.data, q, qd, tau - self.friction_torque(qd))

    def regressor(self, q, qd, qdd):
        """Joint-torque regressor Y (n x 10 n_bodies): tau = Y pi, pi the inertial parameters."""
        return pin.computeJointTorqueRegressor(self.model, self.data, q, qd, qdd)

    def inertial_parameters(self):
        """The dynamic parameters pi (10 per body) in Pinocchio's order."""
        return np.concatenate([self.model.inertias[j].toDynamicParameters()
                               for j in range(1, self.model.njoints)])

    # ------------------------------------------------------------ variations
    def _joint_vector(self, name, value):
        """``value`` (a scalar or one per joint) as a finite joint vector (a copy)."""
        vector = np.array(np.broadcast_to(value, (self.nq,)) if np.ndim(value) == 0
                          else value, dtype=float)
        if vector.shape != (self.nq,) or not np.all(np.isfinite(vector)):
            raise ValueError(f'{name} must be finite, a scalar or {self.nq} values; '
                             f'got {value!r}')
        return vector

    def with_friction(self, viscous_friction=None, coulomb_friction=None,
                      coulomb_velocity=None, coulomb_lead=None, coulomb_saturated=None):
        """A copy with viscous [N m s/rad] and Coulomb [N m] friction, the Coulomb smoothing
        velocity [rad/s], lead [s] (simulation.simulate's Coulomb step) and shape
        (:meth:`coulomb_shape`), each a scalar or one per joint; None keeps this model's."""
        return self._copy(self.model, viscous_friction, coulomb_friction, coulomb_velocity,
                          coulomb_lead, coulomb_saturated)

    def _copy(self, model, viscous_friction, coulomb_friction, coulomb_velocity=None,
              coulomb_lead=None, coulomb_saturated=None):
        """This robot on the Pinocchio ``model`` with the given friction (None keeps)."""
        robot = RobotModel(model, self.tip_frame, self.task_axes, name=self.name)
        robot.urdf, robot.locked_joints = self.urdf, dict(self.locked_joints)
        velocity = self._joint_vector('coulomb_velocity', self.coulomb_velocity
                                      if coulomb_velocity is None else coulomb_velocity)
        if np.any(velocity <= 0):
            raise ValueError(f'coulomb_velocity must be > 0 [rad/s], got {coulomb_velocity!r}')
        lead = self._joint_vector('coulomb_lead', self.coulomb_lead
                                  if coulomb_lead is None else coulomb_lead)
        if np.any(lead < 0):
            raise ValueError(f'coulomb_lead must be >= 0 [s], got {coulomb_lead!r}')
        robot.coulomb_velocity, robot.coulomb_lead = velocity, lead
        robot.coulomb_saturated = np.array(np.broadcast_to(
            self.coulomb_saturated if coulomb_saturated is None else coulomb_saturated,
            (self.nq,)), dtype=bool)
        robot.integrator = self.integrator
        robot.viscous_friction = (self.viscous_friction.copy() if viscous_friction is None
                                  else self._joint_vector('viscous_friction', viscous_friction))
        robot.coulomb_friction = (self.coulomb_friction.copy() if coulomb_friction is None
                                  else self._joint_vector('coulomb_friction', coulomb_friction))
        return robot

    def with_integrator(self, integrator):
        """A copy that simulation.simulate integrates as a plant by ``integrator`` (one of
        INTEGRATORS)."""
        if integrator not in INTEGRATORS:
            raise ValueError(f'integrator must be one of {list(INTEGRATORS)}, got '
                             f'{integrator!r}')
        robot = self._copy(self.model, None, None)
        robot.integrator = integrator
        return robot

    def perturbed(self, mass_scale=1.0, tip_payload=0.0, viscous_friction=0.0,
                  coulomb_friction=0.0):
        """A copy whose links are ``mass_scale`` heavier (inertias scaled alike), with a point
        ``tip_payload`` [kg] at the tip frame, viscous friction [N m s/rad] and Coulomb
        friction [N m] (scalars or one per joint).
        """
        if not (mass_scale > 0 and tip_payload >= 0
                and np.all(np.asarray(viscous_friction, dtype=float) >= 0)
                and np.all(np.asarray(coulomb_friction, dtype=float) >= 0)):
            raise ValueError('mass_scale must be > 0, tip_payload and friction >= 0')
        model = copy.deepcopy(self.model)
        for j in range(1, model.njoints):
            inertia = model.inertias[j]
            model.inertias[j] = pin.Inertia(inertia.mass * mass_scale, inertia.lever,
                                            inertia.inertia * mass_scale)
        if tip_payload > 0:
            frame = model.frames[self._frame_id]
            joint = frame.parentJoint
            model.inertias[joint] = model.inertias[joint] + pin.Inertia(
                tip_payload, frame.placement.translation, np.zeros((3, 3)))
        return self._copy(model, viscous_friction, coulomb_friction)

    def with_link_scale(self, scale):
        """A copy whose links are ``scale`` times longer (a scalar or one per joint, the link
        moved by that joint): the placements of the joints and frames it carries and its
        centre of mass scaled, its mass kept and its rotational inertia times scale^2 (a
        body scaled alike in every direction). The base's placement of the first joint is
        kept.
        """
        scale = self._joint_vector('link_scale', scale)
        if np.any(scale <= 0):
            raise ValueError(f'link_scale must be > 0, got {scale!r}')
        model = copy.deepcopy(self.model)
        for j in range(2, model.njoints):
            parent = model.parents[j]
            placement = model.jointPlacements[j]
            model.jointPlacements[j] = pin.SE3(placement.rotation,
                                               scale[parent - 1] * placement.translation)
        for frame in model.frames:
            if frame.parentJoint > 0:
                frame.placement = pin.SE3(frame.placement.rotation,
                                          scale[frame.parentJoint - 1]
                                          * frame.placement.translation)
        for j in range(1, model.njoints):
            inertia, factor = model.inertias[j], scale[j - 1]
            model.inertias[j] = pin.Inertia(inertia.mass, factor * inertia.lever,
                                            factor ** 2 * inertia.inertia)
        return self._copy(model, None, None)

    def with_inertial_parameters(self, parameters, viscous_friction=None,
                                 coulomb_friction=None, armature=None, coulomb_velocity=None,
                                 coulomb_lead=None, coulomb_saturated=None):
        """A copy with the inertial parameters ``pi`` (10 per body) and optional friction
        (viscous [N m s/rad], Coulomb [N m]), armature [kg m^2] and Coulomb smoothing
        velocity [rad/s], lead [s] and shape per joint (None keeps this model's)."""
        parameters = np.asarray(parameters, dtype=float)
        if parameters.shape != (10 * (self.model.njoints - 1),):
            raise ValueError('need 10 inertial parameters per body')
        model = copy.deepcopy(self.model)
        for j in range(1, model.njoints):
            model.inertias[j] = pin.Inertia.FromDynamicParameters(parameters[10 * (j - 1):10 * j])
        if armature is not None:
            model.armature = self._joint_vector('armature', armature)
            if np.any(model.armature < 0):
                raise ValueError(f'armature must be >= 0 [kg m^2], got {armature!r}')
        return self._copy(model, viscous_friction, coulomb_friction, coulomb_velocity,
                          coulomb_lead, coulomb_saturated)
