"""The point-to-point task and its criteria (Lunde & Balchen 1989, §4).

A :class:`PointToPoint` joins a robot model, a structure, the initial state and the goal.
Criteria give ``J_c`` with its gradient: :class:`ConstantWeight` is the quadratic
``1/2 theta^T S_Q theta`` of eqn (30); :class:`InertiaWeight` weighs each joint's
acceleration with ``diag M(q(t))`` along the motion (§4.2.1). Pure numpy and Pinocchio.
"""

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..structure.basis import Structure
from .robot import RobotModel

from ..sim.compiled import tangent as _tangent


@dataclass(frozen=True, eq=False)
class PointToPoint:
    """Move the tip from ``q0, qd0`` [rad, rad/s] to ``goal`` [m] at ``structure.T``."""

    robot: RobotModel
    structure: Structure
    q0: np.ndarray
    qd0: np.ndarray
    goal: np.ndarray

    def __post_init__(self):
        n = self.robot.nq
        if self.structure.n_joints != n:
            raise ValueError(f'structure has {self.structure.n_joints} joints, robot has {n}')
        object.__setattr__(self, 'q0', self.robot.check_q(self.q0))
        qd0 = np.asarray(self.qd0, dtype=float)
        if qd0.shape != (n,) or not np.all(np.isfinite(qd0)):
            raise ValueError(f'qd0 must be {n} finite values')
        object.__setattr__(self, 'qd0', qd0)
        goal = np.asarray(self.goal, dtype=float)
        if goal.shape != (self.robot.task_dim,) or not np.all(np.isfinite(goal)):
            raise ValueError(f'goal must be {self.robot.task_dim} finite values, got {goal!r}')
        object.__setattr__(self, 'goal', goal)

    def with_goal(self, goal):
        return PointToPoint(self.robot, self.structure, self.q0, self.qd0, goal)

    @property
    def drift(self):
        """q_T with theta = 0: q0 + T qd0 [rad] (eqn 18)."""
        return self.q0 + self.structure.T * self.qd0

    def final_joints(self, theta):
        """q_T(theta) on the double-integrator model [rad] (eqn 18)."""
        return self.drift + self.structure.endpoint_matrix @ self.structure.check_theta(theta)

    def endpoint(self, theta):
        """p_T = h(q_T(theta)) [m]."""
        return self.robot.fk(self.final_joints(theta))

    def sensitivity(self, q_final):
        """H = J(q_T) int int S (m x d), the model's d p_T / d theta (eqn 20)."""
        return self.robot.jacobian(q_final) @ self.structure.endpoint_matrix

    def trajectory(self, theta, t):
        """(q, qd, qdd) at times t on the model, each (len(t), n)."""
        s = self.structure
        return (s.position(theta, t, self.q0, self.qd0), s.velocity(theta, t, self.qd0),
                s.acceleration(theta, t))

    def path_violation(self, theta, samples=101):
        """Largest joint-limit violation [rad] over [0, T] (0 when inside)."""
        t = np.linspace(0.0, self.structure.T, samples)
        q = self.structure.position(theta, t, self.q0, self.qd0)
        return float(max(np.max(q - self.robot.upper), np.max(self.robot.lower - q), 0.0))


class ConstantWeight:
    """J_c = 1/2 int u^T Q u dt = 1/2 theta^T S_Q theta with a constant Q (eqns 28-31)."""

    quadratic = True

    def __init__(self, structure, Q):
        Q = np.asarray(Q, dtype=float)
        if Q.ndim == 1:
            Q = np.diag(Q)
        if np.any(np.linalg.eigvalsh(0.5 * (Q + Q.T)) <= 0):
            raise ValueError('Q must be positive definite')
        self.Q = Q
        self.S_Q = structure.weighted_gram(Q)  # eqn (29)

    def value(self, theta):
        return 0.5 * float(theta @ self.S_Q @ theta)  # eqn (30)

    def gradient(self, theta):
        return self.S_Q @ theta  # eqn (31)

    def value_and_gradient(self, theta):
        """(:meth:`value`, :meth:`gradient`) at ``theta``."""
        return self.value(theta), self.gradient(theta)

    def quadratic_weight(self, theta):
        """The S_Q of the local quadratic model (here constant)."""
        return self.S_Q


@dataclass(eq=False)
class InertiaWeight:
    """J_c = 1/2 int sum_i M_ii(q(t)) u_i(t)^2 dt: the 'energy' weights of §4.2.1.

    Evaluated by Gauss-Legendre quadrature along the model trajectory; the gradient is
    analytic. The diagonals and their derivatives at the nodes come from
    ``_tangent.inertia_diagonals`` (C++: pin.crba's diagonal, the same numbers, and
    d M_ii / d q_j = -2 (S_j x S_i) . (Ic_j S_i) from CRBA's world-frame joint axes S and
    subtree inertias Ic, for j carried by joint i).
    """

    problem: PointToPoint
    quadratic: bool = field(default=False, init=False)

    @cached_property
    def _nodes(self):
        s = self.problem.structure
        t, w = s.quadrature()
        accel_map = np.kron(np.eye(s.n_joints), s.basis(t)[:, None, :])  # (nodes, n, d)
        _, pos_map = s.state_map(t)
        return t, w, accel_map, pos_map.reshape(len(t), s.n_joints, s.dim)

    def _diagonals(self, theta, with_derivative):
        p = self.problem
        t, w, _, _ = self._nodes
        q, _, u = p.trajectory(theta, t)
        if not np.all(np.isfinite(q)):
            raise ValueError(f'joint vector must be {p.robot.nq} finite values, got {q!r}')
        n = p.robot.nq
        spec = {'nodes': len(t), 'n': n, 'model': p.robot.model,
                'q': np.ascontiguousarray(q, dtype=float),
                'diagonal': np.empty((len(t), n)),  # M_ii
                'derivative': np.empty((len(t), n, n)) if with_derivative else None}  # d/dq_j
        _tangent.inertia_diagonals(spec)
        return w, u, spec['diagonal'], spec['derivative']

    def value(self, theta):
        w, u, diag, _ = self._diagonals(theta, False)
        return 0.5 * float(w @ np.sum(diag * u ** 2, axis=1))

    def gradient(self, theta):
        return self.value_and_gradient(theta)[1]

    def value_and_gradient(self, theta):
        """(:meth:`value`, :meth:`gradient`) at ``theta`` from one pass along the motion."""
        w, u, diag, derivative = self._diagonals(theta, True)
        _, _, accel_map, pos_map = self._nodes
        grad_u = np.einsum('k,ki,kid->d', w, diag * u, accel_map)
        dq = np.einsum('k,ki,kij->kj', 0.5 * w, u ** 2, derivative)
        return (0.5 * float(w @ np.sum(diag * u ** 2, axis=1)),
                grad_u + np.einsum('kj,kjd->d', dq, pos_map))

    def quadratic_weight(self, theta):
        """S_Q with Q = diag M averaged along the motion of theta: the local quadratic model."""
        w, _, diag, _ = self._diagonals(theta, False)
        mean = (w @ diag) / np.sum(w)
        return self.problem.structure.weighted_gram(np.diag(mean))


def make_criterion(problem, weights):
    """``weights`` is ``'inertia'`` or the diagonal/matrix Q of a constant weight."""
    if isinstance(weights, str):
        if weights != 'inertia':
            raise ValueError(f"weights must be 'inertia' or a matrix, got {weights!r}")
        return InertiaWeight(problem)
    return ConstantWeight(problem.structure, weights)


def perturbation_gradient(function, theta, step=1e-6):
    """Central-difference gradient of a scalar criterion (parameter perturbation, §6)."""
    theta = np.asarray(theta, dtype=float)
    gradient = np.empty_like(theta)
    for i in range(len(theta)):
        delta = np.zeros_like(theta)
        delta[i] = step
        gradient[i] = (function(theta + delta) - function(theta - delta)) / (2 * step)
    return gradient
