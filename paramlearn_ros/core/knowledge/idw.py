"""The first theta of a new task from learned ones (Lunde & Balchen 1989, eqns 11-13).

:func:`estimate` — the inverse-distance weighted mean (``alpha_i = 1/d_i^2``), the
unweighted mean, or the nearest neighbour, optionally over the k nearest only. Pure numpy."""

import numpy as np


WEIGHTINGS = ('idw', 'mean', 'nearest')
EXACT_HIT = 1e-12


def distance(theta_a, theta_b):
    """Definition 3: distance between two tasks of one structure, |theta_A - theta_B|."""
    return float(np.linalg.norm(np.asarray(theta_a) - np.asarray(theta_b)))


def estimate(goal, goals, thetas, weighting='idw', neighbours=0):
    """Estimate theta for ``goal`` from learned (goals, thetas) (eqns 11-13).

    ``neighbours`` > 0 keeps only that many nearest tasks. Returns (theta, indices used,
    distances d_i = |y*_N - y*_i| of those). A learned goal at distance 0 is returned as is.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f'weighting must be one of {WEIGHTINGS}, got {weighting!r}')
    goals = np.atleast_2d(np.asarray(goals, dtype=float))
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    goal = np.asarray(goal, dtype=float)
    if len(goals) == 0 or len(goals) != len(thetas):
        raise ValueError('need at least one learned task, with one theta per goal')
    if goal.shape != goals.shape[1:]:
        raise ValueError(f'goal has shape {goal.shape}, learned goals {goals.shape[1:]}')
    d = np.linalg.norm(goals - goal, axis=1)  # eqn (13)
    if weighting == 'nearest':
        neighbours = 1
    if 0 < neighbours < len(d):
        index = np.argpartition(d, neighbours - 1)[:neighbours]
        index = index[np.argsort(d[index])]
    else:
        index = np.argsort(d)
    d = d[index]
    hits = d <= EXACT_HIT
    if np.any(hits):
        return thetas[index[hits]].mean(axis=0), index[hits], d[hits]
    alpha = 1.0 / d ** 2 if weighting == 'idw' else np.ones_like(d)  # eqn (11)
    return alpha @ thetas[index] / alpha.sum(), index, d  # eqn (12)
