"""The MAP of one torque regression written out in numpy: the objective, its gradient and
Hessian of posterior.maximum's module doc minimised by the bounded Newton method of
reference_bounded_newton; the reference the compiled posterior.maximum (_posterior.cpp) is
compared with (test_posterior.py)."""

import numpy as np

from paramlearn_ros.core.identification.inertial import (_BODY, _body_coordinates,
                                                         _body_prior, _reach)
from paramlearn_ros.core.identification.normals import residual_sums
from paramlearn_ros.core.identification.posterior import (DECREASE, MAX_ITERATIONS,
                                                          free_layout, parameters_of)

import reference_bounded_newton as bounded_newton


def maximum(normals, factors, start, prior_scale, tail_centre, tail_sigma, floor, free,
            lower_tail=0.0, weights=None, decrease=DECREASE, max_iterations=MAX_ITERATIONS):
    """posterior.maximum's MAP coordinates z in numpy (its arguments; ``decrease`` and
    ``max_iterations`` the minimisation's)."""
    normal, moment, energy, samples, independent = normals
    split, body, tail, columns, ends = free_layout(factors, free)
    x_start = parameters_of(factors, start)
    centre, weight = tail_centre[tail - split], 1.0 / tail_sigma[tail - split] ** 2
    local = normal[:, columns][:, :, columns]
    bodies = len(factors)

    def parameters(u):
        x = x_start.copy()
        x[columns] = u
        return x

    def variance(x, product=None):
        return residual_sums(normal, moment, energy, x, product) / samples + floor

    last = [None, None]  # the last u whose coordinates were found, and those

    def coordinates(u):
        if last[0] is None or not np.array_equal(last[0], u[:split]):
            body_parameters = u[:split].reshape(bodies, _BODY)
            last[:] = u[:split].copy(), _body_coordinates(factors, body_parameters)
        return last[1]

    def data_cost(x):
        if weights is None:
            return 0.5 * independent * np.sum(np.log(variance(x)))
        return 0.5 * samples * np.sum(weights * (variance(x) - floor))

    def cost(u):
        offset = u[ends:] - centre
        total = data_cost(parameters(u))
        total += 0.5 * np.sum(weight * offset ** 2)
        if body:
            total += 0.5 * np.sum(coordinates(u) ** 2) / prior_scale ** 2
        return total if np.isfinite(total) else np.inf

    def derivatives(u):
        x = parameters(u)
        product = normal @ x
        slope = (product - moment)[:, columns]  # dRSS_j / 2
        gain = (independent / (samples * variance(x, product)) if weights is None
                else np.asarray(weights, dtype=float))  # 1 / sigma_j^2 per sample
        gradient = gain @ slope
        hessian = np.tensordot(gain, local, axes=1)
        gradient[ends:] += weight * (u[ends:] - centre)
        hessian[range(ends, len(u)), range(ends, len(u))] += weight
        if body:
            g, h = _body_prior(factors, coordinates(u))
            gradient[:split] += g.ravel() / prior_scale ** 2
            for i in range(bodies):
                at = slice(_BODY * i, _BODY * (i + 1))
                hessian[at, at] += h[i] / prior_scale ** 2
        return gradient, hessian

    def reach(u, d):
        return _reach(u[:split], d[:split]) if body else np.inf

    lower = np.concatenate([np.full(ends, -np.inf), np.full(len(tail), float(lower_tail))])
    u = bounded_newton.minimize(cost, derivatives, x_start[columns], lower, decrease,
                                max_iterations, reach)[0]
    z = np.array(start, dtype=float)
    if body:
        z[:split] = coordinates(u).ravel()
    z[tail] = u[ends:]
    return z
