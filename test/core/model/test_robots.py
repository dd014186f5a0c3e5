"""Spatial arms (Panda, UR5 from example-robot-data) and the joint-limit guarantee."""

import copy
import xml.etree.ElementTree as ElementTree

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from core_fixtures import paper_setup, spatial_setup
from paramlearn_ros.core.learning.planning import (PATH_MARGIN, LinearEndpoint, _path_violation,
                                                   learn_optimal)
from paramlearn_ros.core.learning.results import ModelExecutor
from paramlearn_ros.core.model.problem import PointToPoint, make_criterion
from paramlearn_ros.core.model.robot import RobotModel
from paramlearn_ros.core.config import resolve_urdf
from paramlearn_ros.core.sim.simulation import reference_from_theta, simulate

CONFIGS = {'panda': 'panda.yaml', 'ur5': 'ur5.yaml'}
GOAL_OFFSET = np.array([0.1, 0.2, -0.1])  # [m] from the start posture's tip


def robot_setup(name):
    return spatial_setup(CONFIGS[name])


@pytest.fixture(scope='module', params=sorted(CONFIGS))
def spatial(request):
    return (request.param, *robot_setup(request.param))


def tightened(robot, joint, lower=None, upper=None):
    """A copy of ``robot`` with one joint limit [rad] moved."""
    model = copy.deepcopy(robot.model)
    if lower is not None:
        model.lowerPositionLimit[joint] = lower
    if upper is not None:
        model.upperPositionLimit[joint] = upper
    return RobotModel(model, robot.tip_frame, robot.task_axes, name=robot.name)


def dense_path(problem, theta, samples=4001):
    return problem.trajectory(theta, np.linspace(0.0, problem.structure.T, samples))[0]


# ------------------------------------------------------------ URDF, independently
def urdf_tip_position(path, tip_link, named_q):
    """Tip position from the URDF text alone: origin xyz/rpy then the joint rotation about
    its axis, composed from the tip link up to the root."""
    joints = {}
    for joint in ElementTree.parse(path).getroot().findall('joint'):
        origin = joint.find('origin')
        axis = joint.find('axis')
        joints[joint.find('child').get('link')] = (
            joint.get('name'), joint.get('type'), joint.find('parent').get('link'),
            np.array((origin.get('xyz') if origin is not None else '0 0 0').split(), float),
            np.array((origin.get('rpy') if origin is not None else '0 0 0').split(), float),
            np.array((axis.get('xyz') if axis is not None else '1 0 0').split(), float))
    transform = np.eye(4)
    link = tip_link
    while link in joints:
        name, kind, parent, xyz, rpy, axis = joints[link]
        local = np.eye(4)
        local[:3, :3] = Rotation.from_euler('xyz', rpy).as_matrix()  # R = Rz Ry Rx
        local[:3, 3] = xyz
        motion = np.eye(4)
        if kind in ('revolute', 'continuous'):
            motion[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis)
                                                  * named_q[name]).as_matrix()
        elif kind == 'prismatic':
            motion[:3, 3] = axis * named_q[name]
        transform = local @ motion @ transform
        link = parent
    return transform[:3, 3]


def test_spatial_models_load_reduced_with_the_urdf_limits(spatial):
    name, setup, values = spatial
    robot = setup.robot
    assert robot.nq == robot.model.nv == {'panda': 7, 'ur5': 6}[name]
    assert robot.task_dim == 3 and sorted(robot.joint_names) == sorted(values['joint_names'])
    limits = {joint.get('name'): joint.find('limit')
              for joint in ElementTree.parse(resolve_urdf(values['urdf'])).getroot()
              .findall('joint') if joint.get('type') == 'revolute'}
    for i, joint in enumerate(robot.joint_names):
        assert robot.lower[i] == pytest.approx(float(limits[joint].get('lower')))
        assert robot.upper[i] == pytest.approx(float(limits[joint].get('upper')))
    assert robot.within_limits(setup.q0, margin=0.5)  # well inside
    assert setup.weights == 'inertia'
    assert np.linalg.norm(robot.model.gravity.linear) == pytest.approx(9.81)


def test_forward_kinematics_matches_the_urdf_chain(spatial):
    _, setup, values = spatial
    robot = setup.robot
    rng = np.random.default_rng(5)
    for q in [setup.q0] + list(rng.uniform(robot.lower, robot.upper, (3, robot.nq))):
        named = dict(zip(robot.joint_names, q))
        reference = urdf_tip_position(resolve_urdf(values['urdf']), values['tip_frame'], named)
        np.testing.assert_allclose(robot.tip_position(q), reference, atol=1e-9)


def test_learns_a_goal_inside_the_limits_and_the_simulator_agrees(spatial):
    _, setup, _ = spatial
    robot = setup.robot
    goal = robot.fk(setup.q0) + GOAL_OFFSET
    problem = setup.problem(goal)
    execute = ModelExecutor(problem)
    result = learn_optimal(problem, setup.criterion(problem), execute, random_starts=4)
    assert result.converged and result.trials == execute.count == 1
    assert np.linalg.norm(robot.fk(problem.final_joints(result.theta)) - goal) < 1e-3
    q = dense_path(problem, result.theta)
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
    # computed torque with the same model (gravity included) reproduces the plan
    run = simulate(robot, robot, reference_from_theta(problem, result.theta, 0.01),
                   problem.q0, problem.qd0)
    assert run.limit_violations == []
    assert np.linalg.norm(run.endpoint - goal) < 1e-3


# ------------------------------------------------------------ joint-limit guarantee
def test_path_violation_is_exact_at_the_extrema():
    setup = paper_setup()
    robot = tightened(setup.robot, 0, upper=setup.q0[0] + 0.2)
    problem = PointToPoint(robot, setup.structure, setup.q0, [2.0, 0, -1.0, 0], [2.0, 1.5])
    rng = np.random.default_rng(3)
    nominal = LinearEndpoint.nominal(problem)
    shifted = LinearEndpoint(nominal.offset + rng.normal(0, 0.1, 4), nominal.gain)
    t = np.linspace(0.0, 1.0, 200001)
    for theta in rng.normal(0, 3, (6, problem.structure.dim)):
        for endpoint_map in (nominal, shifted):
            shift = endpoint_map(theta) - problem.final_joints(theta)
            q = problem.trajectory(theta, t)[0] + np.outer(t, shift)  # T = 1
            sampled = max(np.max(q - robot.upper), np.max(robot.lower - q), 0.0)
            exact = _path_violation(problem, endpoint_map, theta)
            assert sampled - 1e-12 <= exact <= sampled + 1e-9


def test_limit_inside_the_motion_is_kept_at_the_constrained_optimum():
    # planar4 with joint 1 moving up at 2 rad/s: its optimal path overshoots q_T, and a
    # limit between the peak and q_T binds inside the motion only
    setup = paper_setup()
    qd0 = [2.0, 0.0, 0.0, 0.0]
    free = PointToPoint(setup.robot, setup.structure, setup.q0, qd0, [2.0, 1.5])
    unlimited = learn_optimal(free, make_criterion(free, setup.weights), ModelExecutor(free),
                              random_starts=8)
    joint1 = dense_path(free, unlimited.theta)[:, 0]
    assert joint1.max() > joint1[-1] + 0.01
    upper = 0.5 * (joint1.max() + joint1[-1])
    problem = PointToPoint(tightened(setup.robot, 0, upper=upper), setup.structure, setup.q0,
                           qd0, [2.0, 1.5])
    criterion = make_criterion(problem, setup.weights)
    result = learn_optimal(problem, criterion, ModelExecutor(problem), random_starts=8)
    assert result.converged and result.trials == 1
    q = dense_path(problem, result.theta, 20001)
    assert np.all(q <= problem.robot.upper) and np.all(q >= problem.robot.lower)
    assert q[:, 0].max() > upper - 2 * PATH_MARGIN  # active, with the margin

    # an independent solution: SLSQP with the limit sampled at 2001 times
    t = np.linspace(0.0, 1.0, 2001)
    _, path_gain = problem.structure.state_map(t)
    rows = path_gain[0::4]  # joint 1 at every time (time-major rows)
    offset = problem.q0[0] + t * problem.qd0[0]
    reference = minimize(
        criterion.value, unlimited.theta, jac=criterion.gradient, method='SLSQP',
        constraints=[{'type': 'eq', 'fun': lambda th: problem.endpoint(th) - problem.goal},
                     {'type': 'ineq', 'fun': lambda th: upper - offset - rows @ th,
                      'jac': lambda th: -rows}],
        options={'ftol': 1e-13, 'maxiter': 500})
    assert reference.success
    assert reference.fun - 1e-9 <= result.cost <= reference.fun * (1 + 1e-3)


def test_spatial_limit_at_the_goal_side_is_kept():
    setup, _ = robot_setup('panda')
    goal = setup.robot.fk(setup.q0) + GOAL_OFFSET
    free = setup.problem(goal)
    unlimited = learn_optimal(free, setup.criterion(free), ModelExecutor(free), random_starts=4)
    motion = free.final_joints(unlimited.theta) - setup.q0
    joint = int(np.argmax(np.abs(motion)))
    limit = setup.q0[joint] + 0.5 * motion[joint]
    robot = tightened(setup.robot, joint, **({'upper': limit} if motion[joint] > 0
                                             else {'lower': limit}))
    problem = PointToPoint(robot, setup.structure, setup.q0, setup.qd0, goal)
    result = learn_optimal(problem, make_criterion(problem, 'inertia'), ModelExecutor(problem),
                           random_starts=4)
    assert result.converged and result.endpoint_error < 1e-3
    q = dense_path(problem, result.theta)
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
    assert np.min(np.abs(q[:, joint] - limit)) < 2 * PATH_MARGIN  # the limit is active
    assert result.cost > unlimited.cost


@pytest.mark.slow
def test_no_trial_is_sent_when_every_plan_leaves_the_limits():
    setup = paper_setup()
    robot = tightened(setup.robot, 0, upper=setup.q0[0])  # on the limit, moving outwards
    problem = PointToPoint(robot, setup.structure, setup.q0, [1.0, 0, 0, 0], [2.0, 1.5])
    execute = ModelExecutor(problem)
    result = learn_optimal(problem, make_criterion(problem, setup.weights), execute,
                           random_starts=8)
    assert not result.converged and execute.count == 0
    assert 'limits' in result.reason
