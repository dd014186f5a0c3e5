"""Learning a robot that differs from its model, on the paper's planar arm."""

import copy
import dataclasses

import numpy as np
import pytest

from core_fixtures import THETA0, paper_setup
from paramlearn_ros.core.learning import memory as memory_module, ours
from paramlearn_ros.core.sim.closed_loop import (ControllerSettings, closed_loop_sensitivity,
                                                 path_excursion)
from paramlearn_ros.core.learning import closed_loop_planning
from paramlearn_ros.core.learning.closed_loop_planning import (COST_SETTLED, CRAWL_COST,
                                                               SimulatedTrials, plan_closed_loop)
from paramlearn_ros.core.learning.memory import RobotMemory, interpolate_offset
from paramlearn_ros.core.learning.ours import (_AimLearning, _local_plan, _plan_for_aim, _stalled,
                                               learn_adaptive)
from paramlearn_ros.core.evaluation.true_optima import scenario_report, true_optimum
from paramlearn_ros.core.identification.regression import Identification
from paramlearn_ros.core.identification.validation import Validation
from paramlearn_ros.core.learning.results import ModelExecutor, estimated_error, rms_error
from paramlearn_ros.core.learning.timing import PhaseTimes
from paramlearn_ros.core.learning.planning import learn_optimal, plan_optimal
from paramlearn_ros.core.learning.plain import learn_plain, plain_step
from paramlearn_ros.core.sim.simulation import reference_from_theta, simulate
from paramlearn_ros.core.sim.true_robot import TrueRobot, load_scenarios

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


@pytest.mark.parametrize('coulomb, velocity, lead, saturated, lag', [
    (0.0, 0.01, 0.0, False, 0.0), (0.5, 0.01, 0.0, False, 0.0), (0.5, 1e-3, 0.0, False, 0.0),
    (0.5, 1e-3, 0.01, False, 0.0), (0.5, 0.1, 0.01, True, 0.0), (0.0, 0.01, 0.0, False, 0.01)])
def test_closed_loop_sensitivity_matches_central_differences(scenarios, coulomb, velocity,
                                                             lead, saturated, lag):
    setup = paper_setup()
    problem = setup.problem(GOAL)
    settings = ControllerSettings(setup.robot, dt=2e-3, kp=30.0, kd=8.0, period=0.02)
    plant = setup.robot.perturbed(**scenarios['severe'])
    if coulomb:  # the plant's implicit Coulomb step (its law), differentiated
        plant = plant.perturbed(coulomb_friction=coulomb).with_friction(
            coulomb_velocity=velocity, coulomb_lead=lead, coulomb_saturated=saturated)
    if lag:  # the actuators' first-order lag, differentiated
        plant = TrueRobot(plant, {'torque_lag': lag})
    theta = 0.5 * THETA0
    run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
    assert np.allclose(run.q_final, settings.run(problem, plant, theta).q_final)
    step = 1e-5
    reference = np.column_stack([
        (settings.run(problem, plant, theta + step * e).q_final
         - settings.run(problem, plant, theta - step * e).q_final) / (2 * step)
        for e in np.eye(len(theta))])
    assert np.max(np.abs(gain - reference)) < 1e-7 * np.max(np.abs(reference))


def test_the_sensitivity_refuses_effects_it_does_not_model(mild):
    problem, _, settings, plant, nominal = mild
    with pytest.raises(ValueError, match='at most a torque lag'):
        closed_loop_sensitivity(problem, settings, TrueRobot(plant, {'torque_delay': 0.01}),
                                nominal)


@pytest.mark.slow
def test_ours_learns_a_lagging_robot_on_its_identified_lag(mild):
    """With a 10 ms actuator lag the identified plant is used (its continuous lag
    identified, the predictor simulating it as the true robot's step lag to 1 %): no
    fallback to the nominal model, 3 trials at most and fewer than plain endpoint learning
    on the same robot (3 against 14: the continuous-time model predicts the step-lagged
    arm's second trial to about 1.3 % of the first's 1.1 m miss)."""
    problem, criterion, settings, plant, _ = mild
    true_robot = TrueRobot(plant, {'torque_lag': 0.01})
    execute = SimulatedTrials(problem, settings, true_robot)
    memory = RobotMemory(settings)
    result = learn_adaptive(problem, criterion, execute, settings, memory=memory)
    plain = learn_plain(problem, criterion, SimulatedTrials(problem, settings, true_robot),
                        max_trials=30)
    assert result.converged and plain.converged, result.reason
    assert result.trials <= 3 and result.trials < plain.trials, (result.trials, plain.trials)
    assert 'not used' not in result.reason and memory.plant is not None
    predictor = memory.identification.predictor()
    assert predictor.scenario['torque_lag'] == pytest.approx(0.01, rel=0.01)
    assert np.linalg.norm(execute.true_endpoints[-1] - problem.goal) < 1e-4


@pytest.mark.slow
def test_learn_adaptive_beats_plain_learning_under_mild(mild):
    problem, criterion, settings, plant, nominal = mild
    result = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                            settings)
    plain = learn_plain(problem, criterion, SimulatedTrials(problem, settings, plant),
                        max_trials=30)
    assert result.converged and plain.converged
    assert measured_error(problem, settings, plant, result.theta) < 1e-4
    assert result.trials <= 2 < plain.trials
    assert np.allclose(plain.history[0].theta, nominal, atol=1e-6)  # from the model optimum
    assert result.compute_s > 0 and result.model_iterations > 0
    theta, cost = true_optimum(problem, criterion, settings, plant, nominal, starts=0,
                               random_starts=0)
    assert theta is not None
    assert measured_error(problem, settings, plant, theta) < 1e-8
    assert result.cost <= 1.02 * cost
    assert plain.cost > 1.02 * cost  # plain learning does not find the optimum


@pytest.mark.slow
def test_memory_carries_the_robot_to_new_and_revisited_goals(mild):
    problem, criterion, settings, plant, _ = mild
    memory = RobotMemory(settings)
    first = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                           settings, memory=memory)
    other = problem.with_goal((1.5, 1.2))
    second = learn_adaptive(other, criterion, SimulatedTrials(other, settings, plant),
                            settings, memory=memory, random_starts=8)
    again = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                           settings, memory=memory, random_starts=8)
    assert first.converged and second.converged and again.converged
    assert first.trials > 1 and second.trials == 1 and again.trials == 1
    assert memory.plant is not None and len(memory.learned) == 3
    assert measured_error(other, settings, plant, second.theta) < 1e-4
    assert np.array_equal(again.theta, first.theta)


def test_offsets_interpolate_an_affine_field_exactly():
    field = np.array([[0.02, -0.01], [0.005, 0.03]])
    points = np.array([(2.0, 1.5), (2.0, 1.0), (1.5, 1.2), (1.0, 1.5), (1.5, 1.8)])
    goal = np.array([1.7, 1.6])
    idw = interpolate_offset(points[:2], points[:2] @ field.T, goal)  # the weighted mean
    weights = 1 / np.sum((points[:2] - goal) ** 2, axis=1)  # eqns (11-13)
    assert np.allclose(idw, weights @ (points[:2] @ field.T) / weights.sum())
    offsets = points @ field.T
    assert np.allclose(interpolate_offset(points, offsets, goal), field @ goal, atol=1e-12)
    assert np.allclose(interpolate_offset(points, offsets, points[2]), offsets[2])


@pytest.mark.slow
def test_a_learned_goals_offset_is_that_of_the_current_predictor(mild):
    """The aim offset at a learned goal is where the predictor now expects its theta's tip
    less where the robot took it: the nominal model's before identification, the
    identified plant's after."""
    problem, criterion, settings, plant, _ = mild
    memory = RobotMemory(settings)
    result = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                            settings, memory=memory)
    learned = memory.learned[-1]
    assert memory.plant is not None
    np.testing.assert_allclose(memory.offset(problem.goal), memory.predict(
        problem, result.theta) - learned.reached, rtol=0, atol=1e-15)
    memory.reject_plant('a test')
    np.testing.assert_allclose(memory.offset(problem.goal), problem.endpoint(
        result.theta) - learned.reached, rtol=0, atol=1e-15)


class Glitch:
    """Executes on ``plant`` but reports trial ``glitch`` off by ``offset`` [m] (a sensor
    glitch, or a robot pushed): the error grows after a good step."""

    def __init__(self, execute, glitch, offset):
        self.execute, self.glitch, self.offset, self.count = execute, glitch, offset, 0

    def __call__(self, theta):
        self.count += 1
        measured = self.execute(theta)
        if self.count == self.glitch:
            measured = dataclasses.replace(measured, endpoint=measured.endpoint + self.offset)
        return measured


@pytest.mark.slow
def test_a_step_that_made_it_worse_falls_back_to_plain_learning(mild):
    problem, criterion, settings, _, _ = mild
    robot = settings.controller  # the true robot is the model: trial 2 would converge
    execute = Glitch(SimulatedTrials(problem, settings, robot.perturbed(mass_scale=1.05)), 2,
                     np.array([0.3, 0.0]))
    result = learn_adaptive(problem, criterion, execute, settings, max_trials=20)
    assert result.converged and 'plain endpoint learning from trial 1' in result.reason
    first = result.history[0]
    best = SimulatedTrials(problem, settings, robot.perturbed(mass_scale=1.05))(first.theta)
    assert np.allclose(result.history[2].theta, plain_step(problem, first.theta, best))


def test_stall_rules():
    assert _stalled([1e-2, 2e-2], 0.0).startswith('the step made the error worse')
    assert _stalled([1e-2, 2e-2], 0.02) == ''  # within the noise margin
    assert _stalled([1e-2, 5e-3, 1e-2], 0.0).startswith('the step made')
    assert 'did not decrease over two trials' in _stalled([1e-2, 9e-3, 8e-3], 0.0)
    assert _stalled([1e-2, 9e-3, 8e-3], 4e-3) == ''
    assert _stalled([1e-2, 5e-3, 1e-3], 0.0) == ''


class GarbageIdentification(Identification):
    """An identification whose validation lets a garbage plant through (negative masses)."""

    def validated_model(self, settings, trials):
        garbage = settings.controller.with_inertial_parameters(
            -10.0 * settings.controller.inertial_parameters())
        return Validation(garbage, '', 0.0, 1.0)


def test_a_garbage_identification_never_crashes(mild):
    problem, criterion, settings, plant, _ = mild
    memory = RobotMemory(settings, GarbageIdentification(settings.controller))
    result = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                            settings, memory=memory, max_trials=30)
    assert result.converged, result.reason
    assert measured_error(problem, settings, plant, result.theta) < 1e-4


class NoisySensor:
    """Trials of ``execute`` whose tip is at ``scale`` times the reported endpoint (for the
    planar arm with its base at the origin: every link ``scale`` times longer), measured
    with noise ``sigma`` [m] per axis. Keeps the true endpoints."""

    def __init__(self, execute, sigma, scale=1.0, seed=4):
        self.execute, self.sigma, self.scale = execute, sigma, scale
        self.rng, self.true_endpoints = np.random.default_rng(seed), []

    def __call__(self, theta):
        measured = self.execute(theta)
        self.true_endpoints.append(self.scale * measured.endpoint)
        noisy = self.true_endpoints[-1] + self.rng.normal(0.0, self.sigma, 2)
        return dataclasses.replace(measured, endpoint=noisy)


def KinematicError(problem, settings, sigma, seed=4):
    """A true robot unlike its model: Coulomb friction in the plant, every link 2 % longer,
    and an endpoint sensor with noise ``sigma`` [m] per axis."""
    return NoisySensor(SimulatedTrials(problem, settings,
                                       settings.controller.perturbed(coulomb_friction=0.5)),
                       sigma, 1.02, seed)


@pytest.mark.slow
@pytest.mark.parametrize('sigma, bound', [(0.0, 1e-4), (1e-4, 3e-4)])
def test_ours_converges_with_coulomb_link_scale_and_noise(mild, sigma, bound):
    problem, criterion, settings, _, _ = mild
    execute = KinematicError(problem, settings, sigma)
    result = learn_adaptive(problem, criterion, execute, settings, endpoint_noise=sigma,
                            max_trials=30)
    assert result.converged, result.reason
    assert np.linalg.norm(execute.true_endpoints[-1] - problem.goal) < bound
    assert result.trials <= (3 if sigma == 0 else 8)


def test_plain_learning_converges_on_the_kinematic_error(mild):
    problem, criterion, settings, _, _ = mild
    execute = KinematicError(problem, settings, 0.0)
    result = learn_plain(problem, criterion, execute, max_trials=30)
    assert result.converged and result.trials > 1
    assert np.linalg.norm(execute.true_endpoints[-1] - problem.goal) < 1e-4
    for before, after in zip(result.history, result.history[1:]):  # eqn (23) on each trial
        trial = execute.execute(before.theta)
        trial = dataclasses.replace(trial, endpoint=before.endpoint)
        assert np.allclose(after.theta, plain_step(problem, before.theta, trial))


def test_estimated_error_removes_the_noise_floor():
    assert estimated_error([3e-4, 4e-4]) == pytest.approx(5e-4)
    assert estimated_error([3e-4, 4e-4], 1e-4) == pytest.approx(np.sqrt(25e-8 - 2e-8))
    assert estimated_error([3e-4, 4e-4], 1e-4, 4) == pytest.approx(np.sqrt(25e-8 - 0.5e-8))
    assert estimated_error([1e-4, 0.0], 1e-4) == 0.0


def test_rms_error_is_the_mean_square_error_given_the_measurements():
    assert rms_error([3e-4, 4e-4]) == pytest.approx(5e-4)
    assert rms_error([3e-4, 4e-4], 1e-4, 4) == pytest.approx(np.sqrt(25e-8 + 0.5e-8))
    # Monte Carlo: true deviations d drawn around 0, each measured k times; among the
    # samples whose mean lands near m, the mean |d|^2 is rms_error(m)^2 (flat prior on d)
    rng = np.random.default_rng(1)
    sigma, k = 1e-4, 3
    d = rng.uniform(-1e-3, 1e-3, (400000, 2))
    mean = d + rng.normal(0.0, sigma / np.sqrt(k), d.shape)
    near = np.linalg.norm(mean - (5e-5, 0.0), axis=1) < 1e-5
    assert np.sqrt(np.mean(np.sum(d[near] ** 2, axis=1))) == pytest.approx(
        rms_error([5e-5, 0.0], sigma, k), rel=0.03)


@pytest.mark.slow
@pytest.mark.parametrize('sigma, least', [(1e-5, 1), (1e-4, 3)])
def test_ours_stops_only_when_the_measurements_show_the_tolerance(mild, sigma, least):
    """The robot is its model, so trial 1 lands on the goal; with sensor sigma equal to the
    tolerance one measurement cannot show that (the mean square error given it is above
    the tolerance until 3 trials are averaged); a 10x better sensor can."""
    problem, criterion, settings, _, _ = mild
    execute = NoisySensor(SimulatedTrials(problem, settings, settings.controller), sigma)
    result = learn_adaptive(problem, criterion, execute, settings, endpoint_noise=sigma,
                            max_trials=12)
    assert result.converged, result.reason
    assert result.trials >= least and (sigma > 1e-5 or result.trials == 1)
    assert np.linalg.norm(execute.true_endpoints[-1] - problem.goal) < 1e-4


class LinearMemory:
    """A predictor that expects theta (a 2-vector) itself as the endpoint [m]."""

    def predict(self, problem, theta):
        return np.asarray(theta, float)


def test_noisy_trials_are_averaged_through_the_secant_model():
    """Trials of F(a) = c + B a at aims within the noise step: moved to the last aim by B,
    their mean is F of the last aim (the residual F(a) - a is not constant)."""
    B, c = np.array([[0.9, 0.05], [0.0, 1.1]]), np.array([0.01, -0.02])
    aims = _AimLearning(np.zeros(2), 1e-4, 4e-3)
    aims.B = B
    for aim in ([1e-3, 0.0], [2e-4, 1e-3], [5e-4, 5e-4]):
        aims.add(aim, c + B @ aim)
    aim, estimate, count = aims.estimate(LinearMemory(), None)
    assert count == 3 and np.allclose(aim, [5e-4, 5e-4])
    assert np.allclose(estimate, c + B @ aim, rtol=0, atol=1e-15)


def test_a_plant_step_the_nominal_predicted_better_hands_the_goal_to_plain(mild):
    """_AimLearning.judge: a model step whose measured endpoint change the nominal's
    H dtheta predicts to 0.1 mm where the step missed the goal by 5 mm hands the goal to
    plain's step; one that missed by less than the nominal's miss (plus the noise step)
    keeps the plant. An ordinary step of plain is never judged."""
    problem, _, _, _, nominal = mild
    q_final = problem.final_joints(nominal)
    step = 1e-3 * np.arange(1.0, 1.0 + problem.structure.dim)
    change = problem.sensitivity(q_final) @ step  # the nominal's linear prediction
    start = problem.goal + np.array([0.02, -0.01])

    def judged(miss, kind='model', noise_step=1e-3):
        aims = _AimLearning(problem.goal, 0.0, noise_step)
        aims.add(nominal, start)
        aims.planned(kind, nominal, q_final)
        aims.add(nominal + step, start + change + np.array([1e-4, 0.0]))
        estimate = problem.goal + np.array([miss, 0.0])
        aims.judge(problem, estimate, estimate - change - np.array([1e-4, 0.0]))
        return aims.handed_to_plain

    assert 'missed by 0.005 m' in judged(5e-3)
    assert judged(5e-4) == ''  # within the nominal's 0.1 mm and the 1 mm noise step
    assert judged(5e-3, kind='plain') == ''


def test_a_re_plans_posture_risk_and_the_miss_a_model_step_is_expected_to_leave(mild):
    """_posture_risk: the plant's residual times the plan's change of the final joints
    [rad] (0 for the same theta); _AimLearning.expected_miss: the plant's residual before a
    model step was measured, then that step's measured reduction times the error (a step
    of plain's measures nothing)."""
    problem, _, _, _, nominal = mild
    moved = nominal + 0.05 * np.arange(1.0, 1.0 + problem.structure.dim)
    posture = np.linalg.norm(problem.final_joints(moved) - problem.final_joints(nominal))
    assert posture > 0.01
    assert ours._posture_risk(problem, nominal, moved, 2e-3) == pytest.approx(2e-3 * posture)
    assert ours._posture_risk(problem, nominal, nominal, 2e-3) == 0.0
    q_final = problem.final_joints(nominal)
    aims = _AimLearning(problem.goal, 0.0, 0.0)
    assert aims.expected_miss(0.05, 3e-3) == 3e-3
    aims.planned('plain', nominal, q_final)
    aims.stepped(0.01, 0.05)
    assert aims.expected_miss(0.05, 3e-3) == 3e-3
    aims.planned('model', nominal, q_final)
    aims.stepped(0.01, 0.05)
    assert aims.expected_miss(0.02, 3e-3) == pytest.approx(0.2 * 0.02)


@pytest.mark.slow
def test_a_cycling_plan_on_coulomb_friction_is_back_tracked(mild):
    """On Coulomb friction, full Newton steps of the closed-loop plan cycle 1.2 cm from the
    goal (1.5, 1.2); back-tracked, the plan is within 1e-4 m of it."""
    _, _, settings, _, _ = mild
    problem = paper_setup().problem((1.5, 1.2))
    criterion = paper_setup().criterion(problem)
    plant = settings.controller.perturbed(coulomb_friction=0.5)
    nominal = learn_optimal(problem, criterion, ModelExecutor(problem)).theta
    theta, _, reason = plan_closed_loop(problem, criterion, settings, plant, nominal,
                                        [problem.final_joints(nominal)], accept_error=1e-4)
    assert theta is not None, reason
    assert measured_error(problem, settings, plant, theta) < 1e-4


@pytest.mark.slow
def test_a_plan_whose_re_plans_wander_corrects_its_miss_once_its_cost_is_settled():
    """On Coulomb friction at (1.5, 1.8) the re-plans on each linearisation move along the
    goal's manifold and still miss by 2e-5 m after 20 of them; once the re-plans' changes
    of J_c contract to within COST_SETTLED, the miss alone is corrected: the prediction
    meets the goal to the endpoint tolerance, in fewer simulations, at a J_c within 0.1 %
    (the learned tasks' bar against the global optimum) of the re-plans' own fixed point
    (a strict cost tolerance, 60 iterations)."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.8))
    criterion = setup.criterion(problem)
    settings = ControllerSettings(setup.robot)
    plant = setup.robot.perturbed(coulomb_friction=0.5)
    nominal = learn_optimal(problem, criterion, ModelExecutor(problem)).theta
    plans = {}
    for name, cost_tolerance, iterations in (('settled', None, 20), ('strict', 1e-6, 60)):
        timings = PhaseTimes()
        theta, _, reason = plan_closed_loop(problem, criterion, settings, plant, nominal,
                                            [problem.final_joints(nominal)],
                                            cost_tolerance=cost_tolerance,
                                            max_iterations=iterations, timings=timings)
        assert theta is not None, reason  # no accept_error: within the endpoint tolerance
        assert measured_error(problem, settings, plant, theta) < 1e-6
        plans[name] = (criterion.value(theta),
                       timings.calls['sensitivity'] + timings.calls['prediction'])
    (settled, runs), (strict, strict_runs) = plans['settled'], plans['strict']
    assert abs(settled - strict) <= 1e-3 * strict and runs < strict_runs


class _CurvedLoop:
    """A closed loop q_T(theta) = eqn 18 + ``curvature`` |theta - start|^2 w [rad] and its
    exact linearisation: from ``start``, a point on the goal's manifold away from the J_c
    optimum, each re-plan heads for the optimum and misses by the curvature of its step,
    and is cut to a sixteenth of it (a crawl along the manifold)."""

    def __init__(self, problem, start, curvature):
        self.start, self.curvature, self.runs = start, curvature, 0
        self.w = np.zeros(problem.robot.nq)
        self.w[-2:] = 1.0, -1.0
        self.record = dataclasses.make_dataclass('Record', ['t', 'q'])(
            np.array([0.0, problem.structure.T]), np.tile(problem.q0, (2, 1)))

    def run(self, problem, settings, plant, theta):
        self.runs += 1
        away = theta - self.start
        return dataclasses.make_dataclass('Run', ['q_final', 'record'])(
            problem.final_joints(theta) + self.curvature * (away @ away) * self.w,
            self.record)

    def sensitivity(self, problem, settings, plant, theta, run=None):
        gain = problem.structure.endpoint_matrix + 2.0 * self.curvature * np.outer(
            self.w, theta - self.start)
        return run or self.run(problem, settings, plant, theta), gain


def test_a_crawling_plan_is_abandoned_once_it_cannot_get_below_the_cost_asked(monkeypatch):
    """plan_closed_loop with ``worth_below``: after two re-plans in a row cut to a sixteenth
    of their step, a crawl heading (the last re-plan's J_c, less its change from the one
    before for each re-plan the iterations left allow) at or above that J_c ends with no
    plan and says why, in 10 simulations after the start where it took 20; a bound below
    which the crawl may still get changes nothing."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    criterion = setup.criterion(problem)
    optimum = learn_optimal(problem, criterion, ModelExecutor(problem)).theta
    gain = problem.robot.jacobian(problem.final_joints(optimum)) @ \
        problem.structure.endpoint_matrix
    start = optimum + np.linalg.svd(gain)[2][-1]  # along the goal's manifold, to first order
    loop = _CurvedLoop(problem, start, 0.05)
    monkeypatch.setattr(closed_loop_planning, 'closed_loop_run', loop.run)
    monkeypatch.setattr(closed_loop_planning, 'closed_loop_sensitivity', loop.sensitivity)
    monkeypatch.setattr(closed_loop_planning, 'path_excursion', lambda *arguments: 0.0)
    replans = []
    monkeypatch.setattr(closed_loop_planning, 'plan_optimal', lambda *arguments, **options: (
        replans.append(plan_optimal(*arguments, **options)) or replans[-1]))

    def plan(worth_below):
        loop.runs, replans[:] = 0, []
        theta, _, reason = plan_closed_loop(problem, criterion, None, None, start,
                                            [problem.final_joints(start)], accept_error=1e-2,
                                            worth_below=worth_below)
        return theta, reason, loop.runs, [criterion.value(r[0]) for r in replans]

    crawled, _, runs, _ = plan(None)
    assert crawled is not None and runs == 21  # the start and 20 iterations
    abandoned, reason, fewer, targets = plan(0.0)
    assert abandoned is None and 'crawls' in reason, reason
    assert fewer == 1 + 2 * CRAWL_COST  # the start, two re-plans and their cuts
    heading = targets[1] - 2 * (targets[0] - targets[1])  # two re-plans left
    assert 0.0 < targets[0] - targets[1] < 0.1 * targets[1]
    for worth_below in (np.inf, heading + 1e-6 * abs(heading)):  # it may get below those
        kept, _, same, _ = plan(worth_below)
        assert np.array_equal(kept, crawled) and same == runs
    assert plan(heading - 1e-6 * abs(heading))[0] is None


def test_a_trial_without_record_is_learned_on_the_nominal_model(mild):
    problem, criterion, settings, plant, _ = mild
    execute = SimulatedTrials(problem, settings, plant)
    result = learn_adaptive(problem, criterion,
                            lambda theta: dataclasses.replace(execute(theta), record=None),
                            settings, max_trials=30)
    assert result.converged and 'no trajectory record' in result.reason
    with pytest.raises(ValueError):
        learn_adaptive(problem, criterion, execute, settings, endpoint_noise=-1.0)


def test_path_excursion_against_direct_maximum(mild):
    problem, _, settings, plant, nominal = mild
    record = settings.run(problem, plant, nominal).record
    assert path_excursion(problem, record) == 0.0
    bias = np.array([0.0, 0.0, 0.0, 20.0])
    shifted = record.q[:, 3] + record.t / problem.structure.T * bias[3]
    assert np.isclose(path_excursion(problem, record, bias),
                      np.max(shifted) - problem.robot.upper[3])


@pytest.mark.slow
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


@pytest.mark.slow
def test_new_goals_on_coulomb_friction_reuse_the_identified_robot(mild):
    """Goals learned in turn on a robot with Coulomb friction: each new one starts from the
    identified plant and the theta of its nearest learned goal, and the plant is kept
    when its closed-loop plan does not converge (before: 5, 5 and 6 trials, the plant
    dropped for the nominal model). Each new goal takes at most 2 trials and fewer than
    plain endpoint learning from the nominal optimum (2, 1, 2, 2 against 4, 7, 5, 10: the
    new goals' first trials 1e-6 to 3e-4 m off, the tolerance 1e-4 m)."""
    _, _, settings, _, _ = mild
    setup = paper_setup()
    plant = settings.controller.perturbed(coulomb_friction=0.5)
    memory, trials = RobotMemory(settings), []
    for goal in [(2.0, 1.5), (1.5, 1.2), (1.5, 1.8), (1.3, 1.4)]:
        problem = setup.problem(goal)
        execute = SimulatedTrials(problem, settings, plant, record_every=10)
        result = learn_adaptive(problem, setup.criterion(problem), execute, settings,
                                memory=memory, random_starts=8)
        assert result.converged, result.reason
        assert np.linalg.norm(execute.true_endpoints[-1] - problem.goal) < 1e-4
        plain = learn_plain(problem, setup.criterion(problem),
                            SimulatedTrials(problem, settings, plant, record_every=10),
                            random_starts=8, max_trials=30)
        trials.append((result.trials, plain.trials))
    assert all(ours <= 2 and ours < plain for ours, plain in trials[1:]), trials
    assert trials[1][0] == 1, trials
    assert memory.plant is not None, memory.note
    assert np.array_equal(memory.nearest_theta((1.45, 1.25)), memory.learned[1].theta)


@pytest.mark.slow
def test_a_replayed_theta_identifies_the_plant_only_when_its_first_trial_misses(mild):
    """A revisit converging on its replayed theta runs no identification before or after
    its trial; one that misses learns exactly as with the plant identified first."""
    problem, criterion, settings, plant, _ = mild
    other = problem.with_goal((1.5, 1.2))

    def taught():
        memory = RobotMemory(settings)
        first = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                               settings, memory=memory)
        learn_adaptive(other, criterion, SimulatedTrials(other, settings, plant), settings,
                       memory=memory, random_starts=8)
        return memory, first.theta
    memory, learned = taught()
    assert memory.pending  # the last trials are not identified yet
    identified = []
    validated_model = memory.identification.validated_model
    memory.identification.validated_model = lambda *a: identified.append(a) or validated_model(*a)

    def replay(theta, memory):
        return learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                              settings, theta_start=theta, knowledge=[theta], random_starts=0,
                              start_learned=True, memory=memory)
    again = replay(learned, memory)
    assert again.converged and again.trials == 1 and np.array_equal(again.theta, learned)
    assert identified == []
    missed = learned + 0.02
    reference, _ = taught()
    reference.refresh()  # what learn_adaptive did first before
    expected = replay(missed, reference)
    memory, _ = taught()
    result = replay(missed, memory)
    assert expected.trials > 1 and result.trials == expected.trials
    for entry, reference_entry in zip(result.history, expected.history):
        np.testing.assert_array_equal(entry.theta, reference_entry.theta)


@pytest.mark.slow
def test_a_warm_start_with_random_seeds_finds_the_cold_optimum_on_a_robot_unlike_its_model(
        scenarios):
    """A neighbour's theta learned on ``severe`` seeds, on the model, a local optimum of J_c
    for the next goal that need not be the cold one ((2.0, 1.0) after (2.0, 1.5): SLSQP's
    basin from it, before the reduced problem's Newton solver, cost 69.2 against 29.53
    cold), and none cheaper than the cold one beyond the closed-loop plan's COST_SETTLED;
    with a few random seeds (the learner's ``warm_random_starts``) the warm goal costs
    what it costs learned cold."""
    setup = paper_setup()
    settings = ControllerSettings(setup.robot)
    true_robot = TrueRobot.from_scenario(setup.robot, scenarios['severe'])

    def learn(goal, memory, **start):
        problem = setup.problem(goal)
        return learn_adaptive(problem, setup.criterion(problem),
                              SimulatedTrials(problem, settings, true_robot), settings,
                              memory=memory, **start)

    memory = RobotMemory(settings)
    first = learn(GOAL, memory, theta_start=THETA0, random_starts=32)
    cold = learn((2.0, 1.0), RobotMemory(settings), theta_start=THETA0, random_starts=32)
    only = learn((2.0, 1.0), copy.deepcopy(memory), theta_start=first.theta,
                 knowledge=[first.theta], random_starts=0)
    warm = learn((2.0, 1.0), memory, theta_start=first.theta, knowledge=[first.theta],
                 random_starts=4)
    assert first.converged and cold.converged and warm.converged
    assert only.converged and only.cost > cold.cost * (1 - COST_SETTLED)
    assert warm.cost == pytest.approx(cold.cost, rel=1e-3)


@pytest.mark.slow
def test_a_robot_with_rotor_inertia_is_learned_in_two_trials(mild):
    """The drives' armature is identified with the links: on a plant that has it (beside
    mild's masses, payload and friction), trial 2 reaches the goal."""
    problem, criterion, settings, plant, _ = mild
    plant = plant.with_inertial_parameters(plant.inertial_parameters(),
                                           armature=[0.0, 0.05, 0.02, 0.01])
    execute = SimulatedTrials(problem, settings, plant, record_every=10)
    memory = RobotMemory(settings)
    result = learn_adaptive(problem, criterion, execute, settings, memory=memory)
    assert result.converged and result.trials == 2, result.reason
    assert np.allclose(memory.plant.model.armature[1:], [0.05, 0.02, 0.01], rtol=1e-2)
    assert np.linalg.norm(execute.true_endpoints[-1] - problem.goal) < 1e-4


@pytest.mark.slow
def test_the_local_plan_reaches_the_aim_on_the_plant_with_the_least_change(mild):
    """_local_plan: Gauss-Newton steps on the identified closed loop end where it predicts
    the aim, nearer the trial's theta than the J_c re-plan for the same aim in the metric of
    J_c's local quadratic model."""
    problem, criterion, settings, _, nominal = mild
    memory = RobotMemory(settings)
    true_robot = TrueRobot.from_scenario(settings.controller, {'engine': 'mujoco',
                                                               'armature': 0.01})
    execute = SimulatedTrials(problem, settings, true_robot, record_every=10)
    memory.observe(problem, execute(nominal))
    assert memory.plant is not None, memory.note
    aim = problem.goal + np.array([2e-3, -1e-3])
    local, iterations = _local_plan(problem, criterion, memory, nominal, aim, 1e-4)
    assert local is not None and iterations >= 2
    assert np.linalg.norm(memory.predict(problem, local) - aim) < 1e-6
    planned, _, reason = _plan_for_aim(problem, criterion, memory, aim, nominal,
                                       [problem.final_joints(nominal)], 1e-4)
    assert planned is not None, reason
    weight = criterion.quadratic_weight(nominal)
    local_change, planned_change = local - nominal, planned - nominal
    assert local_change @ weight @ local_change < planned_change @ weight @ planned_change


@pytest.mark.slow
def test_a_failing_local_plan_leaves_the_re_plan(mild, monkeypatch):
    """A numerical failure of the local plan is a reason, and the J_c re-plan still runs."""
    problem, criterion, settings, plant, _ = mild

    def failing(*args, **kwargs):
        raise np.linalg.LinAlgError('SVD did not converge')
    monkeypatch.setattr(ours, '_local_plan', failing)
    result = learn_adaptive(problem, criterion, SimulatedTrials(problem, settings, plant),
                            settings)
    assert result.converged and result.trials == 2, result.reason
    assert [entry.phase for entry in result.history] == ['learning', 'optimizing']


def _lagging_memory(setup, settings, goals):
    """A memory of a 10 ms lagging planar4 and the true robot, taught ``goals`` in turn."""
    true_robot = TrueRobot(setup.robot, {'torque_lag': 0.01})
    memory = RobotMemory(settings)
    for goal in goals:
        problem = setup.problem(goal)
        learn_adaptive(problem, setup.criterion(problem), SimulatedTrials(
            problem, settings, true_robot, 10), settings, memory=memory)
    return memory, true_robot


@pytest.mark.slow
def test_a_saved_robot_memory_is_the_same_memory_after_a_restart(tmp_path, monkeypatch):
    """save then load: the identified plant (lag included, identified from all the data),
    the learned goals and their aim offsets come back, and a new goal is learned exactly as
    by the memory never saved (the same trials and endpoints to 1e-12 m), in one trial
    where plain endpoint learning on the same robot takes more; a save that fails half-way
    leaves the previous file whole and no stray file."""
    setup = paper_setup()
    settings = ControllerSettings(setup.robot)
    memory, true_robot = _lagging_memory(setup, settings, [(2.0, 1.5), (1.5, 1.2), (1.0, 1.5)])
    path = tmp_path / 'robot' / 'memory.npz'
    memory.save(path)
    loaded = RobotMemory.load(path, settings, setup.problem(GOAL))
    memory.refresh()  # the loaded memory is identified from all the data saved
    assert loaded.identification.estimate().torque_lag == pytest.approx(
        memory.identification.estimate().torque_lag, abs=1e-12)
    assert loaded.plant is not None and len(loaded.learned) == 3
    np.testing.assert_array_equal(loaded.learned_theta((1.5, 1.2)),
                                  memory.learned_theta((1.5, 1.2)))
    goal = (1.3, 1.4)
    np.testing.assert_allclose(loaded.offset(goal), memory.offset(goal), rtol=0, atol=1e-12)
    results = []
    for kept in (memory, loaded):
        problem = setup.problem(goal)
        execute = SimulatedTrials(problem, settings, true_robot, 10)
        result = learn_adaptive(problem, setup.criterion(problem), execute, settings,
                                memory=kept)
        results.append((result.trials, execute.true_endpoints[-1]))
    plain = learn_plain(problem, setup.criterion(problem),
                        SimulatedTrials(problem, settings, true_robot, 10), max_trials=30)
    assert results[0][0] == results[1][0] == 1 < plain.trials, (results, plain.trials)
    np.testing.assert_allclose(results[0][1], results[1][1], rtol=0, atol=1e-12)

    def broken(stream, **arrays):
        stream.write(b'PK half a file')
        raise OSError('disk full')

    monkeypatch.setattr(memory_module.np, 'savez', broken)
    with pytest.raises(OSError, match='disk full'):
        loaded.save(path)
    monkeypatch.undo()
    assert len(RobotMemory.load(path, settings, setup.problem(GOAL)).learned) == 3
    assert [p.name for p in path.parent.iterdir()] == ['memory.npz']


@pytest.mark.slow
def test_a_memory_of_another_controller_or_a_damaged_file_is_refused(tmp_path):
    setup = paper_setup()
    settings = ControllerSettings(setup.robot)
    memory, _ = _lagging_memory(setup, settings, [(2.0, 1.5)])
    path = tmp_path / 'memory.npz'
    memory.save(path)
    with pytest.raises(ValueError, match='another robot or controller'):
        RobotMemory.load(path, ControllerSettings(setup.robot, kp=100.0, kd=20.0),
                         setup.problem(GOAL))
    other = setup.robot.perturbed(1.1)
    with pytest.raises(ValueError, match='another robot or controller'):
        RobotMemory.load(path, ControllerSettings(other), setup.problem(GOAL))
    with pytest.raises(ValueError, match='another task class'):
        RobotMemory.load(path, settings, dataclasses.replace(
            setup.problem(GOAL), q0=setup.problem(GOAL).q0 + 0.1))
    damaged = tmp_path / 'damaged.npz'
    damaged.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(ValueError, match='not a robot memory'):
        RobotMemory.load(damaged, settings, setup.problem(GOAL))
