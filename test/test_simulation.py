"""Computed-torque simulation of a trial (eqns 2 and 16) and its reference trajectory."""

import numpy as np
import pytest

from core_fixtures import THETA0, paper_setup
from paramlearn_ros.basis import Structure
from paramlearn_ros.problem import PointToPoint
from paramlearn_ros.robot import RobotModel
from paramlearn_ros.simulation import Reference, reference_from_theta, simulate

GOAL = np.array([2.0, 1.5])


def paper_trial(plant=None, **options):
    setup = paper_setup()
    problem = setup.problem(GOAL)
    reference = reference_from_theta(problem, THETA0, 0.01)
    result = simulate(setup.robot, plant or setup.robot, reference, problem.q0, problem.qd0,
                      **options)
    return problem, result


def plant_copy():
    """A plant identical to the model, with its own limits to edit."""
    robot = paper_setup().robot
    return RobotModel(robot.model, robot.tip_frame, robot.task_axes)


def test_matched_plant_reproduces_the_model_endpoint():
    problem, result = paper_trial()
    assert np.linalg.norm(result.endpoint - problem.endpoint(THETA0)) < 1e-5
    np.testing.assert_allclose(result.q_final, problem.final_joints(THETA0), atol=1e-5)
    _, qd, _ = problem.trajectory(THETA0, [1.0])
    np.testing.assert_allclose(result.qd_final, qd[0], atol=1e-5)
    assert result.limit_violations == []


def test_matched_plant_on_another_structure_time_and_step():
    setup = paper_setup()
    structure = Structure('legendre', 4, 1.3, 4)
    problem = PointToPoint(setup.robot, structure, setup.q0, [0.2, -0.1, 0.0, 0.3], GOAL)
    theta = np.random.default_rng(51).normal(scale=0.8, size=16)
    reference = reference_from_theta(problem, theta, 0.005)
    result = simulate(setup.robot, setup.robot, reference, problem.q0, problem.qd0, dt=2e-3)
    assert np.linalg.norm(result.endpoint - problem.endpoint(theta)) < 1e-5
    assert result.record.t[-1] == pytest.approx(1.3)


def test_reference_from_theta_samples_the_model_trajectory():
    problem = paper_setup().problem(GOAL)
    reference = reference_from_theta(problem, THETA0, 0.1)
    np.testing.assert_allclose(reference.t, np.linspace(0, 1, 11))
    q, qd, qdd = problem.trajectory(THETA0, reference.t)
    np.testing.assert_array_equal(reference.q, q)
    np.testing.assert_array_equal(reference.qd, qd)
    np.testing.assert_array_equal(reference.qdd, qdd)
    assert reference.duration == 1.0


def test_hermite_sampling_is_exact_for_a_cubic():
    rng = np.random.default_rng(52)
    a, b, c, d = rng.normal(size=(4, 3))
    knots = np.array([0.0, 0.13, 0.4, 0.41, 0.9, 1.2])

    def cubic(t):
        t = t[:, None]
        return a + b * t + c * t ** 2 + d * t ** 3, b + 2 * c * t + 3 * d * t ** 2

    q, qd = cubic(knots)
    reference = Reference(knots, q, qd, np.zeros_like(q))
    times = rng.uniform(0, 1.2, 50)
    sampled_q, sampled_qd = reference.sample(times)
    expected_q, expected_qd = cubic(times)
    np.testing.assert_allclose(sampled_q, expected_q, atol=1e-12)
    np.testing.assert_allclose(sampled_qd, expected_qd, atol=1e-11)
    # held at the ends
    before, _ = reference.sample([-1.0])
    after, _ = reference.sample([5.0])
    np.testing.assert_allclose(before[0], q[0])
    np.testing.assert_allclose(after[0], q[-1])


@pytest.mark.parametrize('t,q,qd,qdd', [
    ([0.0, 0.5, 0.5], np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2))),
    ([0.0, 0.6, 0.5], np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 2))),
    ([-0.1, 0.5], np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2))),
    ([0.0], np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2))),
    ([0.0, np.nan], np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 2))),
    ([0.0, 1.0], [[0.0, 0.0], [np.nan, 0.0]], np.zeros((2, 2)), np.zeros((2, 2))),
    ([0.0, 1.0], np.zeros((2, 2)), np.zeros((2, 3)), np.zeros((2, 2))),
    ([0.0, 1.0], np.zeros((3, 2)), np.zeros((2, 2)), np.zeros((2, 2))),
    ([0.0, 1.0], np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2))),
])
def test_reference_rejects_bad_trajectories(t, q, qd, qdd):
    with pytest.raises(ValueError):
        Reference(t, q, qd, qdd)


def test_heavier_plant_undershoots_and_feedback_helps():
    robot = paper_setup().robot
    heavy = robot.perturbed(mass_scale=1.5)
    problem, open_loop = paper_trial(heavy)
    travelled = (open_loop.q_final - problem.q0) / (problem.final_joints(THETA0) - problem.q0)
    assert np.all((travelled > 0.5) & (travelled < 0.9))
    _, closed_loop = paper_trial(heavy, kp=400.0, kd=40.0)
    model_endpoint = problem.endpoint(THETA0)
    assert (np.linalg.norm(closed_loop.endpoint - model_endpoint)
            < 0.1 * np.linalg.norm(open_loop.endpoint - model_endpoint))


def test_unmodelled_friction_slows_the_arm():
    problem, result = paper_trial(paper_setup().robot.perturbed(viscous_friction=0.5))
    assert np.all(np.abs(result.q_final - problem.q0)
                  < np.abs(problem.final_joints(THETA0) - problem.q0))


def test_coulomb_friction_misleads_the_arm_unless_the_controller_knows_it():
    rubbing = paper_setup().robot.perturbed(coulomb_friction=0.5)
    problem, result = paper_trial(rubbing)
    assert np.linalg.norm(result.q_final - problem.final_joints(THETA0)) > 0.1
    reference = reference_from_theta(problem, THETA0, 0.01)
    known = simulate(rubbing, rubbing, reference, problem.q0, problem.qd0)
    np.testing.assert_allclose(known.q_final, problem.final_joints(THETA0), atol=1e-5)


def test_effort_limits_saturate_and_are_reported():
    weak = plant_copy()
    weak.effort_limit = np.full(4, 2.0)
    problem, result = paper_trial(weak)
    assert any('effort limit' in v for v in result.limit_violations)
    assert np.max(np.abs(result.record.tau)) <= 2.0 + 1e-12
    assert np.linalg.norm(result.endpoint - problem.endpoint(THETA0)) > 0.01
    _, unchecked = paper_trial(weak, check_limits=False)
    assert unchecked.limit_violations == []
    assert np.max(np.abs(unchecked.record.tau)) > 2.0


def test_position_limits_are_reported():
    narrow = plant_copy()
    narrow.upper = narrow.upper.copy()
    narrow.upper[1] = -2.5  # joint 2 travels from -2.83 rad up past -2.5 rad
    problem, result = paper_trial(narrow)
    assert problem.final_joints(THETA0)[1] > -2.5
    assert result.limit_violations == ['joint2: position left [-6.2832, -2.5] rad']


def test_record_is_consistent_with_the_plant_dynamics():
    plant = paper_setup().robot.perturbed(mass_scale=1.2, tip_payload=0.3,
                                          viscous_friction=0.1)
    problem, result = paper_trial(plant, record_every=10)
    record = result.record
    assert len(record.t) == 101
    np.testing.assert_allclose(record.t[[0, 1, -1]], [0.0, 0.01, 1.0])
    np.testing.assert_allclose(record.q[0], problem.q0)
    np.testing.assert_allclose(record.q[-1], result.q_final)
    for k in range(0, 100, 17):
        np.testing.assert_allclose(plant.inverse_dynamics(record.q[k], record.qd[k],
                                                          record.qdd[k]),
                                   record.tau[k], atol=1e-9)


def test_simulate_rejects_bad_arguments():
    setup = paper_setup()
    problem = setup.problem(GOAL)
    reference = reference_from_theta(problem, THETA0, 0.1)
    with pytest.raises(ValueError):
        simulate(setup.robot, setup.robot, reference, problem.q0, problem.qd0, dt=0.0)
    short = Reference(reference.t, reference.q[:, :3], reference.qd[:, :3],
                      reference.qdd[:, :3])
    with pytest.raises(ValueError):
        simulate(setup.robot, setup.robot, short, problem.q0, problem.qd0)
    with pytest.raises(ValueError):
        simulate(setup.robot, setup.robot, reference, problem.q0[:3], problem.qd0)
