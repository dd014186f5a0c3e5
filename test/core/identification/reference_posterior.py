"""The MAP of one torque regression written out in numpy: the objective, its gradient and
Hessian of posterior.maximum's module doc (with the log-Cholesky prior's derivatives and
the physical bodies' reach, :func:`_body_prior` and :func:`_reach`) minimised by the bounded
Newton method of reference_bounded_newton; the reference the compiled posterior.maximum
(_posterior.cpp) is compared with (test_posterior.py)."""

import numpy as np

from paramlearn_ros.core.identification.inertial import (_BODY, _COLUMNS, _ROWS,
                                                         _body_coordinates, _body_parameters,
                                                         inertial_from_pseudo, pseudo_inertia)
from paramlearn_ros.core.identification.normals import residual_sums
from paramlearn_ros.core.identification.posterior import (DECREASE, MAX_ITERATIONS,
                                                          free_layout, parameters_of)

import reference_bounded_newton as bounded_newton


_SAME_COLUMN = _COLUMNS[:, None] == _COLUMNS[None, :]  # coordinates setting one column of E


def _body_prior(factor, theta):
    """(gradient (..., 10), Hessian (..., 10, 10)) of ``1/2 |theta|^2`` with respect to
    the bodies' inertial parameters x (theta their log-Cholesky coordinates, relative to
    the nominal factors): ``B^-T theta`` and ``B^-T (1 - sum_k g_k d^2 x_k / d theta^2)
    B^-1``, with B = dx / d theta. With ``dC_a = L0[:, i_a] s_a e_(j_a)^T`` (``s_a`` the
    exponential for a diagonal entry of E, else 1) the second derivative of ``C C^T`` is
    ``s_a s_b [j_a = j_b] (L0[:, i_a] L0[:, i_b]^T + its transpose)``, and for a = b on the
    diagonal also dJ_a (the exponential's own derivative); the map from a pseudo-inertia to
    x is linear (``x_k = sum P_k * J``, :data:`_PSEUDO_TO_INERTIAL`), so the sum over k
    is ``s_a s_b [j_a = j_b] L0[:, i_a]^T (G + G^T) L0[:, i_b]`` with ``G = sum_k g_k
    P_k``, plus ``(g^T B)_a`` on the diagonal of the exponentials."""
    theta = np.asarray(theta, dtype=float)
    _, B = _body_parameters(factor, theta)
    inverse = np.linalg.inv(B)  # d theta / d x
    gradient = np.einsum('...ak,...a->...k', inverse, theta)
    exponent = np.exp(theta[..., :4])
    step = np.concatenate([exponent, np.ones(theta.shape[:-1] + (6,))], axis=-1)
    columns = np.swapaxes(factor[..., _ROWS], -1, -2)  # (..., a, 4): L0[:, i_a]
    G = np.einsum('...k,krs->...rs', gradient, _PSEUDO_TO_INERTIAL)
    contracted = (step[..., :, None] * step[..., None, :] * _SAME_COLUMN
                  * (columns @ (G + np.swapaxes(G, -1, -2)) @ np.swapaxes(columns, -1, -2)))
    contracted[..., range(4), range(4)] += np.einsum('...k,...ka->...a', gradient, B[..., :, :4])
    second = np.eye(_BODY) - contracted
    hessian = np.swapaxes(inverse, -1, -2) @ second @ inverse
    return gradient, 0.5 * (hessian + np.swapaxes(hessian, -1, -2))


# P_k[r, s]: the inertial parameter k of a pseudo-inertia J is sum_rs P_k[r, s] J[r, s]
_PSEUDO_TO_INERTIAL = np.moveaxis(inertial_from_pseudo(np.eye(16).reshape(16, 4, 4)), -1,
                                  0).reshape(_BODY, 4, 4)


def _reach(parameters, step):
    """The largest t >= 0 for which every body of ``parameters + t step`` (10 per body) has a
    positive definite pseudo-inertia (inf when all stay so), the bodies' being so at t = 0:
    1 / the largest eigenvalue of -L^-1 J(step) L^-T, J(parameters) = L L^T."""
    L = np.linalg.cholesky(pseudo_inertia(np.reshape(parameters, (-1, _BODY))))
    moved = np.linalg.solve(L, np.swapaxes(np.linalg.solve(
        L, pseudo_inertia(np.reshape(step, (-1, _BODY)))), -1, -2))
    largest = np.max(np.linalg.eigvalsh(-0.5 * (moved + np.swapaxes(moved, -1, -2))))
    return 1.0 / largest if largest > 0 else np.inf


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
