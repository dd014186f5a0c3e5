"""Learning algorithms (§4) on the paper's example, against independent solutions."""

import numpy as np
import pytest

from core_fixtures import REFERENCE_COSTS, TABLE2_GOALS, THETA0, paper_setup
from paramlearn_ros.core.structure.basis import Structure
from paramlearn_ros.core.learning.planning import (LinearEndpoint, ReducedProblem, learn_optimal,
                                                   predicted_path_violation)
from paramlearn_ros.core.learning.results import ModelExecutor, TrialResult
from paramlearn_ros.core.learning.cold_start import feedback_theta
from paramlearn_ros.core.learning.paper import find_feasible, optimize_projection
from paramlearn_ros.core.learning.structure_search import identify_structure
from paramlearn_ros.core.model.problem import PointToPoint, make_criterion

GOAL = np.array([2.0, 1.5])


def task(goal=GOAL):
    setup = paper_setup()
    problem = setup.problem(goal)
    return problem, setup.criterion(problem), ModelExecutor(problem)


def independent_endpoint_error(problem, theta):
    return float(np.linalg.norm(problem.endpoint(theta) - problem.goal))


@pytest.fixture(scope='module')
def cold_results():
    results = []
    for goal in TABLE2_GOALS:
        problem, criterion, execute = task(goal)
        results.append((learn_optimal(problem, criterion, execute), execute.count))
    return results


# ------------------------------------------------------------------ feasibility
def test_paper_gradient_method_reaches_the_goal_from_theta0():
    problem, criterion, execute = task()
    result = find_feasible(problem, criterion, execute, THETA0, method='gradient')
    assert result.converged
    assert independent_endpoint_error(problem, result.theta) ** 2 < 1e-4
    assert result.history[-1].J_f < 1e-4
    assert all(h.J_f >= 1e-4 for h in result.history[:-1])
    assert result.trials == execute.count == len(result.history)
    steps = np.diff([THETA0] + [h.theta for h in result.history], axis=0)
    assert np.all(np.linalg.norm(steps, axis=1) < 1.0)  # |d theta| < 1 (§4.1)
    assert [h.trial for h in result.history] == list(range(1, result.trials + 1))


@pytest.mark.parametrize('method', ['pinv', 'damped'])
def test_pseudoinverse_and_damped_operators_converge_faster(method):
    problem, criterion, execute = task()
    gradient = find_feasible(problem, criterion, ModelExecutor(problem), THETA0)
    result = find_feasible(problem, criterion, execute, THETA0, method=method)
    assert result.converged
    assert independent_endpoint_error(problem, result.theta) ** 2 < 1e-4
    assert result.trials < gradient.trials


def test_feasibility_respects_the_trial_budget_and_the_method_name():
    problem, criterion, execute = task()
    result = find_feasible(problem, criterion, execute, THETA0, max_trials=3)
    assert not result.converged and result.trials == execute.count == 3
    assert '3 trials' in result.reason
    with pytest.raises(ValueError):
        find_feasible(problem, criterion, execute, THETA0, method='newton')


# -------------------------------------------------------------- projection
def test_gradient_projection_lowers_the_cost_and_keeps_the_endpoint():
    problem, criterion, execute = task()
    feasible = find_feasible(problem, criterion, ModelExecutor(problem), THETA0).theta
    result = optimize_projection(problem, criterion, execute, feasible, max_deviation=0.05)
    assert result.converged
    assert independent_endpoint_error(problem, result.theta) ** 2 < 1e-4
    assert criterion.value(result.theta) < 0.5 * criterion.value(feasible)
    assert result.model_iterations > 1
    # never below the global optimum of this goal
    assert criterion.value(result.theta) > REFERENCE_COSTS[0] * 0.999


# ------------------------------------------------------------------ ours
def test_reduced_problem_theta_is_the_constrained_minimum():
    problem, criterion, _ = task()
    rng = np.random.default_rng(31)
    nominal = LinearEndpoint.nominal(problem)
    skewed = LinearEndpoint(nominal.offset + 0.1, nominal.gain + 0.05 * rng.normal(
        size=nominal.gain.shape))
    for endpoint_map in (nominal, skewed):
        reduced = ReducedProblem(problem, endpoint_map, criterion.S_Q)
        q_final = problem.q0 + rng.normal(size=4)
        # KKT of min 1/2 theta^T S theta s.t. B theta = q_T - c
        B, S = endpoint_map.gain, criterion.S_Q
        kkt = np.block([[S, B.T], [B, np.zeros((4, 4))]])
        solution = np.linalg.solve(kkt, np.concatenate([np.zeros(12),
                                                        q_final - endpoint_map.offset]))
        theta = reduced.theta(q_final)
        np.testing.assert_allclose(theta, solution[:12], atol=1e-10)
        np.testing.assert_allclose(endpoint_map(theta), q_final, atol=1e-12)
        assert reduced.cost(q_final) == pytest.approx(criterion.value(theta), rel=1e-12)


def test_secant_correction_passes_through_the_measurements():
    problem, _, _ = task()
    nominal = LinearEndpoint.nominal(problem)
    rng = np.random.default_rng(32)
    theta_a, theta_b = rng.normal(size=12), rng.normal(size=12)
    q_a, q_b = rng.normal(size=4), rng.normal(size=4)
    first = nominal.corrected(theta_a, q_a)
    np.testing.assert_allclose(first(theta_a), q_a, atol=1e-12)
    np.testing.assert_array_equal(first.gain, nominal.gain)
    second = first.corrected(theta_b, q_b, previous=(theta_a, q_a))
    np.testing.assert_allclose(second(theta_b), q_b, atol=1e-12)
    np.testing.assert_allclose(second(theta_a), q_a, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize('index', range(len(TABLE2_GOALS)))
def test_ours_reaches_the_reference_optimum_in_one_trial(cold_results, index):
    result, executions = cold_results[index]
    problem, criterion, _ = task(TABLE2_GOALS[index])
    assert result.converged and result.trials == executions == 1
    assert independent_endpoint_error(problem, result.theta) < 1e-4
    assert criterion.value(result.theta) == pytest.approx(REFERENCE_COSTS[index], rel=1e-3)


def grid_optimum(problem, criterion, step=0.02):
    """Brute force over q_T on h(q_T) = p*: (q1, q2) on a grid, (q3, q4) by two-link IK."""
    B = problem.structure.endpoint_matrix
    W = np.linalg.inv(B @ np.linalg.solve(criterion.S_Q, B.T))
    centre = problem.drift
    axes = [np.arange(c - 1.5 * np.pi, c + 1.5 * np.pi, step) for c in centre[:2]]
    q1, q2 = (a.reshape(-1) for a in np.meshgrid(*axes))
    wrist = np.stack([np.cos(q1) + np.cos(q1 + q2), np.sin(q1) + np.sin(q1 + q2)], 1)
    reach = problem.goal - wrist
    distance = np.linalg.norm(reach, axis=1)
    ok = distance <= 2.0
    q1, q2, reach, distance = q1[ok], q2[ok], reach[ok], distance[ok]
    heading = np.arctan2(reach[:, 1], reach[:, 0])
    best = np.inf
    for elbow in (1.0, -1.0):
        spread = elbow * np.arccos(distance / 2)
        q3 = heading + spread - q1 - q2
        q4 = -2 * spread
        for turns3 in (-1, 0, 1):
            for turns4 in (-1, 0, 1):
                q = np.stack([q1, q2, q3 + 2 * np.pi * turns3, q4 + 2 * np.pi * turns4], 1)
                inside = np.all(np.abs(q) <= problem.robot.upper, axis=1)
                dq = q[inside] - centre
                if len(dq):
                    best = min(best, 0.5 * np.min(np.einsum('ki,ij,kj->k', dq, W, dq)))
    return best


@pytest.mark.parametrize('index', [1, 3])
def test_ours_is_the_global_optimum_of_a_brute_force_search(cold_results, index):
    problem, criterion, _ = task(TABLE2_GOALS[index])
    grid = grid_optimum(problem, criterion)
    ours = criterion.value(cold_results[index][0].theta)
    assert ours <= grid + 1e-6
    assert grid <= ours * 1.005  # the grid is fine enough to tell


@pytest.mark.parametrize('index', range(len(TABLE2_GOALS)))
def test_warm_start_from_the_other_goals_needs_fewer_model_iterations(cold_results, index):
    problem, criterion, execute = task(TABLE2_GOALS[index])
    others = [r.theta for i, (r, _) in enumerate(cold_results) if i != index]
    warm = learn_optimal(problem, criterion, execute, knowledge=others, random_starts=0)
    cold = cold_results[index][0]
    assert warm.converged and warm.trials == 1
    assert warm.model_iterations < cold.model_iterations
    assert criterion.value(warm.theta) == pytest.approx(criterion.value(cold.theta), rel=1e-6)


def linear_executor(problem, gain, offset):
    """A 'robot' whose final joints are offset + gain theta instead of eqn (18)."""
    def execute(theta):
        q_final = offset + gain @ theta
        return TrialResult(theta, problem.robot.fk(q_final), q_final, np.zeros(4))
    return execute


def test_ours_corrects_an_offset_in_one_more_trial():
    problem, criterion, _ = task()
    offset = problem.drift + np.array([0.02, -0.03, 0.01, 0.05])
    execute = linear_executor(problem, problem.structure.endpoint_matrix, offset)
    result = learn_optimal(problem, criterion, execute, random_starts=16)
    assert result.converged and result.trials == 2
    # the optimum of the shifted task: the nominal task seen from the shifted start
    shifted = PointToPoint(problem.robot, problem.structure, offset, problem.qd0, GOAL)
    best = learn_optimal(shifted, criterion, ModelExecutor(shifted), random_starts=16)
    assert criterion.value(result.theta) == pytest.approx(criterion.value(best.theta),
                                                          rel=1e-6)


def test_ours_corrects_a_mismatched_gain_from_measurements():
    problem, criterion, _ = task()
    rng = np.random.default_rng(33)
    gain = problem.structure.endpoint_matrix * 1.05 + 0.01 * rng.normal(size=(4, 12))
    offset = problem.drift + 0.02
    result = learn_optimal(problem, criterion, linear_executor(problem, gain, offset),
                           random_starts=16, max_trials=12)
    assert result.converged
    assert np.linalg.norm(problem.robot.fk(offset + gain @ result.theta) - GOAL) < 1e-4


def test_unreachable_goal_and_missing_seeds():
    problem, criterion, execute = task((4.5, 0.0))  # beyond the 4 m reach
    result = learn_optimal(problem, criterion, execute, random_starts=4)
    assert not result.converged and 'not reachable' in result.reason
    assert execute.count == 0
    with pytest.raises(ValueError):
        learn_optimal(problem, criterion, execute, random_starts=0)


def test_inertia_weighted_optimum_keeps_the_whole_path_inside_the_limits():
    # joint 3 starts at 2.83 rad moving up at 4.5 rad/s: it must brake before 2 pi
    setup = paper_setup()
    problem = PointToPoint(setup.robot, setup.structure, setup.q0, [0, 0, 4.5, 0], [1.0, 1.5])
    inertia = make_criterion(problem, 'inertia')
    result = learn_optimal(problem, inertia, ModelExecutor(problem), random_starts=16)
    assert result.converged
    assert problem.path_violation(result.theta, samples=2001) < 1e-6
    # no worse, in its own criterion, than the constant-Q optimum of the same task
    constant = learn_optimal(problem, make_criterion(problem, setup.weights),
                             ModelExecutor(problem), random_starts=16)
    assert problem.path_violation(constant.theta, samples=2001) < 1e-6
    assert inertia.value(result.theta) <= inertia.value(constant.theta) + 1e-9


# ------------------------------------------------------------- curve fitting
def test_feedback_curve_fit_starts_close_to_the_goal():
    for goal in TABLE2_GOALS[:3]:
        problem, _, _ = task(goal)
        theta = feedback_theta(problem)
        assert independent_endpoint_error(problem, theta) < 0.01
        assert independent_endpoint_error(problem, theta) < 0.05 * independent_endpoint_error(
            problem, THETA0)


def test_feedback_curve_fit_depends_only_on_the_span():
    setup = paper_setup()
    t = np.linspace(0, 1, 11)
    u = []
    for family in ('monomial', 'legendre'):
        structure = Structure(family, 3, 1.0, 4)
        problem = PointToPoint(setup.robot, structure, setup.q0, setup.qd0, GOAL)
        u.append(structure.acceleration(feedback_theta(problem), t))
    np.testing.assert_allclose(u[0], u[1], atol=1e-8)


# ------------------------------------------------------ structure identification
def test_identify_structure_ranks_by_cost_then_size():
    setup = paper_setup()
    candidates = [Structure('minjerk', 4, 1.0, 4), Structure('monomial', 1, 1.0, 4),
                  Structure('legendre', 3, 1.0, 4), Structure('monomial', 2, 1.0, 4),
                  Structure('fourier', 3, 1.0, 4)]
    goals = [TABLE2_GOALS[0], TABLE2_GOALS[2]]
    rows = identify_structure(setup.robot, setup.q0, setup.qd0, goals, candidates,
                              setup.weights, random_starts=8)
    order = [(r['structure'].family, r['structure'].size) for r in rows]
    # the min-acceleration optimum is linear in t: every span holding [1, t] ties, and the
    # smallest such structure wins; constants and [1, cos, sin] do worse.
    assert order[:3] == [('monomial', 2), ('legendre', 3), ('minjerk', 4)]
    assert set(order[3:]) == {('monomial', 1), ('fourier', 3)}
    tied = [r['mean_cost'] for r in rows[:3]]
    assert np.ptp(tied) < 1e-9 * tied[0]
    assert tied[0] == pytest.approx(np.mean([REFERENCE_COSTS[0], REFERENCE_COSTS[2]]),
                                    rel=1e-3)
    assert rows[3]['mean_cost'] > 1.01 * tied[0]
    assert all(r['trials'] == 1 and r['parameters'] == r['structure'].dim for r in rows)


def test_a_run_out_of_trials_keeps_its_cheapest_trial_within_tolerance():
    """The paper's projection held to a tight tolerance runs out of trials; the cheapest
    executed trial that met a looser tolerance is then the result."""
    setup = paper_setup()
    problem = setup.problem([2.0, 1.5])
    criterion = setup.criterion(problem)
    executor = ModelExecutor(problem)
    feasible = find_feasible(problem, criterion, executor, THETA0, 'gradient', 1e-4)
    run = optimize_projection(problem, criterion, executor, feasible.theta, 1e-12,
                              max_trials=15, measured=feasible.last)
    assert not run.converged
    assert not run.keep_cheapest_within(1e-9, 'none is that close')
    assert run.keep_cheapest_within(0.01, 'kept')
    within = [e for e in run.history if e.endpoint_error < 0.01]
    assert run.converged and run.reason == 'kept'
    assert run.cost == min(e.cost for e in within) < criterion.value(feasible.theta)
    np.testing.assert_array_equal(run.theta, run.chosen.theta)
    assert run.endpoint_error == run.chosen.endpoint_error < 0.01


def test_predicted_path_violation_finds_an_interior_peak():
    """u_1 = 50 - 300 t^2 gives q_1 = q0 + 25 t^2 - 25 t^4, back at q0 at T = 1 but peaking
    at t = 1/sqrt(2) (between samples) at q0 + 6.25, beyond the upper limit: the excursion
    equals the closed form, and a dense sampling agrees."""
    setup = paper_setup()
    problem = setup.problem([2.0, 1.5])
    theta = np.zeros(setup.structure.dim)
    theta[0:3] = [50.0, 0.0, -300.0]
    peak = problem.q0[0] + 6.25 - problem.robot.upper[0]
    assert peak > 0
    assert predicted_path_violation(problem, theta) == pytest.approx(peak, rel=1e-9)
    assert problem.path_violation(theta, samples=20001) == pytest.approx(peak, rel=1e-6)
    assert predicted_path_violation(problem, THETA0) == 0.0


class LongerLinks:
    """The model arm with every link 2 % longer (planar, base at the origin: the tip at
    1.02 h(q)), its joints moving exactly as the model says: a kinematic error that the
    measured final joints cannot show."""

    def __init__(self, problem):
        self.execute = ModelExecutor(problem)

    def __call__(self, theta):
        measured = self.execute(theta)
        measured.endpoint = 1.02 * measured.endpoint
        return measured


def test_learn_optimal_corrects_by_the_measured_endpoint():
    setup = paper_setup()
    problem = setup.problem(TABLE2_GOALS[0])
    criterion = setup.criterion(problem)
    result = learn_optimal(problem, criterion, LongerLinks(problem), max_trials=10)
    assert result.converged and 1 < result.trials <= 5
    assert np.linalg.norm(1.02 * problem.robot.fk(problem.final_joints(result.theta))
                          - problem.goal) < 1e-4
