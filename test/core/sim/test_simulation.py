"""Computed-torque simulation of a trial (eqns 2 and 16) and its reference trajectory."""

import numpy as np
import pinocchio as pin
import pytest

from core_fixtures import THETA0, paper_setup, spatial_setup
from paramlearn_ros.core.structure.basis import Structure
from paramlearn_ros.core.model.problem import PointToPoint
from paramlearn_ros.core.model.robot import COULOMB_VELOCITY, RobotModel
from paramlearn_ros.core.config import node_parameters
from paramlearn_ros.core.sim.simulation import Reference, reference_from_theta, simulate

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


def test_hermite_sampling_is_the_textbook_formula_to_the_bit():
    """h00 q0 + h10 h qd0 + h01 q1 + h11 h qd1 and its derivative / h, summed left to right
    on the gathered rows, as the trials were sampled before (the records stay identical)."""
    rng = np.random.default_rng(7)
    knots = np.cumsum(rng.uniform(0.005, 0.02, 60))
    q, qd = rng.normal(size=(2, 60, 3))
    times = np.concatenate([[knots[0]], rng.uniform(knots[0], knots[-1], 200), [knots[-1]]])
    sampled_q, sampled_qd = Reference(knots, q, qd, np.zeros_like(q)).sample(times)
    k = np.clip(np.searchsorted(knots, times, side='right') - 1, 0, len(knots) - 2)
    h = (knots[k + 1] - knots[k])[:, None]
    s = ((times - knots[k])[:, None]) / h
    s2, s3 = s ** 2, s ** 3
    v0, v1 = qd[k] * h, qd[k + 1] * h
    expected_q = ((2 * s3 - 3 * s2 + 1) * q[k] + (s3 - 2 * s2 + s) * v0
                  + (-2 * s3 + 3 * s2) * q[k + 1] + (s3 - s2) * v1)
    expected_qd = ((6 * s2 - 6 * s) * q[k] + (3 * s2 - 4 * s + 1) * v0
                   + (-6 * s2 + 6 * s) * q[k + 1] + (3 * s2 - 2 * s) * v1) / h
    assert np.array_equal(sampled_q, expected_q) and np.array_equal(sampled_qd, expected_qd)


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
    # The controller compensates the friction at the velocity it measures, the plant's acts
    # at the step's end: a lag of first order in the step.
    errors = [np.max(np.abs(simulate(rubbing, rubbing, reference, problem.q0, problem.qd0,
                                     dt=dt).q_final - problem.final_joints(THETA0)))
              for dt in (1e-3, 5e-4)]
    assert errors[0] < 2e-3
    assert errors[1] / errors[0] == pytest.approx(0.5, abs=0.05)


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


# ------------------------------------------------------------ Coulomb friction in the plant
ROTOR_INERTIA = 0.0067  # [kg m^2], the Panda's last joint


def rotor(coulomb=0.0):
    """One revolute joint about z without gravity: ``h c / (v M)`` = 7.5 at 1 ms, 0.5 N m."""
    model = pin.Model()
    joint = model.addJoint(0, pin.JointModelRZ(), pin.SE3.Identity(), 'rotor')
    model.appendBodyToJoint(joint, pin.Inertia(1.0, np.zeros(3),
                                               np.diag([0.01, 0.01, ROTOR_INERTIA])),
                            pin.SE3.Identity())
    model.addFrame(pin.Frame('tip', joint, pin.SE3(np.eye(3), np.array([0.1, 0.0, 0.0])),
                             pin.FrameType.OP_FRAME))
    model.gravity = pin.Motion.Zero()
    return RobotModel(model, 'tip').with_friction(coulomb_friction=coulomb)


def rotor_trial(coulomb, torque, qd0=0.0, duration=0.3):
    """The rotor driven by a constant ``torque`` [N m] from ``qd0`` [rad/s]: a frictionless
    controller on a reference of constant acceleration torque / inertia applies it."""
    t = np.array([0.0, duration])
    a = torque / ROTOR_INERTIA
    reference = Reference(t, (qd0 * t + 0.5 * a * t ** 2)[:, None], (qd0 + a * t)[:, None],
                          np.full((2, 1), a))
    result = simulate(rotor(), rotor(coulomb), reference, [0.0], [qd0])
    np.testing.assert_allclose(result.record.tau, torque, rtol=1e-12, atol=1e-12)
    return result.record.qd[:, 0]


def sign_changes(qd, floor=1e-6):
    """Per joint, how often the velocity [rad/s] changes sign from one step to the next
    (values within ``floor`` of zero count as no sign)."""
    sign = np.where(np.abs(qd) > floor, np.sign(qd), 0.0)
    return np.sum(sign[1:] * sign[:-1] < 0, axis=0)


def test_a_joint_held_below_its_friction_stays_creeping():
    qd = rotor_trial(0.5, 0.3)
    creep = COULOMB_VELOCITY * np.arctanh(0.3 / 0.5)  # c tanh(qd / v) = tau
    assert np.all(qd >= 0) and np.all(qd <= creep * (1 + 1e-9))
    assert qd[-1] == pytest.approx(creep, rel=1e-9)


def test_a_joint_pushed_beyond_its_friction_slides():
    qd = rotor_trial(0.5, 0.7)
    assert qd[-1] == pytest.approx((0.7 - 0.5) / ROTOR_INERTIA * 0.3, rel=0.01)


def test_negative_coulomb_friction_is_refused():
    plant = rotor().with_friction(coulomb_friction=-0.1)
    with pytest.raises(ValueError, match='>= 0'):
        simulate(rotor(), plant, Reference([0.0, 0.1], np.zeros((2, 1)), np.zeros((2, 1)),
                                           np.zeros((2, 1))), [0.0], [0.0])


def test_a_sliding_light_joint_comes_to_rest():
    # Explicitly (and linearly implicitly: tanh is flat at 15 v) the first step reverses
    # the velocity to -0.15 rad/s and the next one back: a limit cycle.
    qd = rotor_trial(2.0, 0.0, qd0=0.15)
    assert np.all(qd > -1e-15)
    assert qd[1] < 0.01 and np.all(np.abs(qd[20:]) < 1e-15)


@pytest.fixture(scope='module')
def panda():
    setup, values = spatial_setup('panda.yaml')
    simulator = node_parameters('panda.yaml', 'simulator')
    problem = setup.problem(setup.robot.fk(setup.q0) + np.array([0.1, 0.2, -0.1]))
    return setup.robot, problem, float(simulator['kp']), float(simulator['kd'])


@pytest.mark.parametrize('coulomb', [0.5, 2.0])
def test_coulomb_friction_does_not_chatter_on_the_panda_wrist(panda, coulomb):
    robot, problem, kp, kd = panda
    theta = np.random.default_rng(1).normal(scale=0.3, size=problem.structure.size * 7)
    moving = simulate(robot, robot.perturbed(coulomb_friction=coulomb),
                      reference_from_theta(problem, theta, 0.01), problem.q0, problem.qd0,
                      kp=kp, kd=kd)
    assert np.max(sign_changes(moving.record.qd)) <= 2  # explicitly 1210 / 1449 steps
    # held by the model's gravity compensation, an unmodelled 20 g payload (< c on every
    # joint) does not move the arm: it creeps at v atanh(tau / c)
    hold = reference_from_theta(problem, np.zeros_like(theta), 0.01)
    held = simulate(robot, robot.perturbed(tip_payload=0.02, coulomb_friction=coulomb), hold,
                    problem.q0, problem.qd0)
    assert np.max(sign_changes(held.record.qd)) == 0
    assert np.max(np.abs(held.record.qd)) < COULOMB_VELOCITY * np.arctanh(0.15 / coulomb)


def fine_step_reference(plant, q0, qd0, torques, h, substeps):
    """q [rad], qd [rad/s] after each torque held for ``h`` [s]: classical RK4 of eqn (2)
    with the plant's friction, ``substeps`` steps per torque."""
    def qdd(q, qd, tau):
        return pin.aba(plant.model, plant.data, q, qd, tau - plant.friction_torque(qd))
    small = h / substeps
    q, qd, path = np.array(q0, float), np.array(qd0, float), [(q0, qd0)]
    for tau in torques:
        for _ in range(substeps):
            k1 = qd, qdd(q, qd, tau)
            k2 = qd + 0.5 * small * k1[1], qdd(q + 0.5 * small * k1[0],
                                               qd + 0.5 * small * k1[1], tau)
            k3 = qd + 0.5 * small * k2[1], qdd(q + 0.5 * small * k2[0],
                                               qd + 0.5 * small * k2[1], tau)
            k4 = qd + small * k3[1], qdd(q + small * k3[0], qd + small * k3[1], tau)
            q = q + small / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
            qd = qd + small / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        path.append((q, qd))
    return np.array([p[0] for p in path]), np.array([p[1] for p in path])


@pytest.mark.slow
def test_coulomb_plant_agrees_with_a_fine_step_reference():
    plant = paper_setup().robot.perturbed(1.1, 0.2, 0.05, [0.5, 1.0, 0.2, 2.0])
    problem, result = paper_trial(plant)
    record = result.record
    q, qd = fine_step_reference(plant, problem.q0, problem.qd0, record.tau[:-1], 1e-3, 20)
    # first order in the step, as without Coulomb friction (7.2e-4 rad, 3.8e-3 rad/s)
    assert np.max(np.abs(record.q - q)) < 1.5e-3
    assert np.max(np.abs(record.qd - qd)) < 5e-3
    # the step's equation: the Coulomb friction at the velocity the step ends with
    for k in range(0, 1000, 7):
        tau = (pin.rnea(plant.model, plant.data, record.q[k], record.qd[k], record.qdd[k])
               + plant.viscous_friction * record.qd[k]
               + plant.coulomb_friction * np.tanh(record.qd[k + 1] / COULOMB_VELOCITY))
        np.testing.assert_allclose(tau, record.tau[k], atol=1e-9)


def test_without_coulomb_friction_the_plant_step_is_explicit():
    plant = paper_setup().robot.perturbed(1.2, 0.3, 0.1)
    problem, result = paper_trial(plant, kp=100.0, kd=20.0)
    record = result.record
    for k, h in enumerate(np.diff(record.t)):
        qdd = record.qdd[k]
        np.testing.assert_allclose(
            qdd, plant.forward_dynamics(record.q[k], record.qd[k], record.tau[k]), atol=1e-12)
        np.testing.assert_array_equal(record.qd[k + 1], record.qd[k] + h * qdd)
        np.testing.assert_array_equal(record.q[k + 1],
                                      record.q[k] + h * record.qd[k] + 0.5 * h * h * qdd)


def test_references_on_the_same_knots_sample_their_own_hermite_cubics():
    """The basis is shared by references on the same knots and times (cached); each
    reference's samples are still its own cubics, point by point (a scalar reference)."""
    rng = np.random.default_rng(3)
    t = np.array([0.0, 0.2, 0.5, 1.0])
    times = np.linspace(-0.1, 1.1, 57)
    for _ in range(3):
        q, qd = rng.standard_normal((4, 2)), rng.standard_normal((4, 2))
        sampled_q, sampled_qd = Reference(t, q, qd, np.zeros((4, 2))).sample(times)
        for row, time in enumerate(times):
            k = min(max(np.searchsorted(t, time, side='right') - 1, 0), len(t) - 2)
            h = t[k + 1] - t[k]
            s = min(max((time - t[k]) / h, 0.0), 1.0)
            value = ((2 * s ** 3 - 3 * s ** 2 + 1) * q[k] + (s ** 3 - 2 * s ** 2 + s) * h * qd[k]
                     + (-2 * s ** 3 + 3 * s ** 2) * q[k + 1] + (s ** 3 - s ** 2) * h * qd[k + 1])
            slope = ((6 * s ** 2 - 6 * s) * q[k] / h + (3 * s ** 2 - 4 * s + 1) * qd[k]
                     + (-6 * s ** 2 + 6 * s) * q[k + 1] / h + (3 * s ** 2 - 2 * s) * qd[k + 1])
            np.testing.assert_allclose(sampled_q[row], value, atol=1e-12)
            np.testing.assert_allclose(sampled_qd[row], slope, atol=1e-11)
