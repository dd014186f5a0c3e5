"""Learning a robot that differs from its model: identify, predict, plan (issue 4).

The controller applies computed torque with its own (nominal) model; the robot it drives
differs (heavier links, a payload, friction). Every trial records the measured motion and
the applied torques, and the joint-torque regressor makes the torques linear in the
inertial parameters, ``tau = Y(q, qd, qdd) pi + diag(qd) b`` (``b`` viscous friction). So:

1. trial 1 is the model optimum (:func:`~paramlearn_ros.learning.plan_optimal` on eqn 18);
2. the plant is identified from all trials by least squares regularised towards the nominal
   parameters (:class:`Identification`);
3. the closed loop — the nominal controller on the identified plant, simulated — predicts
   ``q_T(theta)``; anchored at the *measured* final joints of the last trial it is
   linearised exactly (a tangent-linear pass along the simulation) and the reduced problem
   (:class:`~paramlearn_ros.learning.ReducedProblem`) solved on it, repeatedly, until the
   plan is a fixed point (model iterations, no trials);
4. the plan is executed unless its predicted path leaves the joint limits, and 2-4 repeat
   until the measured endpoint meets the goal.

An :class:`Identification` may be kept across the tasks of one robot: later tasks are then
planned on the identified plant from their first trial.

:func:`true_optimum` is the yardstick: the least ``J_c`` that reaches the goal on the true
closed loop, computed offline with the true plant. :func:`scenario_report` measures both.
Pure numpy, scipy and Pinocchio: no ROS here.
"""

import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.optimize import minimize

from .learning import (LinearEndpoint, ModelExecutor, TrialBudgetExceeded, TrialResult,
                       _Session, find_feasible, learn_optimal, plan_optimal, plan_seeds,
                       random_final_joints)
from .identification import Identification
from .robot import RobotModel
from .setup_config import node_parameters
from .simulation import reference_from_theta
from .true_robot import TrueRobot


# ------------------------------------------------------------ the closed loop
@dataclass(frozen=True, eq=False)
class ControllerSettings:
    """What is known of the simulator's controller: its model and how it runs a trial.

    ``dt`` is the integration step [s], ``kp`` [1/s^2] and ``kd`` [1/s] the PD gains on the
    reference, ``period`` [s] the knot spacing of the feedforward trajectory.
    """

    controller: RobotModel
    dt: float = 1e-3
    kp: float = 0.0
    kd: float = 0.0
    period: float = 0.01

    def __post_init__(self):
        if not isinstance(self.controller, RobotModel):
            raise ValueError('controller must be a RobotModel')
        for name in ('dt', 'period'):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be positive, got {value!r}')
        if not (np.isfinite(self.kp) and np.isfinite(self.kd) and self.kp >= 0 and self.kd >= 0):
            raise ValueError('kp and kd must be finite and non-negative')

    @classmethod
    def from_config(cls, controller, params_file):
        """Settings from a params file: the simulator's step and gains, the learner's period."""
        simulator = node_parameters(params_file, 'simulator')
        learner = node_parameters(params_file, 'learner')
        return cls(controller, float(simulator.get('step', 1e-3)),
                   float(simulator.get('kp', 0.0)), float(simulator.get('kd', 0.0)),
                   float(learner.get('feedforward_period', 0.01)))

    def run(self, problem, plant, theta, record_every=1, trial_index=0):
        """One simulated trial of ``theta`` (a SimulationResult) on ``plant``: a RobotModel
        (exact signals, as the learning code predicts) or a
        :class:`~paramlearn_ros.true_robot.TrueRobot` (its engine, actuators and sensors;
        the noise of trial ``trial_index``)."""
        true_robot = plant if isinstance(plant, TrueRobot) else TrueRobot(plant)
        if true_robot.plant.nq != self.controller.nq or problem.robot.nq != self.controller.nq:
            raise ValueError('controller, plant and problem must have the same joints')
        reference = reference_from_theta(problem, theta, self.period)
        return true_robot.run(self.controller, reference, problem.q0, problem.qd0, self.dt,
                              self.kp, self.kd, record_every, trial_index=trial_index)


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


def _reference_samples(problem, settings, theta, t):
    """q_ref, qd_ref and the held feedforward at the step times ``t`` for ``theta``."""
    q_ref, qd_ref = reference_from_theta(problem, theta, settings.period).sample(t)
    return q_ref, qd_ref, np.diff(qd_ref, axis=0) / np.diff(t)[:, None]


def closed_loop_sensitivity(problem, settings, plant, theta):
    """The simulated closed loop (a SimulationResult) and its exact d q_T / d theta (n x d).

    A tangent-linear pass along the simulated run: the step map of simulation.simulate
    (torque held over a step, ``q += h qd + h^2/2 qdd``, ``qd += h qdd``) differentiated with
    Pinocchio's RNEA derivatives (the controller's ``tau = M^ u + n^``) and ABA derivatives
    (the plant's ``qdd``); saturated torques do not vary. The reference is affine in theta.
    """
    theta = problem.structure.check_theta(theta)
    run = settings.run(problem, plant, theta)
    t, q, qd, tau = run.record.t, run.record.q, run.record.qd, run.record.tau
    q_ref, qd_ref, feedforward = _reference_samples(problem, settings, theta, t)
    zero = _reference_samples(problem, settings, np.zeros_like(theta), t)
    units = [_reference_samples(problem, settings, e, t) for e in np.eye(len(theta))]
    d_q_ref, d_qd_ref, d_feedforward = (
        np.stack([unit[i] - zero[i] for unit in units], axis=-1) for i in range(3))
    controller = settings.controller
    effort = np.where(plant.effort_limit > 0, plant.effort_limit, np.inf)
    n = plant.nq
    dq, dqd = np.zeros((n, len(theta))), np.zeros((n, len(theta)))
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]
        u = feedforward[k] + settings.kp * (q_ref[k] - q[k]) + settings.kd * (qd_ref[k] - qd[k])
        du = (d_feedforward[k] + settings.kp * (d_q_ref[k] - dq)
              + settings.kd * (d_qd_ref[k] - dqd))
        tau_q, tau_v, mass = pin.computeRNEADerivatives(controller.model, controller.data,
                                                        q[k], qd[k], u)
        dtau = tau_q @ dq + (tau_v + np.diag(controller.viscous_friction)) @ dqd + mass @ du
        dtau[np.abs(tau[k]) >= effort] = 0.0  # held at the effort limit
        qdd_q, qdd_v, inverse_mass = pin.computeABADerivatives(
            plant.model, plant.data, q[k], qd[k], tau[k] - plant.viscous_friction * qd[k])
        dqdd = (qdd_q @ dq + (qdd_v - inverse_mass * plant.viscous_friction) @ dqd
                + inverse_mass @ dtau)
        dq = dq + h * dqd + 0.5 * h * h * dqdd
        dqd = dqd + h * dqdd
    return run, dq


def path_excursion(problem, record, bias=None):
    """Largest excursion [rad] of a recorded path beyond the joint limits (0 inside); a
    final-joint ``bias`` [rad] is blended in linearly in time, as the prediction shifts q_T."""
    q = record.q if bias is None else record.q + np.outer(record.t / problem.structure.T, bias)
    robot = problem.robot
    return float(max(np.max(q - robot.upper), np.max(robot.lower - q), 0.0))


# ------------------------------------------------------------------- planning
def plan_closed_loop(problem, criterion, settings, plant, theta, seeds, measured=None,
                     endpoint_tolerance=1e-6, cost_tolerance=1e-6, max_iterations=20):
    """The optimum of ``criterion`` reaching the goal on the predicted closed loop.

    The prediction of q_T(theta) is the controller on ``plant`` simulated, shifted through
    ``measured`` (the final joints [rad] measured for the given ``theta``, if any). Each
    iteration linearises it at the current theta (:func:`closed_loop_sensitivity`) and
    solves the reduced problem on the linear map, seeded by ``seeds`` the first time and by
    the last solution after; its fixed point is a KKT point of the nonlinear problem. Stops
    when the prediction at the current theta meets the goal to ``endpoint_tolerance`` [m]
    and the last step changed the cost by less than ``cost_tolerance`` relative, or after
    ``max_iterations`` plans. Returns (theta, model iterations, '') or, when there is no
    plan, or the last one is predicted to miss the goal (no fixed point found) or to leave
    the joint limits, (None, its, reason).
    """
    theta = problem.structure.check_theta(theta).copy()
    bias, previous_cost, iterations = None, np.inf, 0
    for count in range(max_iterations + 1):
        run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
        if bias is None:
            bias = np.zeros_like(run.q_final) if measured is None else measured - run.q_final
        predicted = run.q_final + bias
        cost = criterion.value(theta)
        error = np.linalg.norm(problem.robot.fk(predicted) - problem.goal)
        if count == max_iterations or (error < endpoint_tolerance
                                       and abs(previous_cost - cost) <= cost_tolerance * cost):
            break
        endpoint_map = LinearEndpoint(predicted - gain @ theta, gain)
        planned, planning = plan_optimal(problem, criterion, endpoint_map, seeds)
        iterations += planning + 1
        if planned is None:
            return None, iterations, 'the goal is not reachable on the identified model'
        theta, previous_cost, seeds = planned, cost, [endpoint_map(planned)]
    if error >= endpoint_tolerance:
        return None, iterations, (f'no plan found on the identified closed loop in '
                                  f'{max_iterations} iterations (predicted endpoint error '
                                  f'{error:.3g} m)')
    excursion = path_excursion(problem, run.record, bias)
    if excursion > 0:
        return None, iterations, (f'the predicted path leaves the joint limits by '
                                  f'{excursion:.3g} rad')
    return theta, iterations, ''


def learn_adaptive(problem, criterion, execute, settings, theta_start=None, knowledge=(),
                   random_starts=32, tolerance=1e-4, max_trials=20, on_trial=None, seed=0,
                   regularisation=1e-10, start_learned=False, identification=None):
    """Learn the task on a robot that differs from the controller's model (module doc).

    ``execute`` must report the executed trajectory (TrialResult.record, a TrialRecord,
    possibly decimated): learning stops unconverged after a trial without one. Converged
    when the measured endpoint error [m] is below ``tolerance``. With ``start_learned``
    (``theta_start`` was learned for this very goal) the first trial runs ``theta_start`` as
    it is instead of the nominal plan. ``identification`` (an
    :class:`Identification` of the controller's model) carries the trials of earlier tasks
    on the same robot and is extended with this task's; when it holds data, the first trial
    is planned on the identified plant already.
    """
    if settings.controller.nq != problem.robot.nq:
        raise ValueError('the controller model does not match the problem robot')
    session = _Session(problem, criterion, execute, max_trials, on_trial)
    nominal_map = LinearEndpoint.nominal(problem)
    seeds = plan_seeds(problem, theta_start, knowledge, random_starts, seed)
    if identification is None:
        identification = Identification(settings.controller, regularisation)
    elif identification.nominal.nq != problem.robot.nq:
        raise ValueError('the identification is of another robot')
    plant = identification.model() if identification.samples else settings.controller
    if start_learned and theta_start is not None:
        theta = problem.structure.check_theta(theta_start)
    else:
        theta, iterations = plan_optimal(problem, criterion, nominal_map, seeds)  # eqn (18)
        session.result.model_iterations += iterations
        reason = 'the goal is not reachable on the model'
        if theta is not None and identification.samples:
            theta, iterations, reason = plan_closed_loop(
                problem, criterion, settings, plant, theta, seeds,
                endpoint_tolerance=0.01 * tolerance)
            session.result.model_iterations += iterations
        if theta is None:
            return session.finish(False, reason)
    try:
        measured = session.trial(theta, 'learning')
        while session.result.history[-1].endpoint_error >= tolerance:
            if measured.record is None:
                return session.finish(False, 'the trial reported no trajectory record to '
                                             'identify the plant from')
            identification.add(measured.record)
            plant = identification.model()
            theta, iterations, reason = plan_closed_loop(
                problem, criterion, settings, plant, theta, seeds, measured.q_final,
                endpoint_tolerance=0.01 * tolerance)
            session.result.model_iterations += iterations
            if theta is None:  # never execute what the prediction says misses or leaves limits
                return session.finish(False, reason)
            seeds = [measured.q_final]
            measured = session.trial(theta, 'optimizing')
        return session.finish(True)
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))


# ------------------------------------------------------------------ yardstick
def _distinct_model_optima(problem, criterion, seeds, count):
    """Up to ``count`` distinct model optima (theta), cheapest first, one per seed's basin."""
    nominal_map = LinearEndpoint.nominal(problem)
    found = []
    for q_start in seeds:
        theta, _ = plan_optimal(problem, criterion, nominal_map, [q_start])
        if theta is not None and all(np.linalg.norm(theta - other) > 1e-4 * (
                1 + np.linalg.norm(theta)) for other in found):
            found.append(theta)
    return sorted(found, key=criterion.value)[:count]


def true_optimum(problem, criterion, settings, plant, theta_start=None, starts=4,
                 random_starts=32, seed=0):
    """min J_c(theta) s.t. h(q_T(theta)) = goal on the *true* closed loop, offline.

    SLSQP in theta with the endpoint Jacobian ``J(q_T) d q_T / d theta`` of the simulated
    controller on ``plant`` (:func:`closed_loop_sensitivity`), started from ``theta_start``
    and from the ``starts`` cheapest distinct optima of the model among ``random_starts``
    seeds. Joint limits are not imposed (check the path with :func:`path_excursion`).
    Returns (theta, cost) of the best start reaching the goal to 1e-8 m, or (None, inf).
    """
    robot, goal = problem.robot, problem.goal
    seeds = list(random_final_joints(problem, random_starts, seed)) if random_starts else []
    candidates = (_distinct_model_optima(problem, criterion, seeds, starts)
                  if seeds and starts else [])
    if theta_start is not None:
        candidates.insert(0, problem.structure.check_theta(theta_start))
    if not candidates:
        raise ValueError('no start: give theta_start or random_starts > 0')
    cache = {}

    def linearised(theta):
        key = theta.tobytes()
        if key not in cache:
            cache.clear()
            run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
            cache[key] = (robot.fk(run.q_final) - goal, robot.jacobian(run.q_final) @ gain)
        return cache[key]

    best, best_cost = None, np.inf
    for start in candidates:
        result = minimize(lambda th: (criterion.value(th), criterion.gradient(th)), start,
                          jac=True, method='SLSQP',
                          constraints=[{'type': 'eq', 'fun': lambda th: linearised(th)[0],
                                        'jac': lambda th: linearised(th)[1]}],
                          options={'ftol': 1e-12, 'maxiter': 200})
        error = np.linalg.norm(settings.run(problem, plant, result.x).endpoint - goal)
        cost = criterion.value(result.x)
        if error < 1e-8 and cost < best_cost:
            best, best_cost = result.x, cost
    return best, best_cost


# ------------------------------------------------------------------ scenarios
def scenario_report(setup, settings, goals, scenarios, tolerance=1e-4, max_trials=30,
                    random_starts=32, baseline_tolerance=1e-6, with_optimum=True,
                    record_every=1, share_identification=False):
    """Measure learning under plant mismatch; one dict per (scenario, goal).

    ``scenarios`` maps names to RobotModel.perturbed arguments (see
    :func:`~paramlearn_ros.true_robot.load_scenarios`);
    trials run on :class:`SimulatedTrials` recording every ``record_every`` steps. Each dict
    holds the adaptive learner's ``trials``, ``cost``, ``endpoint_error`` [m] (measured),
    ``compute_s``, ``model_iterations``, ``converged``, ``reason`` and
    ``limit_violations`` (trials whose execution left a joint or effort limit); the model
    optimum's ``nominal_cost``; plain learning's (pinv feasibility from the model optimum
    until J_f < ``baseline_tolerance``) ``baseline_trials``, ``baseline_cost``,
    ``baseline_converged``; with ``with_optimum`` the yardstick ``true_cost``
    (:func:`true_optimum`, None when not found), its ``true_s`` [s], the excursion of its
    path beyond the joint limits ``true_path_excursion`` [rad] and ``cost_gap`` =
    cost / true_cost - 1. With ``share_identification`` the goals of a scenario are learned
    in turn with one :class:`Identification`, so later goals start from what earlier ones
    taught.
    """
    rows = []
    for name, perturbation in scenarios.items():
        plant = settings.controller.perturbed(**perturbation)
        shared = Identification(settings.controller) if share_identification else None
        for goal in goals:
            problem = setup.problem(goal)
            criterion = setup.criterion(problem)
            execute = SimulatedTrials(problem, settings, plant, record_every)
            result = learn_adaptive(problem, criterion, execute, settings,
                                    random_starts=random_starts, tolerance=tolerance,
                                    max_trials=max_trials, identification=shared)
            row = {'scenario': name, 'goal': [float(g) for g in problem.goal],
                   'trials': result.trials, 'cost': result.cost,
                   'endpoint_error': result.endpoint_error, 'compute_s': result.compute_s,
                   'model_iterations': result.model_iterations,
                   'converged': result.converged, 'reason': result.reason,
                   'limit_violations': sum(1 for found in execute.violations if found)}
            nominal = learn_optimal(problem, criterion, ModelExecutor(problem),
                                    random_starts=random_starts)
            row['nominal_cost'] = nominal.cost if nominal.converged else None
            if nominal.converged:
                plain = find_feasible(problem, criterion,
                                      SimulatedTrials(problem, settings, plant, record_every),
                                      nominal.theta, 'pinv', baseline_tolerance, max_trials)
                row.update(baseline_trials=plain.trials, baseline_cost=plain.cost,
                           baseline_converged=plain.converged)
            if with_optimum:
                started = time.perf_counter()
                theta, true_cost = true_optimum(problem, criterion, settings, plant,
                                                result.theta, random_starts=random_starts)
                found = theta is not None
                row.update(
                    true_cost=true_cost if found else None,
                    true_s=time.perf_counter() - started,
                    true_path_excursion=path_excursion(
                        problem, settings.run(problem, plant, theta).record) if found else None,
                    cost_gap=result.cost / true_cost - 1.0 if found else None)
            rows.append(row)
    return rows
