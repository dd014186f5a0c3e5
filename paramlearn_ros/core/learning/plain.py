"""Plain endpoint learning: the model optimum, then ``theta <- theta - H^+ (p - p*)``
(eqn 23) until the measured endpoint meets the goal: the baseline everyone can run."""

from .results import TrialBudgetExceeded, _Session, estimated_error
from .paper import _feasible_step
from .planning import PATH_SAMPLES, LinearEndpoint, _plan, plan_seeds
from .timing import NO_TIMES


def plain_step(problem, theta, measured, timings=NO_TIMES):
    """One step of plain endpoint learning: theta - H^+ (p_measured - p*), with the model's
    H at the measured final joints (eqns 21, 23); ``timings`` records its
    ``'local_plan'``."""
    with timings.phase('local_plan'):
        deviation = measured.endpoint - problem.goal
        return theta + _feasible_step('pinv', problem.sensitivity(measured.q_final),
                                      deviation, 0.0)


def learn_plain(problem, criterion, execute, theta_start=None, knowledge=(), random_starts=32,
                tolerance=1e-4, max_trials=20, on_trial=None, seed=0, endpoint_noise=0.0,
                session=None, timings=None):
    """Plain endpoint learning from the model optimum: the baseline everyone can run.

    Trial 1 is the optimum on the model (:func:`plan_optimal`, eqn 18; ``theta_start`` and
    ``knowledge`` seed it), then ``theta <- theta - H^+ (p_measured - p*)`` (eqn 23) until
    the true error estimated against the sensor's ``endpoint_noise`` [m, sigma per axis]
    (:func:`estimated_error` of the last measurement) is below ``tolerance`` [m].
    ``timings`` (a :class:`~.timing.PhaseTimes`) records the phases (a given ``session``'s
    own are used).
    """
    session = session or _Session(problem, criterion, execute, max_trials, on_trial,
                                  timings=timings)
    seeds = plan_seeds(problem, theta_start, knowledge, random_starts, seed)
    with session.timings.phase('global_plan'):
        theta, iterations, reason = _plan(problem, criterion, LinearEndpoint.nominal(problem),
                                          seeds, PATH_SAMPLES, timings=session.timings)
    session.result.model_iterations += iterations
    if theta is None:
        return session.finish(False, reason)
    try:
        measured = session.trial(theta, 'learning')
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))
    return continue_plain(session, theta, measured, tolerance, endpoint_noise)


def continue_plain(session, theta, measured, tolerance, endpoint_noise=0.0, reason=''):
    """Plain endpoint learning (:func:`plain_step`) from the executed ``theta`` and its
    ``measured`` trial until the estimated true error is below ``tolerance`` [m]; the
    session's result, with ``reason`` when converged."""
    problem = session.problem
    try:
        while estimated_error(measured.endpoint - problem.goal, endpoint_noise) >= tolerance:
            theta = plain_step(problem, theta, measured, session.timings)
            measured = session.trial(theta, 'learning')
        return session.finish(True, reason)
    except TrialBudgetExceeded as error:
        return session.finish(False, '; '.join(filter(None, [reason, str(error)])))
