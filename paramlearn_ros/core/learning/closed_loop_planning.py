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
                     endpoint_tolerance=1e-6, cost_tolerance=None, max_iterations=20,
                     accept_error=0.0, linearised=None, worth_below=None, timings=NO_TIMES):
    """The optimum of ``criterion`` reaching the goal on the predicted closed loop.

    The prediction of q_T(theta) is the controller on ``plant`` simulated, shifted through
    ``measured`` (the final joints [rad] measured for the given ``theta``, if any). Each
    iteration linearises it at the current theta (:func:`closed_loop_sensitivity`) and
    solves the reduced problem on the linear map, seeded by ``seeds`` the first time and by
    the last solution after; its fixed point is a KKT point of the nonlinear problem. J_c is
    settled when the changes of J_c by whole re-plan steps (not back-tracked) contract so
    that the changes still to come, summed as a geometric series of the last two's ratio,
    are within ``cost_tolerance`` (relative; default COST_SETTLED); from then on the steps
    only correct the miss: a Gauss-Newton step of least change of J_c (in the metric of
    ``criterion``'s local quadratic model) onto the goal on the iterate's linearisation,
    the second-order correction of SQP (Nocedal & Wright, Numerical Optimization, 2nd ed.,
    §18.3). A re-plan on a friction law's linearisation moves the plan along the goal's
    manifold and misses by that law's curvature step after step, where a correction of
    the miss alone converges quadratically. Stops when J_c is settled and the prediction at
    the current theta meets the goal to ``endpoint_tolerance`` [m], or after
    ``max_iterations`` linearisations; an iterate that is not planned from (the last, one
    back-tracked from) is only simulated, not linearised (:func:`closed_loop_run`). A plan
    predicted farther from the goal than the iterate it was planned from (beyond
    ``endpoint_tolerance``) is back-tracked: halved towards that iterate, down to
    MIN_STEP_FRACTION of it (Newton's line search on the endpoint error: the linearisation
    of a steep friction law holds only near the iterate, and full steps cycle). Without a
    fixed point the iterate predicted closest to the goal is kept if that is within
    ``accept_error`` [m]. ``linearised`` is the closed_loop_sensitivity at ``theta`` when
    the caller has it. ``worth_below``: the J_c a plan must cost less than to be of use to
    the caller (None: any plan is); a plan that crawls (CRAWL_REPLANS re-plans in a row cut
    to MIN_STEP_FRACTION of their step: the linearisation holds only that near) towards
    re-plans whose J_c, extrapolated by their last change over the re-plans the iterations
    left allow, stays at or above it is abandoned, as the caller would not take it.
    ``timings`` (a :class:`~.timing.PhaseTimes`) records its
    ``'sensitivity'`` and ``'polish'``. Returns (theta, model iterations, '') or, when
    there is no plan, or it is predicted to miss the goal or to leave the joint limits,
    (None, its, reason).
    """
    theta = problem.structure.check_theta(theta).copy()
    cost_tolerance = COST_SETTLED if cost_tolerance is None else float(cost_tolerance)
    bias, iterations, closest = None, 0, None
    previous_cost, change = np.inf, np.inf  # J_c where the last re-plan started; its change
    settled = False  # J_c settled: the steps correct the endpoint only
    base, fraction, planned = None, 1.0, None  # the iterate last planned from (error,
    # theta), the fraction of the step to ``planned`` taken from it
    target, crawl = None, []  # J_c of the last re-plan; of the re-plans cut in a row since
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
        if not settled and fraction == 1.0 and np.isfinite(previous_cost):
            # a whole re-plan's step: J_c changed by ``latest``, after ``change`` the step
            # before; contracting by their ratio, the changes to come sum to ``left``
            latest = abs(previous_cost - cost) / cost
            ratio = latest / change if np.isfinite(change) else np.inf
            left = latest * ratio / (1.0 - ratio) if ratio < 1.0 else np.inf
            settled, change = left <= cost_tolerance, latest
        if error < endpoint_tolerance and settled:
            break
        crawl = crawl + [target] if base is not None and fraction == MIN_STEP_FRACTION else []
        if worth_below is not None and not settled and len(crawl) >= CRAWL_REPLANS:
            replans = -(-(max_iterations - count) // CRAWL_COST)  # still possible
            heading = crawl[-1] - replans * max(crawl[-2] - crawl[-1], 0.0)
            if heading >= worth_below:
                return None, iterations, (
                    f'the plan on the identified closed loop crawls (its re-plans cut to '
                    f'{MIN_STEP_FRACTION:g} of their step) towards a J_c of {crawl[-1]:.6g}, '
                    f'not below {worth_below:.6g}')
        if gain is None:
            with timings.phase('sensitivity'):
                _, gain = closed_loop_sensitivity(problem, settings, plant, theta, run)
        if settled:  # the miss corrected with the least change of J_c
            planned = least_change_step(theta, problem.robot.jacobian(predicted) @ gain,
                                        np.linalg.inv(criterion.quadratic_weight(theta)),
                                        problem.robot.fk(predicted) - problem.goal)
            iterations += 1
        else:
            endpoint_map = LinearEndpoint(predicted - gain @ theta, gain)
            planned, planning = plan_optimal(problem, criterion, endpoint_map, seeds,
                                             timings=timings)
            iterations += planning + 1
            if planned is None:
                return None, iterations, 'the goal is not reachable on the identified model'
            seeds = [endpoint_map(planned)]
            previous_cost, target = cost, criterion.value(planned)
        base, fraction = (error, theta), 1.0
        theta = planned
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


def least_change_step(theta, H, metric, miss):
    """``theta`` moved by the step of least norm in ``metric`` (W^-1: min dtheta' W dtheta)
    that the linear map ``H`` [m per unit of theta] says removes ``miss`` [m]:
    ``theta - W^-1 H^T (H W^-1 H^T)^-1 miss`` (least squares where H is rank deficient)."""
    return theta - metric @ H.T @ np.linalg.lstsq(H @ metric @ H.T, miss, rcond=1e-12)[0]


MIN_STEP_FRACTION = 1.0 / 16  # plan_closed_loop back-tracks a step at most four times
# a re-plan cut to MIN_STEP_FRACTION takes this many iterations: the step and its four cuts
CRAWL_COST = 5
# plan_closed_loop judges a crawl (towards a caller's ``worth_below``) after this many
# re-plans in a row cut to MIN_STEP_FRACTION: two give the change of their J_c, whose drift
# it extrapolates; one cut re-plan alone is often followed by a whole step (planar4 and the
# Panda on MuJoCo, bench compute and bench goals)
CRAWL_REPLANS = 2
# plan_closed_loop's J_c is settled when the re-plans' changes of it still to come sum to
# less than this, relative: a tenth of the 0.1 % that the learned tasks' J_c is held to
# against the global optimum (bench goals' hidden goals); re-plans on a friction law's
# linearisation wander along the goal's manifold by 1e-4 to 3e-3 of J_c from one step to
# the next (planar4 and Panda on MuJoCo) after a first one that changes it by 5 to 20 %
COST_SETTLED = 1e-4


# Failures of model computations (a garbage identified plant, a diverging prediction, an
# infeasible plan): caught, reported and replaced by a safer predictor, never raised.
NUMERICAL_ERRORS = (ArithmeticError, ValueError, np.linalg.LinAlgError)
