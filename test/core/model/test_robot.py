"""RobotModel on planar4.urdf against the closed form of a planar arm and finite differences."""

import numpy as np
import pytest

from core_fixtures import (
    numeric_jacobian, planar4_urdf, planar_fk, planar_jacobian, planar_rod_inertia,
    urdf_links_and_joints)
from paramlearn_ros.core.model.robot import RobotModel

RNG = np.random.default_rng(11)
POSTURES = [np.array([0.45, -0.9, 0.9, -0.9]) * np.pi] + list(RNG.uniform(-3, 3, (4, 4)))


@pytest.fixture(scope='module')
def robot():
    return RobotModel.from_urdf(planar4_urdf(), 'tip')


@pytest.fixture(scope='module')
def rods():
    links, _ = urdf_links_and_joints(planar4_urdf())
    names = [f'link{k}' for k in range(1, 5)]
    return tuple(np.array([links[name][i] for name in names]) for i in range(3))


@pytest.mark.parametrize('q', POSTURES)
def test_forward_kinematics_is_the_planar_closed_form(robot, q):
    np.testing.assert_allclose(robot.fk(q), planar_fk(q), atol=1e-12)
    np.testing.assert_allclose(robot.tip_position(q), [*planar_fk(q), 0.0], atol=1e-12)


@pytest.mark.parametrize('q', POSTURES)
def test_task_jacobian_is_the_closed_form_and_the_finite_difference(robot, q):
    np.testing.assert_allclose(robot.jacobian(q), planar_jacobian(q), atol=1e-12)
    np.testing.assert_allclose(robot.jacobian(q), numeric_jacobian(robot.fk, q), atol=1e-8)


def test_other_task_axes_select_rows(robot):
    q = POSTURES[1]
    spatial = RobotModel(robot.model, 'tip', ('x', 'y', 'z'))
    assert spatial.task_dim == 3
    np.testing.assert_allclose(spatial.jacobian(q)[:2], planar_jacobian(q), atol=1e-12)
    np.testing.assert_allclose(spatial.jacobian(q)[2], 0.0, atol=1e-12)
    swapped = RobotModel(robot.model, 'tip', ('y', 'x'))
    np.testing.assert_allclose(swapped.fk(q), planar_fk(q)[::-1], atol=1e-12)


@pytest.mark.parametrize('q', POSTURES)
def test_inertia_is_that_of_four_rods(robot, rods, q):
    M = robot.inertia(q)
    np.testing.assert_array_equal(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    np.testing.assert_allclose(M, planar_rod_inertia(q, *rods), atol=1e-10)
    np.testing.assert_allclose(robot.inertia_diagonal(q), np.diag(M), atol=0)


@pytest.mark.parametrize('q', POSTURES[:3])
def test_inertia_columns_are_rnea_differences(robot, q):
    zero = np.zeros(4)
    bias = robot.inverse_dynamics(q, zero, zero)
    columns = [robot.inverse_dynamics(q, zero, e) - bias for e in np.eye(4)]
    np.testing.assert_allclose(np.array(columns).T, robot.inertia(q), atol=1e-12)


def test_horizontal_arm_has_no_gravity_torque(robot):
    zero = np.zeros(4)
    for q in POSTURES:
        np.testing.assert_allclose(robot.inverse_dynamics(q, zero, zero), 0.0, atol=1e-12)


@pytest.mark.parametrize('q', POSTURES[:3])
def test_velocity_terms_follow_from_the_inertia(robot, q):
    # Lagrange: n(q, qd) = Mdot qd - 1/2 d(qd^T M qd)/dq, with M by finite differences
    qd = np.array([0.7, -1.1, 0.4, 1.3])
    dM = numeric_jacobian(robot.inertia, q)  # (4, 4, 4): dM / dq_k in the last axis
    expected = dM @ qd @ qd - 0.5 * np.einsum('i,ijk,j->k', qd, dM, qd)
    np.testing.assert_allclose(robot.inverse_dynamics(q, qd, np.zeros(4)), expected,
                               atol=1e-7)


def test_forward_and_inverse_dynamics_are_inverses(robot):
    friction = robot.perturbed(viscous_friction=0.3)
    for model in (robot, friction):
        for q in POSTURES:
            qd, qdd = RNG.normal(size=4), RNG.normal(size=4)
            tau = model.inverse_dynamics(q, qd, qdd)
            np.testing.assert_allclose(model.forward_dynamics(q, qd, tau), qdd, atol=1e-10)
    q, qd = POSTURES[2], RNG.normal(size=4)
    np.testing.assert_allclose(friction.inverse_dynamics(q, qd, np.zeros(4))
                               - robot.inverse_dynamics(q, qd, np.zeros(4)), 0.3 * qd,
                               atol=1e-12)


def test_regressor_is_linear_in_the_inertial_parameters(robot):
    q, qd, qdd = POSTURES[3], RNG.normal(size=4), RNG.normal(size=4)
    np.testing.assert_allclose(robot.regressor(q, qd, qdd) @ robot.inertial_parameters(),
                               robot.inverse_dynamics(q, qd, qdd), atol=1e-10)
    copy = robot.with_inertial_parameters(2 * robot.inertial_parameters())
    np.testing.assert_allclose(copy.inertia(q), 2 * robot.inertia(q), atol=1e-12)
    with pytest.raises(ValueError):
        robot.with_inertial_parameters(np.ones(7))


def test_perturbed_copies_are_heavier_and_leave_the_original(robot):
    q = POSTURES[1]
    nominal = robot.inertia(q)
    np.testing.assert_allclose(robot.perturbed(mass_scale=1.5).inertia(q), 1.5 * nominal,
                               atol=1e-12)
    # a point payload m at the tip adds m J_tip^T J_tip
    payload = robot.perturbed(tip_payload=0.5).inertia(q)
    np.testing.assert_allclose(payload - nominal, 0.5 * planar_jacobian(q).T
                               @ planar_jacobian(q), atol=1e-12)
    assert np.all(np.linalg.eigvalsh(payload - nominal) >= -1e-12)
    np.testing.assert_allclose(robot.inertia(q), nominal, atol=0)
    np.testing.assert_array_equal(robot.viscous_friction, 0.0)


def test_coulomb_friction_is_a_smoothed_sign_carried_by_copies(robot):
    rubbing = robot.perturbed(coulomb_friction=[0.5, 1.0, 1.5, 2.0])
    q, qd = POSTURES[0], np.array([1.0, -1.0, 0.005, 0.0])
    expected = np.array([0.5, -1.0, 1.5 * np.tanh(0.5), 0.0])  # c tanh(qd / 0.01)
    np.testing.assert_allclose(rubbing.inverse_dynamics(q, qd, np.zeros(4))
                               - robot.inverse_dynamics(q, qd, np.zeros(4)), expected,
                               atol=1e-12)
    qdd = RNG.normal(size=4)
    np.testing.assert_allclose(
        rubbing.forward_dynamics(q, qd, rubbing.inverse_dynamics(q, qd, qdd)), qdd, atol=1e-10)
    copy = rubbing.with_inertial_parameters(rubbing.inertial_parameters(), viscous_friction=0.2)
    np.testing.assert_array_equal(copy.coulomb_friction, [0.5, 1.0, 1.5, 2.0])
    np.testing.assert_array_equal(copy.viscous_friction, 0.2)
    np.testing.assert_array_equal(
        rubbing.with_inertial_parameters(rubbing.inertial_parameters(),
                                         coulomb_friction=0.0).coulomb_friction, 0.0)
    np.testing.assert_array_equal(robot.coulomb_friction, 0.0)
    with pytest.raises(ValueError):
        robot.with_friction(coulomb_friction=[1.0, 2.0])


@pytest.mark.parametrize('arguments', [
    {'mass_scale': 0.0}, {'tip_payload': -0.1}, {'viscous_friction': -1.0},
    {'coulomb_friction': -0.5}, {'coulomb_friction': float('nan')},
    {'coulomb_friction': [0.1, 0.2]}])
def test_perturbed_rejects_nonphysical_values(robot, arguments):
    with pytest.raises(ValueError):
        robot.perturbed(**arguments)


def test_joint_names_and_limits_come_from_the_urdf(robot):
    _, joints = urdf_links_and_joints(planar4_urdf())
    assert robot.joint_names == ('joint1', 'joint2', 'joint3', 'joint4')
    for i, name in enumerate(robot.joint_names):
        assert robot.lower[i] == pytest.approx(joints[name]['lower'])
        assert robot.upper[i] == pytest.approx(joints[name]['upper'])
        assert robot.effort_limit[i] == pytest.approx(joints[name]['effort'])
        assert robot.velocity_limit[i] == pytest.approx(joints[name]['velocity'])
    assert robot.within_limits(POSTURES[0])
    assert not robot.within_limits([7.0, 0, 0, 0])
    assert not robot.within_limits([6.0, 0, 0, 0], margin=0.5)


def test_vector_orders_values_by_joint_name(robot):
    named = {'joint3': 3.0, 'joint1': 1.0, 'joint4': 4.0, 'joint2': 2.0, 'other': 9.0}
    np.testing.assert_array_equal(robot.vector(named), [1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ValueError, match='joint4'):
        robot.vector({'joint1': 1.0, 'joint2': 2.0, 'joint3': 3.0})


def test_locked_joint_is_held_at_its_position():
    arm = RobotModel.from_urdf(planar4_urdf(), 'tip', locked_joints=['joint4'],
                               locked_positions=[0.3])
    assert arm.joint_names == ('joint1', 'joint2', 'joint3')
    q = np.array([0.2, -0.4, 0.9])
    np.testing.assert_allclose(arm.fk(q), planar_fk([*q, 0.3]), atol=1e-12)
    with pytest.raises(ValueError, match='not in the URDF'):
        RobotModel.from_urdf(planar4_urdf(), 'tip', locked_joints=['elbow'])


def test_bad_model_inputs_raise(robot, tmp_path):
    with pytest.raises(ValueError, match='tip frame'):
        RobotModel.from_urdf(planar4_urdf(), 'hand')
    with pytest.raises(ValueError, match='not found'):
        RobotModel.from_urdf(tmp_path / 'missing.urdf', 'tip')
    broken = tmp_path / 'broken.urdf'
    broken.write_text('<robot name="x"><link name="a"></robot>')
    with pytest.raises(ValueError):
        RobotModel.from_urdf(broken, 'tip')
    for axes in ((), ('x', 'x'), ('x', 'w')):
        with pytest.raises(ValueError):
            RobotModel(robot.model, 'tip', axes)
    for q in (np.zeros(3), [0, 0, np.nan, 0]):
        with pytest.raises(ValueError):
            robot.fk(q)
