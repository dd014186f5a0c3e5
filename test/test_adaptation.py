"""Learning a robot that differs from its model (issue 4), on the paper's planar arm."""

import dataclasses

import numpy as np
import pytest

from core_fixtures import THETA0, paper_setup
from paramlearn_ros.adaptation import (
    ControllerSettings, SimulatedTrials, closed_loop_sensitivity, learn_adaptive,
    path_excursion, scenario_report, true_optimum)
from paramlearn_ros.identification import Identification
from paramlearn_ros.learning import ModelExecutor, find_feasible, learn_optimal
from paramlearn_ros.simulation import reference_from_theta, simulate
from paramlearn_ros.true_robot import load_scenarios

GOAL = (2.0, 1.5)


@pytest.fixture(scope='module')
def scenarios():
    return load_scenarios()


@pytest.fixture(scope='module')
def mild(scenarios):
    """(problem, criterion, settings, plant, nominal optimum) for GOAL under ``mild``."""
    setup = paper_setup()
    problem = setup.problem(GOAL)
    criterion = setup.criterion(problem)
    settings = ControllerSettings(setup.robot)
    plant = setup.robot.perturbed(**scenarios['mild'])
    nominal = learn_optimal(problem, criterion, ModelExecutor(problem)).theta
    return problem, criterion, settings, plant, nominal


def measured_error(problem, settings, plant, theta):
    """The endpoint error [m] of ``theta`` simulated directly, not through the learner."""
    run = simulate(settings.controller, plant, reference_from_theta(problem, theta, 0.01),
                   problem.q0, problem.qd0, settings.dt)
    return float(np.linalg.norm(run.endpoint - problem.goal))


def test_scenarios_file_gives_the_issue_perturbations(scenarios, tmp_path):
    assert scenarios['mild'] == {'mass_scale': 1.1, 'tip_payload': 0.2,
                                 'viscous_friction': 0.05}
    assert scenarios['severe'] == {'mass_scale': 1.2, 'tip_payload': 0.5,
                                   'viscous_friction': 0.3}
    bad = tmp_path / 'bad.yaml'
    bad.write_text('odd:\n  mass_scal: 1.1\n')
    with pytest.raises(ValueError, match='unknown keys'):
        load_scenarios(str(bad))


def test_settings_are_checked():
    robot = paper_setup().robot
    with pytest.raises(ValueError):
        ControllerSettings(robot, dt=0.0)
    with pytest.raises(ValueError):
        ControllerSettings(robot, kp=-1.0)
    with pytest.raises(ValueError):
        ControllerSettings('planar4')


def test_closed_loop_sensitivity_matches_central_differences(scenarios):
    setup = paper_setup()
    problem = setup.problem(GOAL)
    settings = ControllerSettings(setup.robot, dt=2e-3, kp=30.0, kd=8.0, period=0.02)
    plant = setup.robot.perturbed(**scenarios['severe'])
    theta = 0.5 * THETA0
    run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
    assert np.allclose(run.q_final, settings.run(problem, plant, theta).q_final)
    step = 1e-5
    reference = np.column_stack([
        (settings.run(problem, plant, theta + step * e).q_final
         - settings.run(problem, plant, theta - step * e).q_final) / (2 * step)
        for e in np.eye(len(theta))])
    assert np.max(np.abs(gain - reference)) < 1e-7 * np.max(np.abs(reference))


def test_identification_rows_reproduce_the_plant_torques(scenarios):
    robot = paper_setup().robot
    plant = robot.perturbed(**scenarios['severe'])
    identification = Identification(robot)
    truth = np.concatenate([plant.inertial_parameters(), plant.viscous_friction])
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, qdd = rng.normal(size=(3, robot.nq))
        rows = identification.rows(q, qd, qdd)
        assert np.allclose(rows @ truth, plant.inverse_dynamics(q, qd, qdd), atol=1e-10)


@pytest.mark.parametrize('record_every', [1, 10])
def test_identified_plant_predicts_held_out_torques(mild, record_every):
    problem, _, settings, plant, nominal = mild
    identification = Identification(settings.controller)
    identification.add(SimulatedTrials(problem, settings, plant, record_every)(nominal).record)
    identified = identification.model()
    held_out = settings.run(problem, plant, 1.5 * nominal + 0.3 * THETA0).record
    samples = zip(held_out.q[:-1], held_out.qd[:-1], held_out.qdd[:-1])
    truth = np.array([plant.inverse_dynamics(q, qd, qdd) for q, qd, qdd in samples])
    scale = np.max(np.abs(truth))

    def relative_error(model):
        predicted = np.array([model.inverse_dynamics(q, qd, qdd) for q, qd, qdd in
                              zip(held_out.q[:-1], held_out.qd[:-1], held_out.qdd[:-1])])
        return np.max(np.abs(predicted - truth)) / scale

    assert relative_error(settings.controller) > 0.05  # the mismatch is visible
    assert relative_error(identified) < 1e-5
    assert np.allclose(identified.viscous_friction, 0.05, atol=1e-4)


def test_unexcited_parameters_stay_nominal(mild):
    """The planar arm never excites the inertias about x and y: regularised, not dropped."""
    problem, _, settings, plant, nominal = mild
    identification = Identification(settings.controller)
    record = settings.run(problem, plant, nominal).record
    identification.add(record)
    inertial, _ = identification.estimate()
    excitation = sum(np.abs(identification.rows(q, qd, qdd)).sum(axis=0)
                     for q, qd, qdd in zip(record.q[:-1], record.qd[:-1], record.qdd[:-1]))
    untouched = np.flatnonzero(excitation[:len(inertial)] == 0.0)
    nominal_parameters = settings.controller.inertial_parameters()
    assert np.any(nominal_parameters[untouched] != 0.0)  # e.g. ixx: not pulled to zero
    assert np.allclose(inertial[untouched], nominal_parameters[untouched], atol=1e-12)
    assert not np.allclose(inertial, nominal_parameters, atol=1e-3)  # the rest moved


def test_learn_adaptive_beats_plain_learning_under_mild(mild):
    problem, criterion, settings, plant, nominal = mild
    result = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                            settings)
    plain = find_feasible(problem, criterion, SimulatedTrials(problem, settings, plant),
                          nominal, 'pinv', tolerance=1e-6, max_trials=30)
    assert result.converged and plain.converged
    assert measured_error(problem, settings, plant, result.theta) < 1e-3
    assert result.trials <= 4
    assert result.trials < plain.trials
    assert result.compute_s > 0 and result.model_iterations > 0
    theta, cost = true_optimum(problem, criterion, settings, plant, nominal, starts=0,
                               random_starts=0)
    assert theta is not None
    assert measured_error(problem, settings, plant, theta) < 1e-8
    assert result.cost <= 1.02 * cost
    assert plain.cost > 1.02 * cost  # plain learning does not find the optimum


def test_shared_identification_learns_the_next_goal_in_one_trial(mild):
    problem, criterion, settings, plant, _ = mild
    identification = Identification(settings.controller)
    first = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                           settings, identification=identification)
    other = problem.with_goal((1.5, 1.2))
    second = learn_adaptive(other, paper_setup().criterion(other),
                            SimulatedTrials(other, settings, plant), settings,
                            identification=identification)
    assert first.converged and second.converged
    assert first.trials > 1 and second.trials == 1
    assert measured_error(other, settings, plant, second.theta) < 1e-3


def test_a_trial_without_record_stops_learning(mild):
    problem, criterion, settings, plant, _ = mild
    execute = SimulatedTrials(problem, settings, plant)
    result = learn_adaptive(problem, criterion,
                            lambda theta: dataclasses.replace(execute(theta), record=None),
                            settings)
    assert not result.converged and result.trials == 1 and 'record' in result.reason


def test_path_excursion_against_direct_maximum(mild):
    problem, _, settings, plant, nominal = mild
    record = settings.run(problem, plant, nominal).record
    assert path_excursion(problem, record) == 0.0
    bias = np.array([0.0, 0.0, 0.0, 20.0])
    shifted = record.q[:, 3] + record.t / problem.structure.T * bias[3]
    assert np.isclose(path_excursion(problem, record, bias),
                      np.max(shifted) - problem.robot.upper[3])


def test_scenario_report_rows(scenarios):
    setup = paper_setup()
    settings = ControllerSettings(setup.robot)
    rows = scenario_report(setup, settings, [GOAL], {'mild': scenarios['mild']},
                           random_starts=8, with_optimum=False, record_every=10)
    assert len(rows) == 1
    row = rows[0]
    assert row['scenario'] == 'mild' and row['goal'] == list(GOAL)
    assert row['converged'] and row['endpoint_error'] < 1e-3
    assert row['trials'] < row['baseline_trials']
    assert row['limit_violations'] == 0
    assert row['nominal_cost'] < row['cost']
