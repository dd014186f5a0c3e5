"""The maximum a posteriori estimate of one torque regression: the inertial parameters of
the bodies, friction, armature and the torque lag's coefficient, given per-joint normal
equations, with each joint's residual variance profiled out.

The negative log posterior, in the parameters x = [pi (10 per body), b, c, r, L]
(:mod:`.regression`'s order), is

    F(x) = sum_j (n_j / 2) log(RSS_j(x) / N + floor_j)                    (data)
         + |theta(pi)|^2 / (2 s^2) + sum_i (x_i - x0_i)^2 / (2 s_i^2)    (prior)

with RSS_j the residual sum of squares of joint j's N torque rows (a quadratic in x from
its normal equations), n_j their count as independent samples (a filter correlates its
output), ``floor_j`` the least residual variance believed (SIGMA_FLOOR), theta the bodies'
log-Cholesky coordinates relative to the nominal (:mod:`.inertial`; the prior theta ~
N(0, s^2)), and a Gaussian prior on friction, armature and lag about the nominal.
Minimising the data term over a joint's noise variance sigma_j^2 gives sigma_j^2 =
RSS_j / N + floor_j and this term: the empirical Bayes fixed point of the weights
1 / sigma_j^2 (the Gaussian likelihood with sigma_j re-estimated from the fit until it
settles) found in one minimisation.

It is minimised by a damped Newton method with lower bounds in x itself (Marquardt-scaled
Levenberg-Marquardt steps, an active set on the bounds, Nielsen's damping update, a step
that would leave the physical bodies cut to 0.99 of the way to their boundary), where the
data term is a function of quadratics and the prior's log-Cholesky coordinates follow
from a Cholesky factorisation (:func:`.inertial._body_coordinates`): its Hessian is the
Gauss-Newton one of the data term (``sum_j n_j / (N sigma_j^2) N_j``, the weighted normal matrix)
plus the prior's exact one (its derivatives through the log-Cholesky map, B = dx / d theta:
``B^-T theta`` and ``B^-T (1 - sum_k g_k d^2 x_k / d theta^2) B^-1``); friction, armature and
lag are bounded below by 0, and a step is kept inside the physical bodies (positive definite
pseudo-inertias).

The minimisation is compiled (``paramlearn_ros/core/sim/_posterior.cpp``, built by
``make``; test/core/identification/reference_posterior.py writes it out in numpy): each
fit takes tens of Newton steps on matrices of 50-100 parameters, which numpy spent ~0.4 ms
of interpreter overhead each on.
"""

import numpy as np

from ..sim.compiled import posterior as _posterior
from .inertial import _BODY, _body_coordinates, _body_parameters

# The iterations end when a Newton step predicts a decrease of the negative log posterior
# below this: the remaining distance to the optimum is then sqrt(2 x 1e-2) = 0.14 of a
# posterior standard deviation along the step (the quadratic model's decrease is half the
# squared Mahalanobis length of its step), well within what the data determine.
DECREASE = 1e-2
MAX_ITERATIONS = 100  # Newton iterations: the fits of the scenarios' records take 2-50


def parameters_of(factors, z):
    """The parameters x = [pi, b, c, r, L] of the coordinates z = [theta per body, b, c, r,
    L] (theta relative to the bodies' nominal Cholesky ``factors``, (bodies, 4, 4))."""
    split = _BODY * len(factors)
    inertial, _ = _body_parameters(factors, np.reshape(z[:split], (len(factors), _BODY)))
    return np.concatenate([inertial.ravel(), z[split:]])


def free_layout(factors, free):
    """(split, body, tail, columns, ends) of the coordinates ``free`` (a mask over z)
    estimates: the bodies' coordinates end at ``split``, ``body`` whether they are estimated
    (all or none: ValueError otherwise), ``tail`` the indices of the free ones after them,
    ``columns`` those of every free one; the estimated u = x[columns] holds the bodies'
    (``ends`` of them) first, then the tail's."""
    split = _BODY * len(factors)
    free = np.asarray(free, dtype=bool)
    body = bool(np.all(free[:split]))
    if not body and np.any(free[:split]):
        raise ValueError('the bodies are estimated whole or held whole')
    tail = np.flatnonzero(free[split:]) + split
    columns = np.flatnonzero(free)
    return split, body, tail, columns, len(columns) - len(tail)


def maximum(normals, factors, start, prior_scale, tail_centre, tail_sigma, floor,
            free, lower_tail=0.0, weights=None):
    """The MAP coordinates z (module doc) from ``start`` (coordinates z, the held ones kept):

    - ``normals``: (normal (n, p, p), moment (n, p), energy (n,), samples N, independent
      n_j) of each joint j's rows over the p parameters;
    - ``factors``: the bodies' nominal Cholesky factors (bodies, 4, 4);
    - ``prior_scale`` s of the log-Cholesky coordinates, ``tail_centre`` and
      ``tail_sigma`` the prior of the coordinates after the bodies' (p - 10 per body);
    - ``floor`` (n,) [N^2 m^2] the residual variances' floor;
    - ``free`` (p,) the coordinates estimated (the bodies' all or none), the others held
      at ``start``'s; the free ones after the bodies' are bounded below by ``lower_tail``;
    - ``weights`` (n,) [1 / (N m)^2]: None for the profiled data term, else fixed weights
      of each joint's rows (the data term ``sum_j w_j RSS_j / 2``).
    """
    normal, moment, energy, samples, independent = normals
    split, body, tail, columns, ends = free_layout(factors, free)
    x_start = parameters_of(factors, start)
    lower = np.concatenate([np.full(ends, -np.inf), np.full(len(tail), float(lower_tail))])
    spec = {'joints': normal.shape[0], 'p': normal.shape[1],
            'bodies': len(factors) if body else 0,
            'ends': ends, 'columns': columns.astype(float),
            'normal': np.ascontiguousarray(normal, dtype=float),
            'moment': np.ascontiguousarray(moment, dtype=float),
            'energy': np.ascontiguousarray(energy, dtype=float),
            'floor': np.ascontiguousarray(np.broadcast_to(floor, energy.shape), dtype=float),
            'samples': float(samples), 'independent': float(independent),
            'weights': (None if weights is None
                        else np.ascontiguousarray(np.broadcast_to(weights, energy.shape),
                                                  dtype=float)),
            'x_start': x_start, 'centre': np.ascontiguousarray(tail_centre[tail - split], float),
            'weight': np.ascontiguousarray(1.0 / tail_sigma[tail - split] ** 2, dtype=float),
            'factors': np.ascontiguousarray(factors if body else np.zeros((0, 4, 4)), float),
            'prior_scale': float(prior_scale), 'lower': lower, 'decrease': DECREASE,
            'max_iterations': MAX_ITERATIONS, 'u': np.zeros(len(columns))}
    _posterior.maximum(spec)
    u = spec['u']
    z = np.array(start, dtype=float)
    if body:
        z[:split] = _body_coordinates(factors, u[:split].reshape(len(factors), _BODY)).ravel()
    z[tail] = u[ends:]
    return z
