"""The local method the paper argues against (Lunde & Balchen 1989, eqn 1), as a baseline.

Resolved-rate control with a null-space gradient:
``qd = J# (pd_ref + K (p_ref - p)) + k(t) (I - J# J) grad w(q)``, with ``J#`` the
pseudoinverse ``J^+ = J^T (J J^T)^-1`` or the inertia-weighted ``J_M^+ = M^-1 J^T
(J M^-1 J^T)^-1`` (then the null-space step is the M-metric gradient ``M^-1 grad w``), and
``w(q) = sqrt(det(J J^T))`` the manipulability measure (Yoshikawa 1985), ascended. The tip
follows a straight line to the goal over the task's T, timed min-jerk (rest to rest) or
from rest with a free final speed (as the paper's task, which fixes only p_T); the commanded
rates are tracked on the double-integrator model ``qdd = u`` (eqn 16), so the motion has an
acceleration profile whose J_c compares directly with ours. Pure numpy and Pinocchio.
"""

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..model.robot import AXES

INVERSES = ('pseudoinverse', 'inertia')


# ------------------------------------------------------------------ kinematics
def _serial_chain(robot):
    parents = list(robot.model.parents)[1:]
    if parents != list(range(robot.nq)):
        raise ValueError('the Jacobian derivatives need a serial chain of 1-dof joints')


def jacobian_derivatives(robot, q):
    """dJ/dq_i for the task Jacobian, shape (n, m, n) [m/rad^2], in closed form.

    For a serial chain with joint twists (v_j, w_j) in the world frame at the tip,
    d v_j / d q_i = w_min(i,j) x v_max(i,j).
    """
    _serial_chain(robot)
    q = robot.check_q(q)
    model, data = robot.model, robot.data
    frame = model.getFrameId(robot.tip_frame)
    full = pin.computeFrameJacobian(model, data, q, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    linear, angular = full[:3].T, full[3:].T  # one row per joint
    index = np.arange(robot.nq)
    derivative = np.cross(angular[np.minimum.outer(index, index)],
                          linear[np.maximum.outer(index, index)])  # [i, j, axis]
    return derivative[:, :, [AXES[a] for a in robot.task_axes]].transpose(0, 2, 1)


def manipulability(robot, q):
    """w(q) = sqrt(det(J J^T)) (Yoshikawa 1985) [m^m]."""
    J = robot.jacobian(q)
    return float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))


def manipulability_gradient(robot, q):
    """grad w(q) [m^m/rad]: d w / d q_i = w tr((J^+)^T dJ/dq_i)."""
    J = robot.jacobian(q)
    w = manipulability(robot, q)
    if w == 0.0:
        return np.zeros(robot.nq)
    pinv_t = np.linalg.solve(J @ J.T, J)  # (J^+)^T = (J J^T)^-1 J
    return w * np.einsum('mn,imn->i', pinv_t, jacobian_derivatives(robot, q))


def generalized_inverse(robot, q, inverse='pseudoinverse'):
    """(J#, G): the right inverse of the task Jacobian and the metric of gradient steps.

    ``'pseudoinverse'``: J^+ = J^T (J J^T)^-1, G = I (min |qd|);
    ``'inertia'``: J_M^+ = M^-1 J^T (J M^-1 J^T)^-1, G = M^-1 (min qd^T M qd, the kinetic
    energy).
    """
    if inverse not in INVERSES:
        raise ValueError(f'inverse must be one of {INVERSES}, got {inverse!r}')
    J = robot.jacobian(q)
    metric = np.eye(robot.nq) if inverse == 'pseudoinverse' else np.linalg.inv(robot.inertia(q))
    weighted = metric @ J.T
    return weighted @ np.linalg.inv(J @ weighted), metric


# ------------------------------------------------------------------ the motion
TIMINGS = ('minjerk', 'free')


def straight_line(start, goal, T, t, timing='minjerk'):
    """The tip's reference: position [m], velocity [m/s] and acceleration [m/s^2] at ``t``
    along the line from ``start`` to ``goal``, timed s(r), r = t/T:

    ``'minjerk'`` s = 10 r^3 - 15 r^4 + 6 r^5 (rest to rest); ``'free'`` s = (3 r^2 - r^3)/2,
    from rest with the least int s''^2 and free final speed, like the paper's task, which
    fixes only the final position.
    """
    if timing not in TIMINGS:
        raise ValueError(f'timing must be one of {TIMINGS}, got {timing!r}')
    r = np.clip(np.asarray(t, dtype=float) / T, 0.0, 1.0)
    if timing == 'minjerk':
        shape = (10 * r ** 3 - 15 * r ** 4 + 6 * r ** 5,
                 (30 * r ** 2 - 60 * r ** 3 + 30 * r ** 4) / T,
                 (60 * r - 180 * r ** 2 + 120 * r ** 3) / T ** 2)
    else:
        shape = (1.5 * r ** 2 - 0.5 * r ** 3, (3 * r - 1.5 * r ** 2) / T, (3 - 3 * r) / T ** 2)
    start = np.asarray(start, dtype=float)
    step = np.asarray(goal, dtype=float) - start
    return (start + np.multiply.outer(shape[0], step), np.multiply.outer(shape[1], step),
            np.multiply.outer(shape[2], step))


def interval_cost(robot, weights, t, q, qdd):
    """J_c = 1/2 sum_k h_k qdd_k^T Q_k qdd_k for accelerations held over each interval.

    ``t`` (K+1) knots [s], ``q`` (K+1, n) positions [rad] at the knots, ``qdd`` (K, n)
    [rad/s^2]; ``weights`` as for :func:`~paramlearn_ros.core.model.problem.make_criterion`:
    ``'inertia'`` (Q_k = diag M at the interval's mid position) or the diagonal or matrix Q.
    """
    t, q, qdd = (np.asarray(a, dtype=float) for a in (t, q, qdd))
    if q.shape != (len(t), robot.nq) or qdd.shape != (len(t) - 1, robot.nq):
        raise ValueError('need K+1 knots and positions and K interval accelerations')
    h = np.diff(t)
    if isinstance(weights, str):
        if weights != 'inertia':
            raise ValueError(f"weights must be 'inertia' or a matrix, got {weights!r}")
        middle = 0.5 * (q[:-1] + q[1:])
        diag = np.array([robot.inertia_diagonal(qk) for qk in middle])
        return 0.5 * float(h @ np.sum(diag * qdd ** 2, axis=1))
    Q = np.asarray(weights, dtype=float)
    Q = np.diag(Q) if Q.ndim == 1 else Q
    return 0.5 * float(h @ np.einsum('ki,ij,kj->k', qdd, Q, qdd))


@dataclass
class LocalResult:
    """A motion of the local method: knots t [s], q [rad], qd [rad/s] at the knots and the
    acceleration qdd [rad/s^2] held over each interval; its J_c and where it ended."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    cost: float
    endpoint: np.ndarray
    endpoint_error: float
    path_violation: float  # largest excursion beyond the joint limits [rad], 0 inside


def null_profile(t, T):
    """Bell 16 r^2 (1 - r)^2, r = t/T: the null-space motion starts and ends at rest."""
    r = np.clip(t / T, 0.0, 1.0)
    return 16.0 * r ** 2 * (1.0 - r) ** 2


def resolved_rate(problem, weights, null_gain=1.0, inverse='pseudoinverse',
                  position_gain=20.0, dt=1e-3, timing='minjerk'):
    """The local method (eqn 1) to ``problem.goal`` in ``problem.structure.T``.

    ``null_gain`` [rad/s per unit gradient] scales the manipulability ascent (0 gives the
    minimum-norm pseudoinverse solution), ``position_gain`` [1/s] closes the loop on the
    task position, ``timing`` is that of the straight line (:func:`straight_line`). Each
    step the double integrator is driven with the acceleration that reaches the rate
    commanded for the end of the step at the predicted position.
    """
    if not (dt > 0 and null_gain >= 0 and position_gain >= 0):
        raise ValueError('dt must be > 0, null_gain and position_gain >= 0')
    robot, T = problem.robot, problem.structure.T
    steps = max(1, int(round(T / dt)))
    t = np.linspace(0.0, T, steps + 1)
    start = robot.fk(problem.q0)
    p_ref, v_ref, _ = straight_line(start, problem.goal, T, t, timing)
    bell = null_gain * null_profile(t, T)
    q = np.empty((steps + 1, robot.nq))
    qd = np.empty_like(q)
    qdd = np.empty((steps, robot.nq))
    q[0], qd[0] = problem.q0, problem.qd0
    for k in range(steps):
        h = t[k + 1] - t[k]
        q_next = q[k] + h * qd[k]
        J = robot.jacobian(q_next)
        generalized, metric = generalized_inverse(robot, q_next, inverse)
        task_rate = v_ref[k + 1] + position_gain * (p_ref[k + 1] - robot.fk(q_next))
        rate = generalized @ task_rate
        if bell[k + 1] > 0:  # eqn (1): the null-space step up the manipulability gradient
            null_space = np.eye(robot.nq) - generalized @ J
            rate += bell[k + 1] * null_space @ metric @ manipulability_gradient(robot, q_next)
        qdd[k] = (rate - qd[k]) / h
        q[k + 1] = q[k] + h * qd[k] + 0.5 * h * h * qdd[k]
        qd[k + 1] = rate
    endpoint = robot.fk(q[-1])
    violation = float(max(np.max(q - robot.upper), np.max(robot.lower - q), 0.0))
    return LocalResult(t, q, qd, qdd, interval_cost(robot, weights, t, q, qdd), endpoint,
                       float(np.linalg.norm(endpoint - problem.goal)), violation)
