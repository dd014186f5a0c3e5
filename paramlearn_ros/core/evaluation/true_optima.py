"""The yardstick of learning on a robot unlike its model.

:func:`true_optimum` is the least ``J_c`` that reaches the goal on the true closed loop,
computed offline with the true plant. :func:`scenario_report` measures ours and the nominal
optimum against it per goal and scenario. Pure numpy, scipy and Pinocchio: no ROS here."""

import time

import numpy as np
from scipy.optimize import minimize

from ..learning.planning import LinearEndpoint, learn_optimal, plan_optimal, random_final_joints
from ..learning.results import ModelExecutor
from ..learning.paper import find_feasible
from ..sim.true_robot import TrueRobot
from ..learning.closed_loop_planning import SimulatedTrials
from ..sim.closed_loop import _lagged_plant, closed_loop_sensitivity, path_excursion
from ..learning.memory import RobotMemory
from ..learning.ours import learn_adaptive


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
    seeds. ``plant`` (a RobotModel, or a TrueRobot with a torque lag: :func:`_lagged_plant`)
    is the whole true robot: its kinematics (e.g. scaled links) place the tip. Joint limits
    are not imposed (check the path with :func:`path_excursion`). Returns (theta, cost) of
    the best start reaching the goal to 1e-8 m, or (None, inf).
    """
    robot, goal = _lagged_plant(plant)[0], problem.goal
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
        result = minimize(criterion.value_and_gradient, start,
                          jac=True, method='SLSQP',
                          constraints=[{'type': 'eq', 'fun': lambda th: linearised(th)[0],
                                        'jac': lambda th: linearised(th)[1]}],
                          options={'ftol': 1e-10, 'maxiter': 60})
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

    ``scenarios`` maps names to scenarios (see
    :func:`~paramlearn_ros.core.sim.true_robot.load_scenarios`; the yardstick is computed on the
    true robot's noise-free plant);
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
        true_robot = TrueRobot.from_scenario(settings.controller, perturbation)
        plant = true_robot.plant  # its noise-free plant: the yardstick's
        shared = RobotMemory(settings) if share_identification else None
        for goal in goals:
            problem = setup.problem(goal)
            criterion = setup.criterion(problem)
            execute = SimulatedTrials(problem, settings, true_robot, record_every)
            result = learn_adaptive(
                problem, criterion, execute, settings, random_starts=random_starts,
                tolerance=tolerance, max_trials=max_trials, memory=shared,
                endpoint_noise=float(true_robot.scenario['endpoint_noise']))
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
                                      SimulatedTrials(problem, settings, true_robot,
                                                      record_every),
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
