"""The MAP of one torque regression (posterior.maximum) and the log-Cholesky helpers it
rests on, against closed forms, finite differences and an independent solver."""

import numpy as np
import pytest
from scipy.optimize import minimize as scipy_minimize

from paramlearn_ros.core.identification import posterior

import reference_posterior
from paramlearn_ros.core.identification.inertial import (_body_coordinates, _body_parameters,
                                                         _nominal_factor, pseudo_inertia)
from reference_posterior import _body_prior, _reach

BODY = np.array([2.0, 0.1, 0.2, -0.1, 0.3, 0.01, 0.25, 0.02, 0.03, 0.2])  # physical


def factors(count):
    rng = np.random.default_rng(3)
    bodies = [BODY * (1.0 + 0.2 * rng.random()) for _ in range(count)]
    return np.stack([_nominal_factor(body) for body in bodies])


def test_pseudo_inertia_of_several_bodies_is_each_ones():
    rng = np.random.default_rng(4)
    many = BODY + 0.01 * rng.normal(size=(3, 2, 10))
    stacked = pseudo_inertia(many)
    for index in np.ndindex(3, 2):
        assert np.array_equal(stacked[index], pseudo_inertia(many[index]))


def test_coordinates_invert_the_parameters_and_mark_an_unphysical_body():
    F = factors(3)
    theta = 0.4 * np.random.default_rng(5).normal(size=(3, 10))
    x, _ = _body_parameters(F, theta)
    assert np.allclose(_body_coordinates(F, x), theta, atol=1e-12)
    x[1, 0] = -1.0  # a negative mass
    coordinates = _body_coordinates(F, x)
    assert np.all(np.isnan(coordinates[1])) and np.all(np.isfinite(coordinates[[0, 2]]))


def test_the_priors_gradient_and_hessian_are_its_finite_differences():
    F = factors(2)
    theta = 0.3 * np.random.default_rng(6).normal(size=(2, 10))
    x, _ = _body_parameters(F, theta)
    g, H = _body_prior(F, theta)

    def prior(values):
        return 0.5 * np.sum(_body_coordinates(F, values) ** 2, axis=-1)
    step = 1e-6
    for k in range(10):
        e = np.zeros(10)
        e[k] = step
        assert np.allclose((prior(x + e) - prior(x - e)) / (2 * step), g[:, k],
                           rtol=1e-5, atol=1e-6)
        g_plus, g_minus = (_body_prior(F, _body_coordinates(F, x + sign * e))[0]
                           for sign in (1, -1))
        assert np.allclose((g_plus - g_minus) / (2 * step), H[:, :, k], rtol=1e-4,
                           atol=1e-4 * np.abs(H).max())


def test_reach_is_where_the_smallest_pseudo_inertia_eigenvalue_crosses_zero():
    rng = np.random.default_rng(7)
    x = np.concatenate([BODY, 1.3 * BODY])
    for _ in range(5):
        d = rng.normal(size=20)
        t = _reach(x, d)

        def smallest(s):
            return min(np.linalg.eigvalsh(pseudo_inertia(b))[0]
                       for b in (x + s * d).reshape(2, 10))
        assert np.isfinite(t) and smallest(0.999 * t) > 0 > smallest(1.001 * t)
    assert _reach(x, x) == np.inf  # growing every body keeps it physical


def regression(bodies, joints, samples, seed, target=None):
    """Normal equations (posterior.maximum's ``normals``) of random rows over the bodies'
    parameters and a tail of 3 joints + 1 coordinates, with torques of ``target``
    parameters plus noise."""
    rng = np.random.default_rng(seed)
    p = 10 * bodies + 3 * joints + 1
    rows = rng.normal(size=(samples, joints, p))
    target = rng.normal(size=p) if target is None else target
    tau = rows @ target + 0.05 * rng.normal(size=(samples, joints))
    normals = (np.einsum('kjp,kjr->jpr', rows, rows), np.einsum('kjp,kj->jp', rows, tau),
               np.sum(tau ** 2, axis=0), samples, float(samples))
    return normals, rows, tau


def negative_log_posterior(rows, tau, F, z, s, centre, sigma, floor, weights=None):
    """The module's objective summed over the samples themselves (not the normals)."""
    split = 10 * len(F)
    x = posterior.parameters_of(F, z)
    rss = np.sum((rows @ x - tau) ** 2, axis=0)
    samples = len(tau)
    if weights is None:
        data = 0.5 * samples * np.sum(np.log(rss / samples + floor))
    else:
        data = 0.5 * np.sum(weights * rss)
    return (data + 0.5 * np.sum(z[:split] ** 2) / s ** 2
            + 0.5 * np.sum(((z[split:] - centre) / sigma) ** 2))


@pytest.mark.parametrize('weights', [None, 'fixed'])
def test_the_map_is_the_minimum_of_the_summed_objective(weights):
    """Two bodies and two joints: maximum() against L-BFGS-B on the objective summed over
    the samples, in the log-Cholesky coordinates (unbounded) with the tail bounded by 0."""
    F = factors(2)
    truth = posterior.parameters_of(F, np.concatenate(
        [0.3 * np.random.default_rng(8).normal(size=20), [0.2, 0.0, 0.4, 0.1, 0.0, 0.3, 0.01]]))
    normals, rows, tau = regression(2, 2, 60, 9, truth)
    centre, sigma = np.full(7, 0.1), np.full(7, 0.5)
    floor = np.full(2, 1e-8)
    w = None if weights is None else np.array([30.0, 10.0])
    start = np.concatenate([np.zeros(20), centre])
    z = posterior.maximum(normals, F, start, 0.3, centre, sigma, floor,
                          np.ones(27, dtype=bool), weights=w)

    def objective(v):
        return negative_log_posterior(rows, tau, F, v, 0.3, centre, sigma, floor, w)
    reference = scipy_minimize(objective, start, method='L-BFGS-B',
                               bounds=[(None, None)] * 20 + [(0.0, None)] * 7,
                               options={'ftol': 1e-15, 'gtol': 1e-10, 'maxiter': 20000})
    assert np.all(z[20:] >= 0)
    assert objective(z) <= reference.fun + 1e-6
    assert np.allclose(posterior.parameters_of(F, z), posterior.parameters_of(F, reference.x),
                       atol=1e-3)


def test_held_coordinates_keep_their_start_and_a_held_body_is_a_linear_fit():
    """With the bodies held and fixed weights the MAP of the tail is the ridge regression of
    the torques less the bodies' (a linear solve), where no bound is active."""
    F = factors(1)
    normals, rows, tau = regression(1, 2, 80, 10)
    normal, moment = normals[0], normals[1]
    start = np.concatenate([0.1 * np.ones(10), np.zeros(7)])
    free = np.concatenate([np.zeros(10, dtype=bool), np.ones(7, dtype=bool)])
    centre, sigma, w = np.zeros(7), np.full(7, 2.0), np.array([4.0, 9.0])
    z = posterior.maximum(normals, F, start, 0.3, centre, sigma, np.full(2, 1e-12), free,
                          lower_tail=-np.inf, weights=w)
    assert np.array_equal(z[:10], start[:10])
    x_body = posterior.parameters_of(F, start)[:10]
    A = np.einsum('j,jpr->pr', w, normal)
    b = w @ moment
    hessian = A[10:, 10:] + np.diag(1.0 / sigma ** 2)
    ridge = np.linalg.solve(hessian, b[10:] - A[10:, :10] @ x_body + centre / sigma ** 2)
    miss = z[10:] - ridge  # within the documented fraction of a posterior sigma
    assert 0.5 * miss @ hessian @ miss < posterior.DECREASE
    assert np.allclose(z[10:], ridge, rtol=1e-4)


def test_an_unphysical_least_squares_fit_gives_physical_bodies():
    """Torques of a body with a negative mass: its least squares is not physical; the MAP
    stays inside the physical bodies."""
    F = factors(1)
    wrong = posterior.parameters_of(F, np.zeros(17))
    wrong[0] = -3.0
    normals, _, _ = regression(1, 2, 80, 11, wrong)
    z = posterior.maximum(normals, F, np.zeros(17), 1.0, np.zeros(7), np.ones(7),
                          np.full(2, 1e-10), np.ones(17, dtype=bool))
    x = posterior.parameters_of(F, z)
    assert np.all(np.isfinite(z))
    assert np.linalg.eigvalsh(pseudo_inertia(x[:10]))[0] > 0


@pytest.mark.parametrize('weights', [None, 'fixed'])
@pytest.mark.parametrize('body', [True, False])
def test_the_compiled_map_takes_the_numpy_references_steps(weights, body):
    """posterior.maximum (_posterior.cpp) against reference_posterior's numpy: the same
    iterates to rounding over the first Newton steps (the damping's accept or reject
    decisions later amplify rounding), and the same minimum of the objective when both
    converge."""
    F = factors(3)
    truth = posterior.parameters_of(F, np.concatenate(
        [0.3 * np.random.default_rng(11).normal(size=30),
         [0.2, 0.0, 0.4, 0.1, 0.0, 0.3, 0.01, 0.02, 0.05, 0.0]]))
    normals, rows, tau = regression(3, 3, 80, 12, truth)
    centre, sigma = np.full(10, 0.1), np.full(10, 0.5)
    floor, w = np.full(3, 1e-8), None if weights is None else np.array([30.0, 10.0, 3.0])
    start = np.concatenate([0.05 * np.ones(30), centre])
    free = np.ones(40, dtype=bool)
    free[:30] = body
    free[32] = False  # a held tail coordinate
    arguments = (normals, F, start, 0.3, centre, sigma, floor, free)
    for steps in (1, 2, 3):
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(posterior, 'MAX_ITERATIONS', steps)
            z = posterior.maximum(*arguments, weights=w)
        expected = reference_posterior.maximum(*arguments, weights=w, max_iterations=steps)
        assert z[32] == start[32]
        assert np.allclose(z, expected, rtol=1e-8, atol=1e-10), steps
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(posterior, 'DECREASE', 1e-12)
        z = posterior.maximum(*arguments, weights=w)
    expected = reference_posterior.maximum(*arguments, weights=w, decrease=1e-12)

    def objective(v):
        return negative_log_posterior(rows, tau, F, v, 0.3, centre, sigma, floor, w)
    assert abs(objective(z) - objective(expected)) <= 1e-8 * (1.0 + abs(objective(expected)))
    assert np.allclose(z, expected, rtol=1e-5, atol=1e-7)


def test_the_compiled_map_rejects_a_start_outside_the_bodies_and_malformed_arrays():
    F = factors(1)
    normals, _, _ = regression(1, 1, 20, 5, posterior.parameters_of(F, np.zeros(14)))
    centre, sigma, floor = np.full(4, 0.1), np.full(4, 0.5), np.full(1, 1e-8)
    start = np.concatenate([np.full(10, np.nan), centre])  # no physical body
    with pytest.raises(ValueError, match='outside'):
        posterior.maximum(normals, F, start, 0.3, centre, sigma, floor, np.ones(14, bool))
    normal, moment, energy, samples, independent = normals
    with pytest.raises(ValueError, match='moment'):
        posterior.maximum((normal, moment[:, :-1], energy, samples, independent), F,
                          np.zeros(14), 0.3, centre, sigma, floor, np.ones(14, bool))
