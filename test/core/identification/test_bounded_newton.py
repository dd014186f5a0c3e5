"""The bounded Newton method against closed forms and an independent bounded solver."""

import numpy as np
import pytest
from scipy.optimize import minimize as scipy_minimize

from reference_bounded_newton import minimize  # _posterior.cpp's, in numpy


def quadratic(A, b):
    def cost(u):
        return 0.5 * u @ A @ u - b @ u

    def derivatives(u):
        return A @ u - b, A
    return cost, derivatives


def test_an_unbounded_quadratic_is_solved_in_one_step():
    rng = np.random.default_rng(1)
    M = rng.normal(size=(6, 6))
    A, b = M @ M.T + 6 * np.eye(6), rng.normal(size=6)
    u, f, iterations = minimize(*quadratic(A, b), np.zeros(6), np.full(6, -np.inf), 1e-12)
    assert np.allclose(u, np.linalg.solve(A, b), atol=1e-9)
    assert iterations <= 3
    assert np.isclose(f, -0.5 * b @ np.linalg.solve(A, b))


def test_a_bounded_quadratic_meets_the_kkt_conditions_and_lbfgsb():
    rng = np.random.default_rng(2)
    M = rng.normal(size=(8, 8))
    A = M @ M.T + 0.5 * np.eye(8)
    b = rng.normal(size=8) * 3
    lower = np.array([-np.inf, -np.inf, 0.0, 0.0, 0.0, 0.5, -1.0, 0.0])
    cost, derivatives = quadratic(A, b)
    u, _, _ = minimize(cost, derivatives, np.ones(8), lower, 1e-14)
    g = A @ u - b
    bounded = np.isfinite(lower)
    active = bounded & np.isclose(u, lower, atol=1e-10)
    assert np.all(u >= lower)
    assert np.any(active)  # the bounds matter in this problem
    assert np.all(np.abs(g[~active]) < 1e-7)
    assert np.all(g[active] > -1e-9)  # the gradient pushes outwards where held
    reference = scipy_minimize(cost, np.ones(8), jac=lambda v: derivatives(v)[0],
                               method='L-BFGS-B',
                               bounds=[(lo if np.isfinite(lo) else None, None) for lo in lower],
                               options={'ftol': 1e-15, 'gtol': 1e-12, 'maxiter': 10000})
    assert np.allclose(u, reference.x, atol=1e-5)


def test_rosenbrock_converges_from_its_classical_start():
    def cost(u):
        return 100.0 * (u[1] - u[0] ** 2) ** 2 + (1.0 - u[0]) ** 2

    def derivatives(u):
        x, y = u
        gradient = np.array([-400.0 * x * (y - x * x) - 2.0 * (1.0 - x), 200.0 * (y - x * x)])
        hessian = np.array([[1200.0 * x * x - 400.0 * y + 2.0, -400.0 * x],
                            [-400.0 * x, 200.0]])
        return gradient, hessian
    u, f, iterations = minimize(cost, derivatives, np.array([-1.2, 1.0]),
                                np.full(2, -np.inf), 1e-20)
    assert np.allclose(u, [1.0, 1.0], atol=1e-6) and f < 1e-12
    assert iterations < 100


def test_a_step_is_kept_inside_the_domain():
    """f = u - log(u) on u > 0 (minimum at 1) from 10: the full Newton step from there
    leaves the domain (u = 10 - 90 < 0); each is cut to the fraction of the way to 0."""
    def cost(u):
        return float(u[0] - np.log(u[0])) if u[0] > 0 else np.inf

    def derivatives(u):
        return np.array([1.0 - 1.0 / u[0]]), np.array([[1.0 / u[0] ** 2]])

    visited = []

    def reach(u, d):
        visited.append(u[0])
        return -u[0] / d[0] if d[0] < 0 else np.inf
    u, _, _ = minimize(cost, derivatives, np.array([10.0]), np.array([-np.inf]), 1e-14,
                       reach=reach)
    assert np.isclose(u[0], 1.0, atol=1e-7)
    assert visited and all(value > 0 for value in visited)


def test_a_start_outside_the_domain_is_a_value_error():
    with pytest.raises(ValueError, match='domain'):
        minimize(lambda u: np.inf, lambda u: (u, np.eye(1)), np.zeros(1), np.full(1, -np.inf))
    with pytest.raises(ValueError):
        minimize(lambda u: 0.0, lambda u: (u, np.eye(1)), np.zeros(2), np.zeros(3))


def test_a_minimum_at_the_start_ends_at_once():
    cost, derivatives = quadratic(np.eye(3), np.zeros(3))
    u, f, iterations = minimize(cost, derivatives, np.zeros(3), np.full(3, -np.inf), 1e-12)
    assert np.all(u == 0.0) and f == 0.0 and iterations <= 1
