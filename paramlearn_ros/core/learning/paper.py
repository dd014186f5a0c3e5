"""The paper's learning algorithms (Lunde & Balchen 1989, §4).

- :func:`find_feasible` — the positional algorithm: the paper's gradient method
  (eqns 24-25), the pseudoinverse operator (eqn 23) or a damped (Levenberg-Marquardt) one.
- :func:`optimize_projection` — the paper's gradient projection with restoration (eqns 26-27)."""

import numpy as np

from .results import TrialBudgetExceeded, _Session


# ----------------------------------------------------------------- feasibility
FEASIBLE_METHODS = ('gradient', 'pinv', 'damped')


def _feasible_step(method, H, dp, damping):
    if method == 'gradient':
        g = H.T @ dp  # eqn (24), the constant factor 2 absorbed in alpha
        Hg = H @ g
        alpha = float(g @ g) / max(float(Hg @ Hg), 1e-300)  # inverse 2nd derivative along g
        step = -alpha * g  # eqn (25)
        norm = np.linalg.norm(step)
        return step if norm < 1.0 else step / norm * (1.0 - 1e-9)  # |d theta| < 1
    if method == 'pinv':
        return -np.linalg.pinv(H) @ dp  # eqn (21) with L = -H^+ (eqn 23)
    return -H.T @ np.linalg.solve(H @ H.T + damping * np.eye(len(dp)), dp)


def find_feasible(problem, criterion, execute, theta, method='gradient', tolerance=1e-4,
                  max_trials=200, on_trial=None, damping=1e-3, session=None):
    """Repeat trials ``theta <- theta + L dp`` until J_f = |dp|^2 < ``tolerance`` (§4.1).

    The operator uses the model Jacobian at the *measured* final joints.
    """
    if method not in FEASIBLE_METHODS:
        raise ValueError(f'feasibility method must be one of {FEASIBLE_METHODS}')
    session = session or _Session(problem, criterion, execute, max_trials, on_trial)
    theta = problem.structure.check_theta(theta).copy()
    try:
        measured = session.trial(theta, 'learning')
        best_error = np.inf
        while True:
            dp = measured.endpoint - problem.goal
            if float(dp @ dp) < tolerance:
                return session.finish(True)
            if method == 'damped':
                error = float(np.linalg.norm(dp))
                damping = damping / 3 if error < best_error else damping * 10
                best_error = min(best_error, error)
            H = problem.sensitivity(measured.q_final)
            theta = theta + _feasible_step(method, H, dp, damping)
            measured = session.trial(theta, 'learning')
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))


# ------------------------------------------------------- gradient projection
def optimize_projection(problem, criterion, execute, theta, tolerance=1e-4,
                        max_steps=100, max_trials=400, max_deviation=0.05, on_trial=None,
                        restore_method='gradient', relative_decrease=1e-4, measured=None):
    """The paper's constrained optimization (§4.2) from a feasible ``theta``.

    Each step slides along the null space of H (eqn 26) by a line search on the model that
    reduces J_c while the predicted endpoint deviation stays below ``max_deviation`` [m];
    the step is executed and, if the measured J_f exceeds ``tolerance``, restored with the
    positional algorithm (eqns 24-25), every restoration step a trial. ``measured`` is the
    trial already executed at ``theta`` (e.g. the last of :func:`find_feasible`), if any.
    The default ``max_deviation`` reproduces the paper's 11 steps on its example.
    """
    session = _Session(problem, criterion, execute, max_trials, on_trial)
    theta = problem.structure.check_theta(theta).copy()
    try:
        if measured is None:
            measured = session.trial(theta, 'optimizing')
        session.result.theta, session.result.last = theta, measured
        for _ in range(max_steps):
            H = problem.sensitivity(measured.q_final)
            gradient = criterion.gradient(theta)
            direction = -(gradient - np.linalg.pinv(H) @ (H @ gradient))  # eqn (26)
            slope = float(gradient @ direction)
            if -slope < 1e-12 * max(1.0, float(gradient @ gradient)):
                break
            curvature = float(direction @ criterion.quadratic_weight(theta) @ direction)
            beta = -slope / max(curvature, 1e-300)
            cost = criterion.value(theta)
            session.result.model_iterations += 1
            while beta > 1e-12:
                trial_theta = theta + beta * direction
                deviation = np.linalg.norm(problem.endpoint(trial_theta) - problem.goal)
                if deviation <= max_deviation and criterion.value(trial_theta) < cost:
                    break
                beta *= 0.5
            else:
                break
            theta = trial_theta
            measured = session.trial(theta, 'optimizing')
            while float(np.sum((measured.endpoint - problem.goal) ** 2)) >= tolerance:
                dp = measured.endpoint - problem.goal
                theta = theta + _feasible_step(restore_method, problem.sensitivity(
                    measured.q_final), dp, 1e-3)
                measured = session.trial(theta, 'optimizing')
            if cost - criterion.value(theta) < relative_decrease * cost:
                break
        converged = float(np.sum((measured.endpoint - problem.goal) ** 2)) < tolerance
        return session.finish(converged, '' if converged else 'endpoint not restored')
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))
