"""Ours: learning a robot that differs from its model: identify, predict, plan.

The controller applies computed torque with its own (nominal) model; the robot it drives
differs (heavier links, a payload, friction). Every trial records the measured motion and
the applied torques, and the joint-torque regressor makes the torques linear in the
inertial parameters, ``tau = Y(q, qd, qdd) pi + diag(qd) b`` (``b`` viscous friction). So
:func:`learn_adaptive`:

1. trial 1 is the model optimum
   (:func:`~paramlearn_ros.core.learning.planning.plan_optimal` on eqn 18);
2. the plant is identified from all trials by least squares regularised towards the nominal
   parameters (:class:`~paramlearn_ros.core.identification.regression.Identification`);
3. the closed loop — the nominal controller on the identified plant (with its identified
   actuator lag), simulated — predicts
   ``q_T(theta)``; anchored at the *measured* final joints of the last trial it is
   linearised exactly (a tangent-linear pass along the simulation) and the reduced problem
   (:class:`~paramlearn_ros.core.learning.planning.ReducedProblem`) solved on it,
   repeatedly, until the plan is a fixed point (model iterations, no trials;
   :mod:`~paramlearn_ros.core.sim.closed_loop`);
4. the plan is executed unless its predicted path leaves the joint limits, and 2-4 repeat
   until the measured endpoint meets the goal.

A :class:`~paramlearn_ros.core.learning.memory.RobotMemory` may be kept across the tasks of
one robot: later tasks are then planned on the identified plant from their first trial.

Where the trials report joint states but no torques (a joint_trajectory_controller: a
:class:`~paramlearn_ros.core.learning.tracking.TrackingRecord`), nothing is identified;
the memory fits the closed loop's map from the reference to the measured final joints
instead (:mod:`~paramlearn_ros.core.learning.tracking`), validated on held-out goals, and
the plans of steps 1 and 3 run on its linear trial map in place of eqn (18)'s
(:func:`_plan_on_map`), the aim learning unchanged. Pure numpy, scipy and Pinocchio: no
ROS here.
"""

import numpy as np

from .planning import PATH_SAMPLES, LinearEndpoint, _plan, plan_seeds
from .results import TrialBudgetExceeded, _Session, estimated_error, rms_error
from .plain import continue_plain, plain_step
from .closed_loop_planning import NUMERICAL_ERRORS, least_change_step, plan_closed_loop
from ..sim.closed_loop import closed_loop_run, closed_loop_sensitivity
from .memory import RobotMemory
from .plausibility import implausible
from .timing import NO_TIMES


class _AimLearning:
    """The aim -> measured endpoint map F(a) of one goal, learned from its trials.

    ``a`` is where the predictor expects the tip; the residual ``p_measured - a`` is what it
    does not know. Near a trial, F(a) ~ F(a_k) + B (a - a_k) with B updated by the secant
    (Broyden) rule from the initial I ("remove the residual"), skipping steps below the
    noise level ``noise_step`` [m]; the next aim solves F(a) = p*. With sensor noise, the
    residuals of trials aimed within ``noise_step`` of each other are averaged.
    """

    def __init__(self, goal, noise, noise_step):
        self.goal, self.noise, self.noise_step = goal, noise, noise_step
        self.B = np.eye(len(goal))
        # the measured endpoint's change per unit aim change along this goal's longest
        # secant step (None before one): the gain a new goal's B starts from, isotropic
        self.ratio, self._longest = None, 0.0
        self.trials = []  # (theta, measured endpoint [m])
        self.previous = None  # (theta, estimated endpoint [m]) of the last secant point
        # a predictor step whose measured endpoint change the nominal model predicted
        # better (beyond the noise) hands this goal to plain's step (:meth:`judge`)
        self.handed_to_plain = ''
        self.step = None  # (kind, theta, final joints [rad]) of the last trial's plan
        self.carried = None  # the gain B started from when an earlier goal measured it
        # the error after the last model step over the error before it (None before one)
        self.reduction = None
        self.count = 1  # the trials the last estimate averaged

    def stepped(self, error, previous_error):
        """Note the error [m] the last trial left after ``previous_error`` [m]: the
        reduction a model step (planned on the identified plant) achieved."""
        if self.step is not None and self.step[0] == 'model' and previous_error > 0:
            self.reduction = error / previous_error

    def expected_miss(self, error, residual):
        """The miss [m] the next model step is expected to leave of ``error`` [m]: the
        last model step's measured reduction times it; before one was measured, the
        plant's ``residual`` [m] on the trial it was fitted to (no new trial is predicted
        better than that)."""
        return residual if self.reduction is None else self.reduction * error

    def add(self, theta, endpoint):
        self.trials.append((np.asarray(theta, float).copy(), np.asarray(endpoint, float)))

    def estimate(self, memory, problem):
        """(aim a_k [m], estimated endpoint [m], trials averaged) of the last trial. With
        sensor noise, the trials aimed within ``noise_step`` of a_k are averaged, each moved
        to a_k by the secant model: p_j + B (a_k - a_j) (the residual p - a is not constant
        where B is not I)."""
        theta, endpoint = self.trials[-1]
        aim = memory.predict(problem, theta)
        moved = [endpoint]
        if self.noise > 0:  # average the trials aimed here, within the noise
            for th, measured in reversed(self.trials[:-1]):
                earlier = memory.predict(problem, th)
                if np.linalg.norm(earlier - aim) >= self.noise_step:
                    break
                moved.append(measured + self.B @ (aim - earlier))
        self.count = len(moved)
        return aim, np.mean(moved, axis=0), len(moved)

    def secant(self, memory, problem, aim, estimate):
        """Broyden's update of B from the previous secant point to this one."""
        if self.previous is not None:
            step = aim - memory.predict(problem, self.previous[0])
            if float(step @ step) > max(self.noise_step, 1e-12) ** 2:
                change = estimate - self.previous[1]
                B = self.B + np.outer(change - self.B @ step, step) / float(step @ step)
                self.B = B if np.linalg.cond(B) < 1e3 else np.eye(len(step))
                self._measure(step, change)
        self.previous = (self.trials[-1][0], estimate)

    def planned(self, kind, theta, q_final):
        """Note the next trial's plan: ``kind`` 'model' (planned on the identified plant),
        'plain' or 'map' (on a learned closed loop), from the last trial's ``theta`` and
        its measured final joints ``q_final`` [rad]."""
        self.step = (kind, np.asarray(theta, float).copy(), q_final)

    def judge(self, problem, estimate, previous_estimate):
        """Judge the last plan by what its trial measured: a model step (planned on the
        identified plant) whose measured endpoint change (``estimate - previous_estimate``
        [m]) the nominal model's linear prediction H dtheta (eqn 20, plain's sensitivity at
        the measured final joints) matches better, by more than the noise step, hands the
        rest of the goal to plain's step: there the identified model is worse than no
        model."""
        if self.step is None or self.step[0] != 'model' or previous_estimate is None:
            return
        _, start, q_final = self.step
        theta = self.trials[-1][0]
        # the model's plan predicted the goal (its aim is where the secant model says the
        # robot reaches it), so its miss is the error; the nominal's is its linear
        # prediction of the same measured change
        model_miss = float(np.linalg.norm(estimate - self.goal))
        nominal_miss = float(np.linalg.norm(estimate - previous_estimate - problem.sensitivity(
            q_final) @ (theta - start)))
        if model_miss > nominal_miss + self.noise_step:
            self.handed_to_plain = (
                f'the plant\'s step missed by {model_miss:.3g} m where the nominal model '
                f'predicted its measured change to {nominal_miss:.3g} m')

    def measure_ratio(self, memory, problem, aim, estimate):
        """:meth:`_measure` from the last secant point to this one (the trial that
        converged: no secant step follows it), when the aim moved beyond the noise."""
        if self.previous is not None:
            step = aim - memory.predict(problem, self.previous[0])
            if float(step @ step) > max(self.noise_step, 1e-12) ** 2:
                self._measure(step, estimate - self.previous[1])

    def _measure(self, step, change):
        """:attr:`ratio` from the goal's longest aim step [m] so far (the sensor's noise is
        the smallest fraction of it) and the measured endpoint's ``change`` [m]."""
        length = float(np.linalg.norm(step))
        if length > self._longest:
            self._longest = length
            self.ratio = float(step @ change) / length ** 2

    def next_aim(self, aim, estimate):
        """The aim [m] that the secant model says reaches the goal."""
        return aim - np.linalg.solve(self.B, estimate - self.goal)


def _estimate(aims, memory, problem, timings=NO_TIMES):
    """:meth:`_AimLearning.estimate`, on the nominal model when the identified one fails
    (``timings`` records its ``'prediction'``)."""
    with timings.phase('prediction'):
        try:
            return aims.estimate(memory, problem)
        except NUMERICAL_ERRORS as error:
            memory.reject_plant(f'its prediction failed ({error})')
            aims.B = np.eye(len(aims.goal))
            return aims.estimate(memory, problem)


def _sensitivity(problem, memory, theta, timings, run=None):
    """:func:`closed_loop_sensitivity` of the memory's plant at ``theta`` (``run``: its
    closed loop there, if simulated), timed."""
    with timings.phase('sensitivity'):
        return closed_loop_sensitivity(problem, memory.settings, memory.plant, theta, run)


def _plain_trial(problem, aims, theta, measured, timings):
    """The next trial by plain's step from the last (``theta`` and what it ``measured``),
    noted in ``aims``: :func:`_next_plan`'s (theta, phase, reason)."""
    aims.planned('plain', theta, measured.q_final)
    return plain_step(problem, theta, measured, timings), 'learning', ''


def _next_plan(problem, criterion, memory, aims, aim, estimate, measured, seeds, tolerance,
               session):
    """The next trial, (theta or None, phase, reason when None). A goal whose plant a
    trial judged worse than the nominal model (:meth:`_AimLearning.judge`), or whose plant
    explains less than STALL_RATIO of what the nominal model does not at the last trial:
    plain's step. With a validated
    identified plant that predicts the last trial to better than its error: the local plan
    to the secant model's aim (:func:`_local_plan`, of least change of theta unless the
    least change of J_c is cheaper by LOCAL_COST_MARGIN) unless the plant's J_c optimum on the
    closed loop at that aim is cheaper by more than LOCAL_COST_MARGIN (a new path changes
    the residual the aim removes; Panda on MuJoCo: 4 trials against plain's 2 before)
    and its posture risk (:func:`_posture_risk`) is within the tolerance or the miss a
    model step is expected to leave (:meth:`_AimLearning.expected_miss`);
    that optimum seeded only locally (the last
    plan's and the measured final joints: the plant is validated on the recorded paths,
    not in another basin, where a cheaper plan on it once missed by 2.3 m on MuJoCo); a
    plan predicted to reduce the error to STALL_RATIO of it will do (the progress the stall
    rule asks), else (neither plan converges there) the local step below.
    With a plant whose residual is the error or more: the minimum-norm step on its
    closed-loop sensitivity (times the aim secant), as a new path would change the
    residual by more than it corrects. On the nominal model (no validated plant nor learned
    closed loop, or a plant whose sensitivity failed, then dropped): plain endpoint
    learning's step (:func:`~.plain.plain_step`) from the last trial. On a learned closed
    loop (:attr:`RobotMemory.closed_loop`): its J_c optimum at the aim, seeded locally near
    the goal (error < ADOPT_ABOVE x tolerance), by every seed too when far or when the
    local seeds give no plan."""
    error = float(np.linalg.norm(estimate - aims.goal))
    theta = aims.trials[-1][0]
    reason, linearised, timings = '', None, session.timings
    aims.planned('model', theta, measured.q_final)
    if aims.handed_to_plain and memory.closed_loop is None:  # judged worse than no model
        return _plain_trial(problem, aims, theta, measured, timings)
    if memory.plant is not None and np.linalg.norm(estimate - aim) > STALL_RATIO * float(
            np.linalg.norm(estimate - problem.endpoint(theta))):
        # the plant explains less than half of what the nominal model does not at this
        # trial: a step planned on it is not expected to make the progress the stall rule
        # asks, and plain's step is plain's sequence
        return _plain_trial(problem, aims, theta, measured, timings)
    if memory.plant is not None and np.linalg.norm(estimate - aim) < error:
        starts = [problem.final_joints(theta), measured.q_final]
        target = aims.next_aim(aim, estimate)
        # what the plant does not explain at this trial, the sensor's noise floor removed
        residual = estimated_error(estimate - aim, aims.noise, aims.count)
        local, planned, failures = None, None, []
        cheapest = np.inf  # the J_c of the cheapest local plan
        try:  # every plan starts from the closed loop linearised at theta
            linearised = _sensitivity(problem, memory, theta, timings)
            for least_cost in (False, True):
                plan, iterations = _local_plan(problem, criterion, memory, theta, target,
                                               tolerance, linearised, timings=timings,
                                               least_cost=least_cost)
                session.result.model_iterations += iterations
                if plan is None:
                    continue
                cost = criterion.value(plan)
                if local is None or criterion.value(local) > (1.0 + LOCAL_COST_MARGIN) * cost:
                    local = plan  # the least change of theta costs J_c beyond the margin
                cheapest = min(cheapest, cost)
        except NUMERICAL_ERRORS as failure:
            failures.append(f'the local plan failed ({failure})')
        try:
            # a J_c re-plan is taken over the local plan only if cheaper by the margin
            worth = None if local is None else cheapest / (1.0 + LOCAL_COST_MARGIN)
            planned, iterations, reason = _plan_for_aim(problem, criterion, memory, target,
                                                        theta, starts, tolerance,
                                                        STALL_RATIO * error, linearised,
                                                        timings, worth)
            session.result.model_iterations += iterations
        except NUMERICAL_ERRORS as failure:
            failures.append(f'the plan failed ({failure})')
        reason = '; '.join(filter(None, failures + [reason]))
        if local is not None and (planned is None or cheapest <= (
                1.0 + LOCAL_COST_MARGIN) * criterion.value(planned) or _posture_risk(
                    problem, theta, planned, residual) > max(tolerance, aims.expected_miss(
                        error, residual))):
            return local, 'learning', ''
        if planned is not None:
            return planned, 'optimizing', ''
    if memory.plant is not None:
        try:  # a local step, not a new path
            _, gain = linearised or _sensitivity(problem, memory, theta, timings)
            session.result.model_iterations += 1
            with timings.phase('local_plan'):
                H = aims.B @ problem.robot.jacobian(measured.q_final) @ gain
                return theta - np.linalg.pinv(H) @ (estimate - aims.goal), 'learning', ''
        except NUMERICAL_ERRORS as failure:
            memory.reject_plant('; '.join(filter(None, [
                reason, f'its sensitivity failed ({failure})'])))
        aims.B = np.eye(len(aims.goal))
        with timings.phase('prediction'):
            aim, estimate, _ = aims.estimate(memory, problem)
        error = float(np.linalg.norm(estimate - aims.goal))
    if memory.nominal and aims.carried is None:  # it knows no more than plain endpoint
        # learning: its step (a J_c re-plan at the aim takes a new path, whose residual the
        # trial has not measured). With the residual's gain an earlier goal measured on
        # tracked trials (memory.aim_gain), the J_c plan at the secant's aim below: eqn
        # (18) solved to the aim, where plain's linear step leaves its second order
        return _plain_trial(problem, aims, theta, measured, timings)
    aims.planned('map', theta, measured.q_final)
    local = [problem.final_joints(theta), measured.q_final]
    near = error < ADOPT_ABOVE * tolerance
    for starts in ((local, local + list(seeds)) if near else (local + list(seeds),)):
        planned, iterations, reason = _plan_for_aim(problem, criterion, memory,
                                                    aims.next_aim(aim, estimate), theta,
                                                    starts, tolerance, timings=timings)
        session.result.model_iterations += iterations
        if planned is not None:
            return planned, 'optimizing', ''
    return None, '', reason


def _posture_risk(problem, theta, planned, residual):
    """The change [m] of the measured residual that a J_c re-plan ``planned`` risks: the
    plant's ``residual`` [m] at the last trial's ``theta`` (what the identified model does
    not explain there, the sensor's noise floor removed: a link length, a joint spring, a
    joint's stick; the noise does not move with the posture) is a function of the
    arm's posture, and one that varies by its own size per radian of the final joints (the
    trigonometric functions of the joint angles that kinematic and static errors are) may
    change by ``residual`` times the plan's change of the final joints [rad] (a redundant
    arm's re-plan can reach the same endpoint in another posture); the local plan keeps the
    posture, and with it the residual that the aim has removed."""
    moved = np.linalg.norm(problem.final_joints(planned) - problem.final_joints(theta))
    return residual * float(moved)


def _local_plan(problem, criterion, memory, theta, aim, tolerance, linearised=None,
                max_iterations=6, timings=NO_TIMES, least_cost=True):
    """Gauss-Newton steps from ``theta`` on the identified closed loop, of least norm in the
    metric of ``criterion``'s local quadratic model at ``theta`` with ``least_cost`` (the
    step that changes the feedforward's J_c least, to second order), else of least norm
    in theta (plain's H^+ step), until it predicts the endpoint ``aim`` [m] to
    AIM_FRACTION ``tolerance`` (``linearised``: the closed_loop_sensitivity at ``theta``
    if known): (theta, iterations), theta None when they do not get there. The path
    changes little, and with it the residual the aim has removed (a J_c re-plan takes
    another path, whose residual the trials have not measured). ``timings`` records its
    ``'local_plan'``, ``'prediction'`` and ``'sensitivity'``; an iterate that meets the
    aim is only simulated, not linearised."""
    with timings.phase('local_plan'):
        # W^-1: min dtheta' W dtheta (least change of J_c), or I: min |dtheta| (plain's)
        metric = (np.linalg.inv(criterion.quadratic_weight(theta)) if least_cost
                  else np.eye(len(theta)))
        for iteration in range(1, max_iterations + 1):
            if iteration == 1 and linearised is not None:
                run, gain = linearised
            else:
                with timings.phase('prediction'):
                    run, gain = closed_loop_run(problem, memory.settings, memory.plant,
                                                theta), None
            miss = problem.robot.fk(run.q_final) - aim
            if np.linalg.norm(miss) < AIM_FRACTION * tolerance:
                return theta, iteration
            if gain is None:
                _, gain = _sensitivity(problem, memory, theta, timings, run)
            theta = least_change_step(theta, problem.robot.jacobian(run.q_final) @ gain,
                                      metric, miss)
        return None, max_iterations


def _plan_for_aim(problem, criterion, memory, aim, theta, seeds, tolerance, accept_error=0.0,
                  linearised=None, timings=NO_TIMES, worth_below=None):
    """The J_c optimum whose predicted endpoint is ``aim`` [m]: (theta, iterations, reason);
    theta None with the reason when the predictor has no plan (an aim out of its reach is
    not the goal out of reach: the reason says so). On the identified closed loop a plan
    predicted to miss the aim by less than ``accept_error`` [m] will do; ``linearised`` is
    that loop's closed_loop_sensitivity at ``theta`` if known, ``worth_below`` the J_c a
    plan on it is of use below (:func:`plan_closed_loop`). ``timings`` records its
    ``'global_plan'`` and what that contains."""
    aimed = problem.with_goal(aim)
    with timings.phase('global_plan'):
        if memory.plant is None:
            planned, iterations, reason = _plan_on_map(aimed, criterion, memory, theta, seeds,
                                                       tolerance, timings)
        else:
            planned, iterations, reason = plan_closed_loop(
                aimed, criterion, memory.settings, memory.plant, theta, seeds,
                endpoint_tolerance=AIM_FRACTION * tolerance, accept_error=accept_error,
                linearised=linearised, worth_below=worth_below, timings=timings)
    if 'not reachable' in reason:
        reason = (f'the aim point {np.round(aim, 6).tolist()} is out of the reach of the '
                  f'{_predictor_name(memory)}')
    return planned, iterations, reason


def _predictor_name(memory):
    if memory.plant is not None:
        return 'identified closed loop'
    return 'model' if memory.closed_loop is None else 'learned closed loop'


def _plan_on_map(problem, criterion, memory, theta, seeds, tolerance, timings=NO_TIMES):
    """The J_c optimum on the memory's linear trial map (:meth:`RobotMemory.endpoint_map`:
    the nominal eqn 18, or the learned closed loop linearised at ``theta``): (theta,
    iterations, reason). A learned map is re-linearised at its plan until the two maps
    predict the plan's endpoint within AIM_FRACTION ``tolerance`` [m] (its gravity and
    approach terms are taken at the theta it is linearised at), MAP_ITERATIONS times at
    most."""
    endpoint_map, total = memory.endpoint_map(problem, theta), 0
    for _ in range(MAP_ITERATIONS):
        planned, iterations, reason = _plan(problem, criterion, endpoint_map, seeds,
                                            PATH_SAMPLES, timings=timings)
        total += iterations
        if planned is None or memory.closed_loop is None:
            break
        relinearised = memory.endpoint_map(problem, planned)
        moved = problem.robot.fk(relinearised(planned)) - problem.robot.fk(
            endpoint_map(planned))
        endpoint_map = relinearised
        if np.linalg.norm(moved) < AIM_FRACTION * tolerance:
            break
    return planned, total, reason


def learn_adaptive(problem, criterion, execute, settings, theta_start=None, knowledge=(),
                   random_starts=32, tolerance=1e-4, max_trials=20, on_trial=None, seed=0,
                   start_learned=False, memory=None, endpoint_noise=0.0, timings=None):
    """Learn the task on a robot that differs from the controller's model (module doc).

    Trial 1 is the J_c optimum on the best predictor (the validated identified plant of
    ``memory``, else the nominal model), aimed off the goal by the offset learned near it;
    a goal learned before runs its theta (so does ``theta_start`` with ``start_learned``);
    a replayed theta that converges on its first trial identifies nothing (its aim offset
    is remembered on the predictor as it is; re-identification waits for the next plan).
    After each trial the measured endpoint drives the correction (:func:`_next_plan`: a
    J_c re-plan at the aim of :class:`_AimLearning` where the plant predicts the trial,
    else a minimum-norm step on the best sensitivity known);
    the learning is converged when the mean square true error given the trials averaged
    at the last aim and the endpoint sensor's ``endpoint_noise`` [m, sigma per axis]
    (:func:`~.results.rms_error`) is below ``tolerance``: with a sensor sigma s, at least
    m s^2 / tolerance^2 trials (m task axes) are averaged; stalls are judged on the error
    with the noise floor removed (:func:`~.results.estimated_error`). When the
    error stops decreasing (over two trials, or a step made it worse beyond the noise) or
    the predictor has no plan, plain endpoint learning continues from the best trial
    (:func:`~.plain.continue_plain`). Every model failure is a reason, never raised.
    ``memory`` (a :class:`RobotMemory` of this robot) carries what earlier goals taught and
    is extended with this one. ``timings`` (a :class:`~.timing.PhaseTimes`) records the
    phases of the work.
    """
    if settings.controller.nq != problem.robot.nq:
        raise ValueError('the controller model does not match the problem robot')
    if not (np.isfinite(endpoint_noise) and endpoint_noise >= 0):
        raise ValueError(f'endpoint_noise must be >= 0 [m], got {endpoint_noise!r}')
    if memory is None:
        memory = RobotMemory(settings)
    elif memory.settings.controller.nq != problem.robot.nq:
        raise ValueError('the memory is of another robot')
    session = _Session(problem, criterion, execute, max_trials, on_trial, timings=timings)
    timings = session.timings
    seeds = plan_seeds(problem, theta_start, knowledge, random_starts, seed)
    goal, notes = problem.goal, []
    learned = memory.learned_theta(goal)
    replayed = start_learned and theta_start is not None or learned is not None
    if start_learned and theta_start is not None:
        theta = problem.structure.check_theta(theta_start)
    elif learned is not None:
        theta = learned
    else:
        memory.refresh(timings)
        with timings.phase('global_plan'):  # eqn (18)
            theta, iterations, reason = _plan(problem, criterion,
                                              LinearEndpoint.nominal(problem), seeds,
                                              PATH_SAMPLES, timings=timings)
        session.result.model_iterations += iterations
        if theta is None:
            return session.finish(False, reason)
        theta = _aimed_first(problem, criterion, memory, theta, seeds, tolerance, session,
                             notes)
    noise_step = 4.0 * endpoint_noise * np.sqrt(len(goal))
    aims = _AimLearning(goal, endpoint_noise, noise_step)
    if memory.aim_gain is not None and memory.aim_gain.shape == aims.B.shape:
        aims.B = memory.aim_gain.copy()  # the residual's gain the last goal measured
        aims.carried = memory.aim_gain.copy()
    errors, best, identify, previous_estimate = [], None, True, None
    try:
        measured = session.trial(theta, 'learning')
        if replayed and not rms_error(measured.endpoint - goal, endpoint_noise, 1) < tolerance:
            memory.refresh(timings)  # the plans' predictor, as identified before this trial
        while True:  # near the goal, a predictor that changes every trial would only
            # move the plan along its null space: it is kept as it is (ADOPT_ABOVE); an
            # identified plant without a plan is not taken again for this goal
            far = np.linalg.norm(measured.endpoint - goal) > ADOPT_ABOVE * tolerance
            memory.observe(problem, measured, identify and far, timings)
            aims.add(theta, measured.endpoint)
            aim, estimate, count = _estimate(aims, memory, problem, timings)
            error = estimated_error(estimate - goal, endpoint_noise, count)
            if not aims.handed_to_plain:
                aims.judge(problem, estimate, previous_estimate)
                if aims.handed_to_plain:
                    notes.append(f'plain\'s step from trial {len(errors) + 1}: '
                                 f'{aims.handed_to_plain}')
            previous_estimate = estimate
            if errors:
                aims.stepped(error, errors[-1])
            errors.append(error)
            if best is None or error < best[0]:
                best = (error, theta, measured)
            if rms_error(estimate - goal, endpoint_noise, count) < tolerance:
                memory.remember(problem, estimate, aim - estimate, theta)
                with timings.phase('prediction'):
                    try:
                        aims.measure_ratio(memory, problem, aim, estimate)
                    except NUMERICAL_ERRORS:
                        pass  # the ratio of the last secant step, if any, stays
                if aims.ratio is not None:
                    memory.keep_aim_gain(aims.ratio * np.eye(len(goal)))
                return session.finish(True, _notes(notes, memory))
            planned = None
            # plain's own steps are not judged (plain does not go back: its fallback from
            # the best trial would only repeat them)
            reason = '' if aims.step is not None and aims.step[0] == 'plain' else _stalled(
                errors, 2.0 * endpoint_noise * np.sqrt(len(goal)))
            if not reason:
                with timings.phase('prediction'):
                    try:
                        aims.secant(memory, problem, aim, estimate)
                    except NUMERICAL_ERRORS as failure:
                        memory.reject_plant(f'its prediction failed ({failure})')
                        aims.B = np.eye(len(goal))
                        aim, estimate, count = aims.estimate(memory, problem)
                identified = memory.plant is not None
                try:
                    planned, phase, reason = _next_plan(problem, criterion, memory, aims, aim,
                                                        estimate, measured, seeds, tolerance,
                                                        session)
                except NUMERICAL_ERRORS as failure:
                    reason = f'the step failed ({failure})'
                identify = identify and not (identified and memory.plant is None)
                with timings.phase('prediction'):  # a plan beyond the limits: plain's step
                    refusal = planned is not None and implausible(problem, memory, planned)
                if refusal:
                    planned, reason = None, refusal
            if planned is None:
                notes.append(f'plain endpoint learning from trial {errors.index(best[0]) + 1} '
                             f'after trial {len(errors)}: {reason}')
                theta = plain_step(problem, best[1], best[2], timings)
                result = continue_plain(session, theta, session.trial(theta, 'learning'),
                                        tolerance, endpoint_noise, _notes(notes, memory))
                if result.converged:
                    with timings.phase('prediction'):
                        _remember_plain(memory, problem, result)
                return result
            theta = planned
            measured = session.trial(theta, phase)
    except TrialBudgetExceeded as error:
        return session.finish(False, _notes(notes, memory, str(error)))


def _aimed_first(problem, criterion, memory, theta, seeds, tolerance, session, notes):
    """The first trial's theta: the nominal optimum ``theta`` re-planned on the memory's
    predictor and aim offset when it has either; ``theta`` itself when that fails. On the
    identified plant the plan iterates from the theta learned for the nearest goal first
    (it reaches that goal on the robot: near the new one, the linearisation holds where the
    nominal optimum's, far from it on a robot with stiction, may not), then from ``theta``.
    Where no plan reaches the aim (to AIM_FRACTION ``tolerance``: a steep friction law can make the
    J_c iterates cycle at millimetres), the one predicted nearest to it is moved onto it by
    the local plan on the identified closed loop (:func:`_local_plan`: the least change of a
    near-optimal plan); failing that it is taken if it is predicted nearer the aim than
    ``theta`` (the trials correct the rest). A plan on a learned closed loop that corrects
    the nominal prediction by more than TRUST_EFFECT times the effect the model was
    validated on is not taken (:func:`_within_learned_effect`)."""
    timings = session.timings
    with timings.phase('prediction'):
        aim = problem.goal + memory.offset(problem.goal)
    if memory.nominal and not np.any(aim != problem.goal):
        return theta
    nearest, accept = None, tolerance
    if not memory.nominal:
        if memory.plant is not None:
            nearest = memory.nearest_theta(problem.goal)
        try:  # a plan predicted nearer the aim than the nominal optimum is a better trial 1
            with timings.phase('prediction'):
                accept = max(tolerance, float(np.linalg.norm(memory.predict(problem, theta)
                                                             - aim)))
        except NUMERICAL_ERRORS:
            pass
    closest, reason = None, ''
    for start in [theta] if nearest is None else [nearest, theta]:
        try:
            planned, iterations, reason = _plan_for_aim(problem, criterion, memory, aim,
                                                        start, seeds, tolerance, np.inf,
                                                        timings=timings)
            session.result.model_iterations += iterations
            if planned is None:
                continue
            with timings.phase('prediction'):
                predicted = memory.predict(problem, planned)
                error = float(np.linalg.norm(predicted - aim))
                trusted = _within_learned_effect(problem, memory, planned, predicted)
        except NUMERICAL_ERRORS as failure:
            reason = str(failure)
            continue
        if not trusted:
            reason = (f'its plan needs more of the learned closed loop than {TRUST_EFFECT:g} '
                      f'times the effect it was validated on')
            continue
        if error < AIM_FRACTION * tolerance:
            return planned
        if closest is None or error < closest[0]:
            closest = (error, planned)
    if closest is not None and memory.plant is not None:
        try:
            polished, iterations = _local_plan(problem, criterion, memory, closest[1], aim,
                                               tolerance, timings=timings)
            session.result.model_iterations += iterations
        except NUMERICAL_ERRORS:
            polished = None
        if polished is not None:
            return polished
    if closest is not None and closest[0] < accept:
        return closest[1]
    notes.append(f'trial 1 is the nominal optimum: {reason or "no plan nearer the aim"}')
    return theta


def _within_learned_effect(problem, memory, theta, predicted=None):
    """Whether a plan on the learned closed loop of ``memory`` stays within what that model
    was validated on: its correction of the nominal prediction of ``theta`` [m] at most
    TRUST_EFFECT times the nominal model's held-out miss (the size of the closed-loop effect
    in the trials it was fitted on). True without a learned closed loop. ``predicted``: the
    memory's prediction of ``theta`` [m] where the caller has it."""
    model = memory.closed_loop
    if memory.plant is not None or model is None:
        return True
    if predicted is None:
        predicted = memory.predict(problem, theta)
    correction = predicted - problem.endpoint(theta)
    return bool(np.linalg.norm(correction) <= TRUST_EFFECT * model.nominal_score)


# A first trial planned on the learned closed loop is taken only where the model's correction
# of the nominal prediction is at most this multiple of the effect it was validated on: the
# closed loop's error is a lag or an offset of the size seen in its trials, and a plan that
# needs far more extrapolates the fitted form (planar4, effort_at_T, at real time: a plan for
# a new goal ended 1.3 m from it where the effect seen was 23 mm, then 8 trials).
TRUST_EFFECT = 3.0
ADOPT_ABOVE = 30.0  # a goal's trials re-identify its predictor while error > this x tolerance
# The local plan of least change of theta (plain's metric: the path, so the residual the
# aim has removed, changes least) is taken over the one of least change of J_c unless
# that is cheaper by more than this fraction, and the local plan (either)
# taken over a J_c re-plan at the same aim unless that re-plan is cheaper by more than this
# fraction: 0.5 %, below the J_c gaps to the true optimum that bench robust reports for the
# goals ours learns (up to about 1 %), so a re-plan is not worth the trial that its new
# path's unmeasured residual costs for less.
LOCAL_COST_MARGIN = 0.005
# A plan meets its aim on the predictor to this fraction of the endpoint tolerance: the
# planner's own miss then adds at most 1 % to what the trials have to correct (the
# measured residual is judged against the whole tolerance).
AIM_FRACTION = 0.01
STALL_RATIO = 0.5  # learning stalls when two trials reduce the error by less than this

# The learned closed loop's map is re-linearised at its plan at most this often: its gravity
# and approach terms move with the plan's final joints by far less than the plan's step, so
# the maps agree after one or two (a joint whose approach sign flips may alternate).
MAP_ITERATIONS = 4


def _stalled(errors, margin):
    """Why the estimated errors [m] show a stall ('' when they do not): the last step made
    it worse by more than ``margin`` [m], or the last two did not reduce it to
    STALL_RATIO of what it was (beyond ``margin``)."""
    if len(errors) >= 2 and errors[-1] > errors[-2] + margin:
        return f'the step made the error worse ({errors[-2]:.3g} -> {errors[-1]:.3g} m)'
    if len(errors) >= 3 and errors[-1] > STALL_RATIO * errors[-3] + margin:
        return (f'the error did not decrease over two trials ({errors[-3]:.3g} -> '
                f'{errors[-1]:.3g} m)')
    return ''


def _remember_plain(memory, problem, result):
    """Keep a goal that plain learning converged on, if the predictor can say its aim."""
    try:
        aim = memory.predict(problem, result.theta)
    except NUMERICAL_ERRORS as error:
        memory.reject_plant(f'its prediction failed ({error})')
        aim = memory.predict(problem, result.theta)
    memory.remember(problem, result.last.endpoint, aim - result.last.endpoint, result.theta)


def _notes(notes, memory, *more):
    """The reason of a result: what happened, and why the identified plant is not used."""
    return '; '.join(filter(None, notes + [memory.note, *more]))
