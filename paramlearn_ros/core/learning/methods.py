"""The learning methods by name: the one place where each is composed from its algorithms,
for the learner node and every bench alike.

- ``'paper'`` — the paper's method (§4): feasibility by the positional algorithm
  (:func:`~.paper.find_feasible`, eqns 23-25) from ``theta_start`` (default the feedback
  controller's fit, :func:`~.cold_start.feedback_theta`), then gradient projection with
  restoration (:func:`~.paper.optimize_projection`, eqns 26-27) from the feasible theta; one
  result over both phases (feasibility trials ``'learning'``, projection trials
  ``'optimizing'``). When the projection stops unconverged, the cheapest trial within
  ``tolerance`` is kept (``keep_cheapest``).
- ``'plain'`` — plain endpoint learning from the model optimum (:func:`~.plain.learn_plain`).
- ``'ours'`` — ours on the identified closed loop (:func:`~.ours.learn_adaptive`).

Pure numpy: no ROS here.
"""

from .cold_start import feedback_theta
from .ours import learn_adaptive
from .paper import find_feasible, optimize_projection
from .plain import learn_plain
from .planning import predicted_path_violation

METHODS = ('ours', 'plain', 'paper')


class PathOutsideLimits(RuntimeError):
    """A trial refused before it was sent: its model path leaves the joint limits."""


def inside_limits(problem, execute, error=PathOutsideLimits):
    """``execute`` that refuses (raises ``error``) a theta whose model path leaves the joint
    limits of ``problem``'s robot."""
    def guarded(theta):
        violation = predicted_path_violation(problem, theta)
        if violation > 0:
            raise error(f'the next trial would leave the joint limits by {violation:.3g} rad '
                        f'on the model; not sent')
        return execute(theta)
    return guarded


def run_method(method, problem, criterion, execute, *, tolerance=1e-4, max_trials=None,
               on_trial=None, theta_start=None, knowledge=(), random_starts=None,
               endpoint_noise=0.0, settings=None, memory=None, start_learned=False,
               feasible_method='gradient', feasible_tolerance=None, projection_trials=None,
               max_deviation=None, keep_cheapest=True, guard=None, timings=None):
    """Learn ``problem``'s goal by ``method`` (one of METHODS); the LearningResult.

    ``execute`` runs one trial (``theta -> TrialResult``); ``on_trial`` is called with
    every trial's TrialEntry. ``tolerance`` [m] is the endpoint error the method stops
    within; ``max_trials`` the trials it may run (None: the algorithm's default).
    ``theta_start``, ``knowledge`` (learned thetas of nearby goals) and ``random_starts``
    seed the first plan of ``ours`` and ``plain`` (None: the algorithm's default);
    ``endpoint_noise`` [m, sigma per axis] is the endpoint sensor's.

    ``ours`` needs ``settings`` (the controller's ControllerSettings); ``memory`` (a
    RobotMemory) carries the robot across goals, ``start_learned`` says the goal itself is
    learned (its theta is ``theta_start``).

    ``paper``: ``feasible_method`` (FEASIBLE_METHODS) is the positional operator;
    ``feasible_tolerance`` [m^2] the criterion J_f < it of both phases (default
    ``tolerance ** 2``); the projection may run ``projection_trials`` trials (default what
    ``max_trials`` leaves after feasibility) with steps of at most ``max_deviation`` [m]
    predicted endpoint deviation (None: optimize_projection's default).

    ``guard`` (``(problem, execute) -> execute``, e.g. :func:`inside_limits`) wraps the
    trials of ``plain`` and ``paper``; ``ours`` checks its own plans' paths.

    ``timings`` (a :class:`~.timing.PhaseTimes`, or None: nothing recorded) receives the
    compute of ``ours`` and ``plain`` per phase (:data:`~.timing.PHASES`); ``paper``'s is
    not split.
    """
    if method == 'ours':
        if settings is None:
            raise ValueError("method 'ours' needs the controller's settings")
        return learn_adaptive(problem, criterion, execute, settings,
                              **_given(theta_start=theta_start, random_starts=random_starts,
                                       max_trials=max_trials),
                              knowledge=knowledge, tolerance=tolerance, on_trial=on_trial,
                              start_learned=start_learned, memory=memory,
                              endpoint_noise=endpoint_noise, timings=timings)
    if method not in METHODS:
        raise ValueError(f'method must be one of {METHODS}, not {method!r}')
    if guard is not None:
        execute = guard(problem, execute)
    if method == 'plain':
        return learn_plain(problem, criterion, execute,
                           **_given(theta_start=theta_start, random_starts=random_starts,
                                    max_trials=max_trials),
                           knowledge=knowledge, tolerance=tolerance, on_trial=on_trial,
                           endpoint_noise=endpoint_noise, timings=timings)
    return _paper(problem, criterion, execute, tolerance, max_trials, on_trial,
                  feedback_theta(problem) if theta_start is None else theta_start,
                  feasible_method, tolerance ** 2 if feasible_tolerance is None
                  else feasible_tolerance, projection_trials, max_deviation, keep_cheapest)


def _paper(problem, criterion, execute, tolerance, max_trials, on_trial, theta,
           feasible_method, feasible_tolerance, projection_trials, max_deviation,
           keep_cheapest):
    """Feasibility, then gradient projection (the module doc's ``'paper'``)."""
    feasible = find_feasible(problem, criterion, execute, theta, feasible_method,
                             feasible_tolerance, **_given(max_trials=max_trials),
                             on_trial=on_trial)
    if not feasible.converged:
        return feasible
    if projection_trials is None and max_trials is not None:
        projection_trials = max_trials - feasible.trials
    optimized = optimize_projection(problem, criterion, execute, feasible.theta,
                                    feasible_tolerance,
                                    **_given(max_trials=projection_trials,
                                             max_deviation=max_deviation),
                                    measured=feasible.last, on_trial=on_trial)
    optimized.history = feasible.history + optimized.history
    optimized.compute_s += feasible.compute_s
    optimized.model_iterations += feasible.model_iterations
    if not optimized.converged and keep_cheapest:  # what was learned, rather than a failure
        optimized.keep_cheapest_within(tolerance, f'gradient projection stopped '
                                                  f'({optimized.reason}); the cheapest trial '
                                                  f'within tolerance is kept')
    return optimized


def _given(**values):
    """The keyword arguments that are not None (the others keep the callee's default)."""
    return {key: value for key, value in values.items() if value is not None}
