"""A first theta without knowledge: a feedback controller's motion fitted by the structure."""

import numpy as np
import pinocchio as pin


# ------------------------------------------------- curve fitting by feedback
def feedback_theta(problem, gain=25.0, damping=10.0, null_damping=2.0, dt=1e-3):
    """First theta by curve fitting a feedback controller's u(t) (§3.2.2, eqns 14-15).

    A resolved-acceleration controller tracks a min-jerk straight line to the goal in task
    space on the model ``qdd = u``; its recorded u(t) is projected on the structure.
    """
    s, robot = problem.structure, problem.robot
    steps = int(round(s.T / dt))
    t = np.linspace(0.0, s.T, steps + 1)
    q, qd = problem.q0.copy(), problem.qd0.copy()
    start = robot.fk(q)
    r = t / s.T  # the min-jerk reference at every step at once
    shapes = np.stack([10 * r ** 3 - 15 * r ** 4 + 6 * r ** 5,
                       (30 * r ** 2 - 60 * r ** 3 + 30 * r ** 4) / s.T,
                       (60 * r - 180 * r ** 2 + 120 * r ** 3) / s.T ** 2], axis=1)
    reference = shapes[:, :, None] * (problem.goal - start)  # (steps + 1, 3, m): p, v, a
    reference[:, 0] += start
    fk, jacobian = _kinematics(robot)
    identity = np.eye(robot.nq)
    u_log = np.empty((steps + 1, robot.nq))
    eps = 1e-6
    for k in range(steps + 1):
        p_ref, v_ref, a_ref = reference[k]
        J = jacobian(q)
        jdot_qd = (jacobian(q + eps * qd) - J) @ qd / eps
        command = a_ref + damping * (v_ref - J @ qd) + gain * (p_ref - fk(q)) - jdot_qd
        J_pinv = J.T @ np.linalg.inv(J @ J.T)  # J has full row rank along the line
        u = J_pinv @ command - null_damping * (identity - J_pinv @ J) @ qd
        u_log[k] = u
        q = q + dt * qd + 0.5 * dt ** 2 * u
        qd = qd + dt * u
    weights = np.full(steps + 1, dt)
    weights[[0, -1]] = dt / 2
    return s.fit(t, u_log, weights)


def _kinematics(robot):
    """(h, J) of ``robot`` as :meth:`~..model.robot.RobotModel.fk` and ``jacobian`` compute
    them, without their checks of the joint vector (the loop's own iterates)."""
    model, data, frame, rows = robot.model, robot.data, robot._frame_id, robot._rows

    def fk(q):
        pin.framesForwardKinematics(model, data, q)
        return data.oMf[frame].translation[rows]

    def jacobian(q):
        return pin.computeFrameJacobian(model, data, q, frame,
                                        pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[:3][rows]

    return fk, jacobian
