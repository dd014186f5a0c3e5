"""Planning on the closed loop, and the trials of a simulated true robot.

The closed loop — the nominal controller on a plant (the identified one, with its actuator
lag), simulated — predicts ``q_T(theta)``; :func:`plan_closed_loop` solves the reduced
problem (:class:`~paramlearn_ros.core.learning.planning.ReducedProblem`) on its exact
linearisation (:func:`~paramlearn_ros.core.sim.closed_loop.closed_loop_sensitivity`),
repeatedly, until the plan is a fixed point (model iterations, no trials).
:class:`SimulatedTrials` executes trials on a simulated true robot, as the simulator node
does. Pure numpy, scipy and Pinocchio: no ROS here."""

import numpy as np

from .planning import LinearEndpoint, plan_optimal
from .results import TrialResult
from .timing import NO_TIMES
from ..sim.true_robot import TrueRobot
from ..sim.closed_loop import closed_loop_run, closed_loop_sensitivity, path_excursion


class SimulatedTrials:
    """A trial executor on a simulated true robot (a TrueRobot, or a RobotModel run
    exactly), like the simulator node: reports what was measured (the trajectory recorded
    every ``record_every`` steps) and keeps the ground truth of each trial in
    :attr:`true_endpoints` [m], :attr:`true_final_joints` [rad] and :attr:`violations`
    (the limit violations). Trial k draws the noise of ``trial_index`` k."""

    def __init__(self, problem, settings, true_robot, record_every=1):
        self.problem, self.settings = problem, settings
        self.true_robot = (true_robot if isinstance(true_robot, TrueRobot)
                           else TrueRobot(true_robot))
        self.record_every = record_every
        self.violations, self.true_endpoints, self.true_final_joints = [], [], []

    @property
    def count(self):
        return len(self.violations)

    def __call__(self, theta):
        run = self.settings.run(self.problem, self.true_robot, theta, self.record_every,
                                trial_index=self.count)
        self.violations.append(run.limit_violations)
        self.true_endpoints.append(run.true_endpoint)
        self.true_final_joints.append(run.true_q_final)
        return TrialResult(np.asarray(theta, float).copy(), run.endpoint, run.q_final,
                           run.qd_final, run.record)


# ------------------------------------------------------------------- planning
def plan_closed_loop(problem, criterion, settings, plant, theta, seeds, measured=None,
                     endpoint_tolerance=1e-6, cost_tolerance=1e-6, max_iterations=20,
                     accept_error=0.0, linearised=None, timings=NO_TIMES):
    """The optimum of ``criterion`` reaching the goal on the predicted closed loop.

    The prediction of q_T(theta) is the controller on ``plant`` simulated, shifted through
    ``measured`` (the final joints [rad] measured for the given ``theta``, if any). Each
    iteration linearises it at the current theta (:func:`closed_loop_sensitivity`) and
    solves the reduced problem on the linear map, seeded by ``seeds`` the first time and by
    the last solution after; its fixed point is a KKT point of the nonlinear problem. Stops
    when the prediction at the current theta meets the goal to ``endpoint_tolerance`` [m]
    and the last step changed the cost by less than ``cost_tolerance`` relative, or after
    ``max_iterations`` linearisations; an iterate that is not planned from (the last, one
    back-tracked from) is only simulated, not linearised (:func:`closed_loop_run`). A plan
    predicted farther from the goal than the iterate it was planned from (beyond
    ``endpoint_tolerance``) is back-tracked: halved
    towards that iterate, down to MIN_STEP_FRACTION of it (Newton's line search on the
    endpoint error: the linearisation of a steep friction law holds only near the iterate,
    and full steps cycle). Without a fixed point the iterate predicted closest to the goal
    is kept if that is within ``accept_error`` [m]. ``linearised`` is the
    closed_loop_sensitivity at ``theta`` when the caller has it; ``timings`` (a
    :class:`~.timing.PhaseTimes`) records its ``'sensitivity'`` and ``'polish'``. Returns
    (theta, model iterations, '')
    or, when there is no plan, or it is predicted to miss the goal or to leave the joint
    limits, (None, its, reason).
    """
    theta = problem.structure.check_theta(theta).copy()
    bias, previous_cost, iterations, closest = None, np.inf, 0, None
    base, fraction, planned = None, 1.0, None  # the iterate last planned from (error,
    # theta), the fraction of the step to ``planned`` taken from it
    for count in range(max_iterations + 1):
        if count == 0 and linearised is not None:
            run, gain = linearised
        elif count == 0:
            with timings.phase('sensitivity'):
                run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
        else:  # linearised below if planned from
            with timings.phase('prediction'):
                run, gain = closed_loop_run(problem, settings, plant, theta), None
        if bias is None:
            bias = np.zeros_like(run.q_final) if measured is None else measured - run.q_final
        predicted = run.q_final + bias
        cost = criterion.value(theta)
        error = np.linalg.norm(problem.robot.fk(predicted) - problem.goal)
        if closest is None or error < closest[0]:
            closest = (error, theta, run)
        if count == max_iterations:
            break
        if (base is not None and error >= max(base[0], endpoint_tolerance)
                and fraction > MIN_STEP_FRACTION):
            fraction *= 0.5  # the plan moved the prediction away: back-track towards base
            theta = base[1] + fraction * (planned - base[1])
            continue
        if error < endpoint_tolerance and abs(previous_cost - cost) <= cost_tolerance * cost:
            break
        if gain is None:
            with timings.phase('sensitivity'):
                _, gain = closed_loop_sensitivity(problem, settings, plant, theta, run)
        endpoint_map = LinearEndpoint(predicted - gain @ theta, gain)
        planned, planning = plan_optimal(problem, criterion, endpoint_map, seeds,
                                         timings=timings)
        iterations += planning + 1
        if planned is None:
            return None, iterations, 'the goal is not reachable on the identified model'
        base, fraction = (error, theta), 1.0
        theta, previous_cost, seeds = planned, cost, [endpoint_map(planned)]
    if error >= endpoint_tolerance:
        error, theta, run = closest
        if error >= max(accept_error, endpoint_tolerance):
            return None, iterations, (f'no plan found on the identified closed loop in '
                                      f'{max_iterations} iterations (predicted endpoint '
                                      f'error {error:.3g} m)')
    excursion = path_excursion(problem, run.record, bias)
    if excursion > 0:
        return None, iterations, (f'the predicted path leaves the joint limits by '
                                  f'{excursion:.3g} rad')
    return theta, iterations, ''


MIN_STEP_FRACTION = 1.0 / 16  # plan_closed_loop back-tracks a step at most four times


# Failures of model computations (a garbage identified plant, a diverging prediction, an
# infeasible plan): caught, reported and replaced by a safer predictor, never raised.
NUMERICAL_ERRORS = (ArithmeticError, ValueError, np.linalg.LinAlgError)
