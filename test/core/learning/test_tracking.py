"""The closed-loop model of ours on a JTC (core.learning.tracking) against independent
references: a known linear error dynamics simulated by scipy.signal.lsim, a known PD on a
rigid body with rotor inertia and Coulomb friction integrated by RK4 on a fine step, a known
static gravity error, finite differences of the map; and its validation refusing a bad
model."""

import numpy as np
import pytest
from scipy.signal import lsim

from core_fixtures import spatial_setup
from paramlearn_ros.core.config import build_setup, node_parameters
import pinocchio as pin

from paramlearn_ros.core.learning.tracking import (TrackingModel, TrackingRecord,
                                                   _fit_static, _rigid_finals, fit_tracking)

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


def pd_motion(problem, theta, kp, kd, coulomb, armature, step=2.5e-4, rate=100.0):
    """The joints of a PD on the tracking error driving ``problem``'s rigid body with the
    rotor inertias ``armature`` [kg m^2] and Coulomb friction coulomb tanh(qd / v) [N m]
    (v the model's Coulomb velocity), from rest at q0, by classical RK4 on ``step`` [s]
    (pinocchio's ABA), sampled at ``rate`` [Hz] on [0, T] (T the last sample): (t, q, qd)."""
    robot, T = problem.robot, problem.structure.T
    model = robot.model.copy()
    model.armature = np.asarray(armature, float)
    data = model.createData()

    def reference(t):
        r, rd, _ = problem.trajectory(theta, np.array([min(t, T)]))
        return r[0], rd[0]

    def derivative(t, q, qd):
        r, rd = reference(t)
        tau = kp * (r - q) + kd * (rd - qd) - coulomb * np.tanh(qd / robot.coulomb_velocity)
        return qd, pin.aba(model, data, q, qd, tau)

    steps, every = int(round(T / step)), int(round(1.0 / (rate * step)))
    q, qd = problem.q0.copy(), np.zeros(robot.nq)
    t_out, q_out, qd_out = [0.0], [q], [qd]
    for k in range(steps):
        t = k * step
        k1 = derivative(t, q, qd)
        k2 = derivative(t + step / 2, q + step / 2 * k1[0], qd + step / 2 * k1[1])
        k3 = derivative(t + step / 2, q + step / 2 * k2[0], qd + step / 2 * k2[1])
        k4 = derivative(t + step, q + step * k3[0], qd + step * k3[1])
        q = q + step / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        qd = qd + step / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        if (k + 1) % every == 0:
            t_out.append((k + 1) * step)
            q_out.append(q)
            qd_out.append(qd)
    return np.array(t_out), np.array(q_out), np.array(qd_out)


def test_a_pd_on_a_rigid_body_at_T_is_learned_and_predicts_a_new_reference(planar4):
    kp = np.array([2600.0, 1700.0, 1000.0, 470.0])  # [N m/rad], about 6 Hz on each joint
    kd = np.array([137.0, 90.0, 54.0, 25.0])  # [N m s/rad]
    coulomb = np.array([0.5, 0.4, 0.3, 0.2])  # [N m]
    armature = np.array([0.05, 0.0, 0.02, 0.01])  # [kg m^2], joint 2 none
    trials = []
    for k, theta in enumerate(thetas(planar4.problem(GOALS[0]), 3, seed=4)):
        problem = planar4.problem(GOALS[k % 2])  # two goals: judged on held-out goals
        theta = 3.0 * theta  # about 1 rad per joint, as the bench's goals
        t, q, qd = pd_motion(problem, theta, kp, kd, coulomb, armature)
        trials.append((problem, theta, TrackingRecord(t, q, qd, problem.q0, np.zeros(4), q[-1],
                                                      True)))
    model, reason = fit_tracking(trials)
    assert model is not None, reason
    assert model.kind == 'rigid' and model.score < 0.01 * model.nominal_score
    p, d, a, c, m = np.array(model.coefficients).T
    np.testing.assert_allclose(p, kp, rtol=0.03)
    np.testing.assert_allclose(d, kd, rtol=0.1)
    np.testing.assert_allclose(-c, coulomb, rtol=0.1)
    # the rotor inertias to 1 % of joint 1's inertia at q0 (1.8 kg m^2): q'' is differentiated
    # from 100 Hz velocities
    np.testing.assert_allclose(m, armature, atol=0.015)
    assert np.all(m >= 0) and np.all(a == 0)  # a horizontal arm: no gravity regressor
    problem = planar4.problem(GOALS[2])
    new = 3.0 * thetas(problem, 1, seed=12)[0]
    t, q, _ = pd_motion(problem, new, kp, kd, coulomb, armature)
    true_error = q[-1] - problem.final_joints(new)
    predicted = model.error(problem, new)
    J = problem.robot.jacobian(q[-1])
    miss = np.linalg.norm(J @ (predicted - true_error))
    assert np.linalg.norm(true_error) > 1e-3  # a lag at T worth predicting
    assert miss < 0.01 * np.linalg.norm(J @ true_error)  # 9.1 mm of lag at the tip: 78 um
    # the map is exact at the theta it is taken at, with the nominal gain
    endpoint_map = model.endpoint_map(problem, new)
    np.testing.assert_allclose(endpoint_map(new), problem.final_joints(new) + predicted,
                               atol=1e-12)
    np.testing.assert_array_equal(endpoint_map.gain, problem.structure.endpoint_matrix)
    # runs side by side are the runs one at a time
    other = 3.0 * thetas(problem, 1, seed=13)[0]
    start = problem.q0 + model.e_start
    both = _rigid_finals(problem, [(new, model.coefficients, start),
                                   (other, model.coefficients, start)])
    np.testing.assert_allclose(both[1], _rigid_finals(
        problem, [(other, model.coefficients, start)])[0], atol=1e-12)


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
