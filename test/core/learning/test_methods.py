"""The methods by name (core.learning.methods) against their algorithms composed by hand."""

import numpy as np
import pytest

from core_fixtures import THETA0, paper_setup
from paramlearn_ros.core.learning.methods import PathOutsideLimits, inside_limits, run_method
from paramlearn_ros.core.learning.paper import find_feasible, optimize_projection
from paramlearn_ros.core.learning.plain import learn_plain
from paramlearn_ros.core.learning.results import ModelExecutor

GOAL = (2.0, 1.5)


@pytest.fixture(scope='module')
def paper():
    setup = paper_setup()
    problem = setup.problem(GOAL)
    return problem, setup.criterion(problem)


def test_paper_is_feasibility_then_projection_in_one_result(paper):
    problem, criterion = paper
    feasible = find_feasible(problem, criterion, ModelExecutor(problem), THETA0, 'gradient',
                             1e-4)
    optimized = optimize_projection(problem, criterion, ModelExecutor(problem), feasible.theta,
                                    1e-4, measured=feasible.last)
    entries = []
    result = run_method('paper', problem, criterion, ModelExecutor(problem), theta_start=THETA0,
                        feasible_tolerance=1e-4, on_trial=entries.append)
    assert result.converged and optimized.converged
    np.testing.assert_array_equal(result.theta, optimized.theta)
    assert result.trials_in('learning') == feasible.trials
    assert result.trials_in('optimizing') == optimized.trials
    assert [e.endpoint_error for e in entries] == [e.endpoint_error for e in result.history]
    assert result.model_iterations == feasible.model_iterations + optimized.model_iterations


def test_a_projection_out_of_trials_keeps_the_cheapest_trial_within_tolerance(paper):
    problem, criterion = paper
    kept = run_method('paper', problem, criterion, ModelExecutor(problem), theta_start=THETA0,
                      tolerance=0.01, feasible_tolerance=1e-4, projection_trials=3)
    assert kept.converged and 'cheapest' in kept.reason
    within = [e for e in kept.history if e.endpoint_error < 0.01]
    assert kept.cost == min(e.cost for e in within)
    failed = run_method('paper', problem, criterion, ModelExecutor(problem),
                        theta_start=THETA0, tolerance=0.01, feasible_tolerance=1e-4,
                        projection_trials=3, keep_cheapest=False)
    assert not failed.converged


def test_plain_is_learn_plain(paper):
    problem, criterion = paper
    by_name = run_method('plain', problem, criterion, ModelExecutor(problem), max_trials=5)
    direct = learn_plain(problem, criterion, ModelExecutor(problem), max_trials=5)
    np.testing.assert_array_equal(by_name.theta, direct.theta)
    assert by_name.trials == direct.trials


def test_ours_needs_the_controller_settings_and_unknown_methods_are_refused(paper):
    problem, criterion = paper
    with pytest.raises(ValueError, match='settings'):
        run_method('ours', problem, criterion, ModelExecutor(problem))
    with pytest.raises(ValueError, match='one of'):
        run_method('gradient', problem, criterion, ModelExecutor(problem))


def test_the_limits_guard_refuses_a_path_outside_the_limits_before_it_is_sent(paper):
    problem, _ = paper
    executor = ModelExecutor(problem)
    guarded = inside_limits(problem, executor)
    guarded(problem.structure.check_theta(np.zeros(problem.structure.dim)))
    assert executor.count == 1
    with pytest.raises(PathOutsideLimits, match='joint limits'):
        guarded(np.full(problem.structure.dim, 1e3))
    assert executor.count == 1
