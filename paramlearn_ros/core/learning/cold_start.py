"""A first theta without knowledge: a feedback controller's motion fitted by the structure."""

import numpy as np

from ..sim.compiled import tangent as _tangent

# The controller's forward difference of J along qd (J-dot qd) takes this step [s].
JDOT_STEP = 1e-6


# ------------------------------------------------- curve fitting by feedback
def feedback_theta(problem, gain=25.0, damping=10.0, null_damping=2.0, dt=1e-3):
    """First theta by curve fitting a feedback controller's u(t) (§3.2.2, eqns 14-15).

    A resolved-acceleration controller tracks a min-jerk straight line to the goal in task
    space on the model ``qdd = u``; its recorded u(t) is projected on the structure. Per
    step (``_tangent.feedback_run``, C++): J the task Jacobian, J+ its pseudoinverse,
    command = a_ref + damping (v_ref - J qd) + gain (p_ref - h(q)) - J-dot qd (a forward
    difference of J along qd, JDOT_STEP), u = J+ command - null_damping (I - J+ J) qd, and
    q, qd integrated exactly over the step at constant u.
    """
    s, robot = problem.structure, problem.robot
    steps = int(round(s.T / dt))
    t = np.linspace(0.0, s.T, steps + 1)
    start = robot.fk(problem.q0)
    r = t / s.T  # the min-jerk reference at every step
    shapes = np.stack([10 * r ** 3 - 15 * r ** 4 + 6 * r ** 5,
                       (30 * r ** 2 - 60 * r ** 3 + 30 * r ** 4) / s.T,
                       (60 * r - 180 * r ** 2 + 120 * r ** 3) / s.T ** 2], axis=1)
    reference = shapes[:, :, None] * (problem.goal - start)  # (steps + 1, 3, m): p, v, a
    reference[:, 0] += start
    u_log = np.empty((steps + 1, robot.nq))
    _tangent.feedback_run({
        **robot.kinematics_spec(), 'steps': steps + 1,
        'q0': np.array(problem.q0, float), 'qd0': np.array(problem.qd0, float),
        'reference': np.ascontiguousarray(reference), 'u': u_log, 'gain': float(gain),
        'damping': float(damping), 'null_damping': float(null_damping), 'dt': float(dt),
        'eps': JDOT_STEP})
    if not np.all(np.isfinite(u_log)):
        raise ValueError('the feedback controller diverged (a singular Jacobian on its way)')
    weights = np.full(steps + 1, dt)
    weights[[0, -1]] = dt / 2
    return s.fit(t, u_log, weights)
