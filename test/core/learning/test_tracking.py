"""The closed-loop model of ours on a JTC (core.learning.tracking) against independent
references: a known linear error dynamics simulated by scipy.signal.lsim, a known static
gravity error, finite differences of the map; and its validation refusing a bad model."""

import numpy as np
import pytest
from scipy.signal import lsim

from core_fixtures import spatial_setup
from paramlearn_ros.core.config import build_setup, node_parameters
from paramlearn_ros.core.learning.tracking import (TrackingModel, TrackingRecord,
                                                   _fit_static, fit_tracking)

GOALS = ((2.0, 1.5), (2.0, 1.0), (1.5, 1.2))


@pytest.fixture(scope='module')
def planar4():
    setup = build_setup(node_parameters('planar4_jtc.yaml', 'learner'))
    return setup


def thetas(problem, count, seed=3):
    """Rest-to-rest thetas of moderate motion (about 0.3 rad per joint)."""
    rng = np.random.default_rng(seed)
    return [rng.normal(0.0, 2.0, problem.structure.dim) for _ in range(count)]


def true_motion(problem, theta, a, b, c, beta, rate=500.0, tail=0.3):
    """The joints of e'' = -a e - b e' - c r'' + beta (per joint) from rest at the static
    error beta / a, by scipy.signal.lsim (a first-order hold on a 0.1 ms grid), sampled at
    ``rate`` [Hz]: (t, q, qd)."""
    T, n = problem.structure.T, problem.robot.nq
    t = np.arange(0.0, T + tail, 1.0 / rate)
    fine = np.linspace(0.0, t[-1], int(round(t[-1] / 1e-4)) + 1)
    rdd = problem.trajectory(theta, np.minimum(fine, T))[2]
    rdd[fine > T] = 0.0
    e, ed = np.empty((len(t), n)), np.empty((len(t), n))
    for j in range(n):
        system = ([[0.0, 1.0], [-a[j], -b[j]]], [[0.0], [1.0]], np.eye(2), np.zeros((2, 1)))
        _, _, x = lsim(system, -c[j] * rdd[:, j] + beta[j], fine, X0=[beta[j] / a[j], 0.0])
        e[:, j] = np.interp(t, fine, x[:, 0])
        ed[:, j] = np.interp(t, fine, x[:, 1])
    r, rd, _ = problem.trajectory(theta, np.minimum(t, T))
    rd[t > T] = 0.0
    return t, r + e, rd + ed


def at_T_record(problem, theta, motion, beta, a):
    t, q, qd = motion
    T = problem.structure.T
    q_end = np.array([np.interp(T, t, q[:, j]) for j in range(q.shape[1])])
    return TrackingRecord(t, q, qd, problem.q0 + beta / a, np.zeros(len(beta)), q_end, True)


def test_the_error_dynamics_at_T_match_an_independent_integration(planar4):
    problem = planar4.problem(GOALS[0])
    n = problem.robot.nq
    a = (2 * np.pi * np.array([6.0, 5.0, 7.0, 4.0])) ** 2  # [1/s^2]
    b = 2 * np.sqrt(a) * np.array([1.0, 0.8, 1.1, 0.9])  # [1/s]
    c = np.array([1.0, 0.9, 1.0, 0.7])
    beta = np.array([2e-3, -1e-3, 0.0, 5e-4]) * a * 0.1
    trials = []  # two goals' trials (the trace model is judged on held-out goals)
    for k, theta in enumerate(thetas(problem, 4)):
        goal_problem = planar4.problem(GOALS[k % 2])
        record = at_T_record(goal_problem, theta, true_motion(goal_problem, theta, a, b, c,
                                                              beta), beta, a)
        trials.append((goal_problem, theta, record))
    one_goal = fit_tracking(trials[0::2])[0]  # one goal's trials: no trace model yet
    assert one_goal is None or one_goal.kind == 'static'

    model, reason = fit_tracking(trials)
    assert model is not None, reason
    assert model.kind == 'dynamic' and model.score < 0.05 * model.nominal_score
    fitted = np.array(model.coefficients)  # rows: A_j, B_j, C_j over the joints, p_j
    np.testing.assert_allclose(fitted[:, :n], np.diag(a), rtol=0.02, atol=0.02 * a.max())
    np.testing.assert_allclose(fitted[:, 2 * n:3 * n], np.diag(c), atol=0.02)
    new = thetas(problem, 1, seed=11)[0]
    t, q, _ = true_motion(problem, new, a, b, c, beta)
    T = problem.structure.T
    true_error = np.array([np.interp(T, t, q[:, j]) for j in range(n)]) - (
        problem.final_joints(new))
    predicted = model.error(problem, new)
    assert np.max(np.abs(predicted - true_error)) < 0.02 * np.max(np.abs(true_error))
    # the map's gain is its derivative (finite differences of the prediction)
    endpoint_map, step = model.endpoint_map(problem, new), 1e-4
    for k in (0, 5, 11):
        delta = np.zeros_like(new)
        delta[k] = step
        numeric = (model.endpoint_map(problem, new + delta)(new + delta)
                   - model.endpoint_map(problem, new - delta)(new - delta)) / (2 * step)
        np.testing.assert_allclose(endpoint_map.gain[:, k], numeric, atol=1e-9)


def test_a_gravity_error_at_rest_is_learned_on_the_panda():
    setup, _ = spatial_setup('panda_jtc.yaml')
    problem = setup.problem(setup.robot.fk(setup.q0))
    robot, n = problem.robot, problem.robot.nq
    kp = np.array([900, 2350, 1540, 1500, 250, 150, 50], float)
    zero = np.zeros(n)

    def rest_error(q):  # a PD on a gravity compensation 5 % short
        return -0.05 * robot.inverse_dynamics(q, zero, zero) / kp

    trials = []
    for theta in thetas(problem, 3, seed=5):
        theta = 0.1 * theta
        q_ref = problem.final_joints(theta)
        start = problem.q0 + rest_error(problem.q0)
        t = np.linspace(0.0, 1.5, 10)
        record = TrackingRecord(t, np.tile(q_ref, (10, 1)), np.zeros((10, n)), start,
                                np.zeros(n), q_ref + rest_error(q_ref), False)
        trials.append((problem, theta, record))
    model, reason = fit_tracking(trials)
    assert model is not None, reason
    assert model.kind == 'static' and 'gravity' in model.form
    # joint 1's axis is vertical: no gravity torque, only its rounding, which is no regressor
    assert np.all(model.coefficients[0] == 0.0)
    # fitted on the rest at q0 alone (trials measured at T), where the wrist's gravity
    # torque is rounding (-8e-18 N m) and its error friction's (1e-4 rad), the form
    # predicts a bounded error elsewhere
    stuck = np.array([0, 0, 0, 0, 0, 0, 1e-4])
    at_q0 = _fit_static([(p, th, TrackingRecord(
        r.t, r.q, r.qd, r.q_start + stuck, r.start_approach, r.q_start + stuck, True))
        for p, th, r in trials], 'gravity')
    model_at_q0 = TrackingModel('static', 'gravity', at_q0, np.zeros(n), 0.0, 0.0, 0)
    for theta in thetas(problem, 3, seed=6):
        assert np.max(np.abs(model_at_q0.error(problem, 0.1 * theta))) < 1e-2
    new = 0.1 * thetas(problem, 1, seed=8)[0]
    q_ref = problem.final_joints(new)
    np.testing.assert_allclose(model.error(problem, new), rest_error(q_ref), atol=1e-9)


def test_validation_refuses_a_model_that_does_not_predict_held_out_trials(planar4):
    problem = planar4.problem(GOALS[1])
    n = problem.robot.nq
    rng = np.random.default_rng(2)
    trials = []
    for theta in thetas(problem, 4, seed=9):  # a scatter unrelated to anything learnable
        q_ref = problem.final_joints(theta)
        record = TrackingRecord(np.zeros(1), q_ref[None], np.zeros((1, n)),
                                problem.q0 + rng.normal(0, 1e-4, n), np.zeros(n),
                                q_ref + rng.normal(0, 1e-4, n), False)
        trials.append((problem, theta, record))
    model, reason = fit_tracking(trials)
    assert model is None
    assert 'better than the nominal model' in reason
    # an ideal arm (no error at all) has nothing to learn either
    ideal = [(p, th, TrackingRecord(r.t, r.q, r.qd, p.q0, r.start_approach,
                                    p.final_joints(th), False)) for p, th, r in trials]
    assert fit_tracking(ideal)[0] is None
