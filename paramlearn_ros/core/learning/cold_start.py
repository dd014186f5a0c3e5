"""A first theta without knowledge: a feedback controller's motion fitted by the structure."""

import numpy as np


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
    u_log = np.empty((steps + 1, robot.nq))
    for k, tk in enumerate(t):
        r = tk / s.T
        shape = np.array([10 * r ** 3 - 15 * r ** 4 + 6 * r ** 5,
                          (30 * r ** 2 - 60 * r ** 3 + 30 * r ** 4) / s.T,
                          (60 * r - 180 * r ** 2 + 120 * r ** 3) / s.T ** 2])
        p_ref = start + shape[0] * (problem.goal - start)
        v_ref, a_ref = shape[1:, None] * (problem.goal - start)
        J = robot.jacobian(q)
        eps = 1e-6
        jdot_qd = (robot.jacobian(q + eps * qd) - J) @ qd / eps
        command = a_ref + damping * (v_ref - J @ qd) + gain * (p_ref - robot.fk(q)) - jdot_qd
        J_pinv = np.linalg.pinv(J)
        u = J_pinv @ command - null_damping * (np.eye(robot.nq) - J_pinv @ J) @ qd
        u_log[k] = u
        q = q + dt * qd + 0.5 * dt ** 2 * u
        qd = qd + dt * u
    weights = np.full(steps + 1, dt)
    weights[[0, -1]] = dt / 2
    return s.fit(t, u_log, weights)
