"""A damped Newton method for a smooth minimisation with lower bounds: ``min f(u)``
subject to ``u >= lower`` (entries -inf where free), f possibly defined on a domain only.

Each iteration holds at their bound the coordinates that sit there with the gradient
pushing outwards, and takes the Newton step of the others, damped Levenberg-Marquardt
fashion, ``(H + mu diag|H|) d = -g`` (Marquardt's scaling); coordinates that the step
would take across their bound are put on it and the others' step solved again (an active
set). mu follows the gain ratio of the actual to the predicted decrease (Nielsen's update:
Madsen, Nielsen & Tingleff, *Methods for non-linear least squares problems*, 2004, sec.
3.2) and grows where the damped Hessian is not positive definite. A step that would leave
f's domain (f = inf there; ``reach(u, d)``: the largest multiple of d that stays inside)
is cut to TO_BOUNDARY of that multiple (the fraction-to-the-boundary rule of
interior-point methods: Nocedal & Wright, *Numerical optimization*, 2006, sec. 19.2). The
iterations end when a step taken predicts a decrease below ``decrease`` (in f's units),
at a stationary point, or after ``max_iterations``.

Numpy and scipy's Cholesky: the minimisation of the compiled posterior.maximum
(paramlearn_ros/core/sim/_posterior.cpp) written out, its reference in the tests.
"""

import numpy as np
from scipy.linalg import cho_factor, cho_solve


INITIAL_DAMPING = 1e-3  # mu of the first step: Madsen, Nielsen & Tingleff's tau for a
# start believed close to the minimum (the previous estimate, or the nominal)
ACCEPT = 1e-4  # a step is taken when its actual decrease is this fraction of the predicted
AT_BOUND = 1e-12  # a coordinate within this of its bound (relative to 1 + |bound|) is there
TO_BOUNDARY = 0.99  # the fraction of the way to the domain's boundary a step may go: the
# usual interior-point fraction (IPOPT's tau_min, Wachter & Biegler 2006)
MAX_DAMPING = 1e16  # mu beyond which no step is found (the start is a minimum to rounding)


def minimize(cost, derivatives, start, lower, decrease=0.0, max_iterations=100, reach=None):
    """(u, f(u), iterations) from ``start`` (projected onto the bounds): ``cost(u)`` the
    objective (inf where u is outside its domain), ``derivatives(u)`` its (gradient (n,),
    Hessian (n, n)), ``lower`` (n,) the bounds (-inf: none), ``reach(u, d)`` the largest
    t with u + t d inside the domain (None: the whole space, or unknown)."""
    lower = np.asarray(lower, dtype=float)
    u = np.maximum(np.asarray(start, dtype=float), lower)
    if u.shape != lower.shape or u.ndim != 1:
        raise ValueError('start and lower must be vectors of one length')
    f = cost(u)
    if not np.isfinite(f):
        raise ValueError('the start is outside the objective\'s domain')
    bound = lower + AT_BOUND * (1.0 + np.abs(np.where(np.isfinite(lower), lower, 0.0)))
    mu, growth, iteration = INITIAL_DAMPING, 2.0, 0
    for iteration in range(1, max_iterations + 1):
        g, H = derivatives(u)
        held = (u <= bound) & (g > 0)
        if not np.any(g[~held]):  # a stationary point on its bounds
            break
        D = np.sqrt(np.maximum(np.abs(np.diag(H)), 1e-300))
        while True:
            step = _step(H, D, g, u, lower, held, mu)
            f_new = cost(u + step) if step is not None else np.inf
            if step is not None and not np.isfinite(f_new) and reach is not None:
                step *= min(1.0, TO_BOUNDARY * reach(u, step))
                f_new = cost(u + step)
            predicted = -(g @ step + 0.5 * step @ H @ step) if step is not None else 0.0
            f_new = f_new if predicted > 0 else np.inf
            if np.isfinite(f_new) and f - f_new > ACCEPT * predicted:
                break
            mu, growth = mu * growth, 2.0 * growth
            if mu > MAX_DAMPING:
                return u, f, iteration
        ratio = (f - f_new) / predicted
        u, f = np.maximum(u + step, lower), f_new
        mu, growth = mu * max(1.0 / 3.0, 1.0 - (2.0 * ratio - 1.0) ** 3), 2.0
        if predicted < decrease:
            break
    return u, f, iteration


def _step(H, D, g, u, lower, held, mu):
    """The damped Newton step from u with the coordinates ``held`` (a mask) kept: those that
    would cross their bound are put on it and the others' step solved again, until none
    crosses (an active set on the bounds); None where the damped Hessian is not positive
    definite."""
    n = len(u)
    step, fixed = np.zeros(n), held.copy()
    for _ in range(n):
        free = ~fixed
        scaled = H[np.ix_(free, free)] / np.outer(D[free], D[free]) + mu * np.eye(np.sum(free))
        try:
            factor = cho_factor(scaled, check_finite=False)
        except np.linalg.LinAlgError:
            return None
        right = (g[free] + H[np.ix_(free, fixed)] @ step[fixed]) / D[free]
        step[free] = -cho_solve(factor, right, check_finite=False) / D[free]
        crossing = free & (u + step < lower)
        if not np.any(crossing):
            return step
        step[crossing] = lower[crossing] - u[crossing]
        fixed |= crossing
    return step
