"""The point-to-point task and its criteria against naive quadrature and perturbation."""

import numpy as np
import pytest
from scipy import integrate

from core_fixtures import (
    THETA0, THETA0_ENDPOINT, numeric_jacobian, paper_setup, planar_fk, planar_rod_inertia,
    planar4_urdf, urdf_links_and_joints)
from paramlearn_ros.core.structure.basis import Structure
from paramlearn_ros.core.model.problem import (ConstantWeight, InertiaWeight, PointToPoint,
                                               make_criterion, perturbation_gradient)

GOAL = np.array([2.0, 1.5])
THETA1 = np.random.default_rng(21).normal(scale=1.5, size=12)


def problem_with(structure):
    setup = paper_setup()
    return PointToPoint(setup.robot, structure, setup.q0, setup.qd0, GOAL)


def naive_cost(problem, theta, weight):
    """1/2 int_0^T sum_i weight_i(q(t)) u_i(t)^2 dt by adaptive quadrature."""
    s = problem.structure

    def integrand(t):
        u = s.acceleration(theta, t)[0]
        q = s.position(theta, t, problem.q0, problem.qd0)[0]
        return 0.5 * weight(q) @ u ** 2

    points = [p for p in s.breakpoints() if 0 < p < s.T]
    return integrate.quad(integrand, 0.0, s.T, points=points or None, epsrel=1e-11,
                          epsabs=1e-12, limit=200)[0]


def test_theta0_reaches_the_paper_endpoint():
    problem = paper_setup().problem(GOAL)
    np.testing.assert_allclose(problem.endpoint(THETA0), THETA0_ENDPOINT, atol=0.005)
    # eqn (18) for monomials: q_T = q0 + T qd0 + sum_j theta_j T^(j+2) / ((j+1)(j+2))
    moments = np.array([1 / 2, 1 / 6, 1 / 12])
    q_final = problem.q0 + THETA0.reshape(4, 3) @ moments
    np.testing.assert_allclose(problem.final_joints(THETA0), q_final, atol=1e-14)
    np.testing.assert_allclose(problem.endpoint(THETA0), planar_fk(q_final), atol=1e-12)


@pytest.mark.parametrize('theta', [THETA0, THETA1])
def test_sensitivity_is_the_derivative_of_the_endpoint(theta):
    problem = paper_setup().problem(GOAL)
    np.testing.assert_allclose(problem.sensitivity(problem.final_joints(theta)),
                               numeric_jacobian(problem.endpoint, theta), atol=1e-8)


@pytest.mark.parametrize('structure', [
    Structure('monomial', 3, 1.0, 4), Structure('legendre', 4, 1.3, 4),
    Structure('blockpulse', 5, 0.8, 4)])
@pytest.mark.parametrize('Q', [np.array([4.0, 3.0, 2.0, 1.0]),
                               np.array([[2, 0.3, 0, 0], [0.3, 1, 0, 0.1],
                                         [0, 0, 1, 0], [0, 0.1, 0, 3.0]])])
def test_constant_weight_is_half_the_integral_of_u_Q_u(structure, Q):
    criterion = ConstantWeight(structure, Q)
    theta = np.random.default_rng(22).normal(size=structure.dim)
    matrix = np.diag(Q) if Q.ndim == 1 else Q

    def integrand(t):
        u = structure.acceleration(theta, t)[0]
        return 0.5 * u @ matrix @ u

    points = [p for p in structure.breakpoints() if 0 < p < structure.T] or None
    expected = integrate.quad(integrand, 0, structure.T, points=points, epsrel=1e-12)[0]
    assert criterion.value(theta) == pytest.approx(expected, rel=1e-10)
    np.testing.assert_allclose(criterion.gradient(theta),
                               perturbation_gradient(criterion.value, theta), rtol=1e-7,
                               atol=1e-8)
    np.testing.assert_allclose(criterion.quadratic_weight(theta), criterion.S_Q)


def test_constant_weight_rejects_indefinite_Q():
    with pytest.raises(ValueError):
        ConstantWeight(Structure('monomial', 3, 1.0, 2), [1.0, -1.0])


@pytest.mark.parametrize('structure', [Structure('monomial', 3, 1.0, 4),
                                       Structure('legendre', 3, 1.3, 4)])
@pytest.mark.parametrize('theta', [THETA0, THETA1])
def test_inertia_weight_value_and_gradient(structure, theta):
    problem = problem_with(structure)
    criterion = InertiaWeight(problem)
    links, _ = urdf_links_and_joints(planar4_urdf())
    rods = [np.array([links[f'link{k}'][i] for k in range(1, 5)]) for i in range(3)]
    expected = naive_cost(problem, theta, lambda q: np.diag(planar_rod_inertia(q, *rods)))
    assert criterion.value(theta) == pytest.approx(expected, rel=1e-9)
    # the analytic gradient (RNEA derivatives) against parameter perturbation (§6)
    np.testing.assert_allclose(criterion.gradient(theta),
                               perturbation_gradient(criterion.value, theta, step=1e-5),
                               rtol=1e-6, atol=1e-6 * np.abs(criterion.value(theta)))


def test_inertia_weight_local_model_uses_the_mean_diagonal():
    problem = paper_setup().problem(GOAL)
    criterion = InertiaWeight(problem)
    robot, s = problem.robot, problem.structure

    def diagonal(t, i):
        return robot.inertia_diagonal(s.position(THETA1, t, problem.q0, problem.qd0)[0])[i]

    mean = np.array([integrate.quad(diagonal, 0, s.T, args=(i,))[0] for i in range(4)]) / s.T
    np.testing.assert_allclose(criterion.quadratic_weight(THETA1),
                               s.weighted_gram(np.diag(mean)), rtol=1e-9)


def test_make_criterion_dispatches_on_the_weights():
    problem = paper_setup().problem(GOAL)
    assert isinstance(make_criterion(problem, 'inertia'), InertiaWeight)
    constant = make_criterion(problem, [4.0, 3.0, 2.0, 1.0])
    assert isinstance(constant, ConstantWeight)
    np.testing.assert_array_equal(constant.Q, np.diag([4.0, 3.0, 2.0, 1.0]))
    with pytest.raises(ValueError):
        make_criterion(problem, 'energy')


def test_trajectory_and_path_violation():
    problem = paper_setup().problem(GOAL)
    t = np.linspace(0, 1, 11)
    q, qd, qdd = problem.trajectory(THETA0, t)
    np.testing.assert_allclose(q[0], problem.q0)
    np.testing.assert_allclose(q[-1], problem.final_joints(THETA0))
    np.testing.assert_allclose(qdd, problem.structure.acceleration(THETA0, t))
    assert qd.shape == (11, 4)
    assert problem.path_violation(THETA0) == 0.0
    # joint 1 driven by u = 60 rad/s^2 ends at q0 + 30 rad, far beyond 2 pi
    push = np.zeros(12)
    push[0] = 60.0
    assert problem.path_violation(push) == pytest.approx(problem.q0[0] + 30 - 6.2832,
                                                         rel=1e-9)


def test_point_to_point_validates_its_inputs():
    setup = paper_setup()
    s = setup.structure
    with pytest.raises(ValueError):
        PointToPoint(setup.robot, Structure('monomial', 3, 1.0, 3), setup.q0, setup.qd0, GOAL)
    with pytest.raises(ValueError):
        PointToPoint(setup.robot, s, setup.q0, setup.qd0, [1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        PointToPoint(setup.robot, s, setup.q0, [0, 0, np.nan, 0], GOAL)
    with pytest.raises(ValueError):
        PointToPoint(setup.robot, s, setup.q0[:3], setup.qd0, GOAL)
    moved = setup.problem(GOAL).with_goal([1.0, 1.0])
    np.testing.assert_array_equal(moved.goal, [1.0, 1.0])
