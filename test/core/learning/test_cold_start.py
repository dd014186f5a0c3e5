"""The feedback cold start against the controller written out step by step."""

import numpy as np
import pytest

from core_fixtures import TABLE2_GOALS, paper_setup, spatial_setup
from paramlearn_ros.core.learning.cold_start import feedback_theta


def reference_theta(problem, gain=25.0, damping=10.0, null_damping=2.0, dt=1e-3):
    """§3.2.2's resolved-acceleration controller on qdd = u, each step with the robot's
    checked fk and Jacobian and numpy's pseudoinverse, fitted by the structure."""
    s, robot = problem.structure, problem.robot
    steps = int(round(s.T / dt))
    t = np.linspace(0.0, s.T, steps + 1)
    q, qd = problem.q0.copy(), problem.qd0.copy()
    start, delta = robot.fk(q), problem.goal - robot.fk(q)
    u_log = np.empty((steps + 1, robot.nq))
    for k, tk in enumerate(t):
        r = tk / s.T
        p_ref = start + (10 * r ** 3 - 15 * r ** 4 + 6 * r ** 5) * delta
        v_ref = (30 * r ** 2 - 60 * r ** 3 + 30 * r ** 4) / s.T * delta
        a_ref = (60 * r - 180 * r ** 2 + 120 * r ** 3) / s.T ** 2 * delta
        J = robot.jacobian(q)
        jdot_qd = (robot.jacobian(q + 1e-6 * qd) - J) @ qd / 1e-6
        J_pinv = np.linalg.pinv(J)
        u = (J_pinv @ (a_ref + damping * (v_ref - J @ qd) + gain * (p_ref - robot.fk(q))
                       - jdot_qd) - null_damping * (np.eye(robot.nq) - J_pinv @ J) @ qd)
        u_log[k] = u
        q, qd = q + dt * qd + 0.5 * dt ** 2 * u, qd + dt * u
    weights = np.full(steps + 1, dt)
    weights[[0, -1]] = dt / 2
    return s.fit(t, u_log, weights)


@pytest.mark.parametrize('which', ['planar4', 'panda'])
def test_feedback_theta_is_the_controller_fitted(which):
    setup = paper_setup() if which == 'planar4' else spatial_setup('panda.yaml')[0]
    start = setup.robot.fk(setup.q0)
    goals = TABLE2_GOALS[:2] if which == 'planar4' else [start + [0.1, -0.1, 0.05]]
    for goal in goals:
        problem = setup.problem(np.asarray(goal, float))
        theta, reference = feedback_theta(problem), reference_theta(problem)
        # the pseudoinverse's rounding, through the finite difference of J (1 / 1e-6)
        np.testing.assert_allclose(theta, reference, rtol=0, atol=1e-9 * np.abs(reference).max())
        assert np.linalg.norm(problem.endpoint(theta) - problem.goal) < 0.5
