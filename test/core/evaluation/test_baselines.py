"""The local baseline (eqn 1) against finite differences, closed forms and ours."""

import json

import numpy as np
import pytest

from core_fixtures import (TABLE2_GOALS, numeric_jacobian, paper_setup, planar_jacobian,
                           spatial_setup)
from paramlearn_ros.bench import compare as bench_compare
from paramlearn_ros.core.evaluation.baselines import (TIMINGS, generalized_inverse, interval_cost,
                                                      jacobian_derivatives, manipulability,
                                                      manipulability_gradient, resolved_rate,
                                                      straight_line)
from paramlearn_ros.cli.main import main
from paramlearn_ros.core.learning.results import ModelExecutor
from paramlearn_ros.core.learning.planning import learn_optimal
from paramlearn_ros.core.model.problem import make_criterion

RNG = np.random.default_rng(23)


def panda():
    return spatial_setup('panda.yaml')[0]


@pytest.fixture(scope='module', params=['planar4', 'panda'])
def setup(request):
    return paper_setup() if request.param == 'planar4' else panda()


# ------------------------------------------------------------ kinematics
def test_jacobian_derivatives_and_manipulability_gradient_are_the_finite_differences(setup):
    robot = setup.robot
    for q in [setup.q0] + list(RNG.uniform(-1.0, 1.0, (2, robot.nq)) + setup.q0):
        np.testing.assert_allclose(np.moveaxis(jacobian_derivatives(robot, q), 0, -1),
                                   numeric_jacobian(robot.jacobian, q), atol=1e-7)
        np.testing.assert_allclose(manipulability_gradient(robot, q),
                                   numeric_jacobian(lambda x: manipulability(robot, x), q),
                                   atol=1e-7)


def test_planar_manipulability_is_the_closed_form():
    robot = paper_setup().robot
    for q in RNG.uniform(-3.0, 3.0, (4, 4)):
        J = planar_jacobian(q)
        assert manipulability(robot, q) == pytest.approx(np.sqrt(np.linalg.det(J @ J.T)))


@pytest.mark.parametrize('inverse', ['pseudoinverse', 'inertia'])
def test_generalized_inverse_is_the_weighted_minimum_norm_right_inverse(setup, inverse):
    robot = setup.robot
    q = setup.q0 + 0.1
    generalized, metric = generalized_inverse(robot, q, inverse)
    J = robot.jacobian(q)
    np.testing.assert_allclose(J @ generalized, np.eye(robot.task_dim), atol=1e-10)
    weight = np.linalg.inv(metric)  # I or M: min qd^T W qd s.t. J qd = v, by KKT
    v = RNG.normal(size=robot.task_dim)
    n, m = robot.nq, robot.task_dim
    kkt = np.block([[weight, J.T], [J, np.zeros((m, m))]])
    expected = np.linalg.solve(kkt, np.concatenate([np.zeros(n), v]))[:n]
    np.testing.assert_allclose(generalized @ v, expected, atol=1e-9)


@pytest.mark.parametrize('timing', TIMINGS)
def test_straight_line_timing(timing):
    start, goal, T = np.array([1.0, -1.0]), np.array([2.0, 0.5]), 1.5
    t = np.linspace(0.0, T, 3001)
    p, v, a = straight_line(start, goal, T, t, timing)
    np.testing.assert_allclose(p[[0, -1]], [start, goal], atol=1e-12)
    np.testing.assert_allclose(v[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.gradient(p, t, axis=0)[1:-1], v[1:-1], atol=1e-5)
    np.testing.assert_allclose(np.gradient(v, t, axis=0)[1:-1], a[1:-1], atol=1e-4)
    direction = (p - start) @ np.array([-1.5, 1.0])  # orthogonal to the line
    np.testing.assert_allclose(direction, 0.0, atol=1e-12)
    assert np.allclose(v[-1], 0.0) == (timing == 'minjerk')


def test_interval_cost_is_the_criterion_for_a_structured_motion(setup):
    problem = setup.problem(setup.robot.fk(setup.q0))
    theta = RNG.normal(0.0, 1.0, problem.structure.dim)
    T = problem.structure.T
    t = np.linspace(0.0, T, 2001)
    middle = 0.5 * (t[:-1] + t[1:])
    q = problem.trajectory(theta, t)[0]
    qdd = problem.structure.acceleration(theta, middle)  # the midpoint rule
    criterion = make_criterion(problem, setup.weights)
    assert interval_cost(setup.robot, setup.weights, t, q, qdd) == pytest.approx(
        criterion.value(theta), rel=1e-5)


# ------------------------------------------------------------ the local method
@pytest.fixture(scope='module')
def table2_goal():
    setup = paper_setup()
    problem = setup.problem(TABLE2_GOALS[0])
    ours = learn_optimal(problem, setup.criterion(problem), ModelExecutor(problem),
                         random_starts=16)
    return setup, problem, ours


@pytest.mark.parametrize('inverse', ['pseudoinverse', 'inertia'])
@pytest.mark.parametrize('timing', TIMINGS)
def test_local_method_reaches_the_goal_on_the_line_and_costs_more_than_ours(
        table2_goal, inverse, timing):
    setup, problem, ours = table2_goal
    assert ours.converged
    start = setup.robot.fk(problem.q0)
    for gain in (0.0, 1.0):
        local = resolved_rate(problem, setup.weights, null_gain=gain, inverse=inverse,
                              timing=timing, dt=2e-3)
        assert local.endpoint_error < 1e-3
        np.testing.assert_allclose(local.endpoint, setup.robot.fk(local.q[-1]))
        tips = np.array([setup.robot.fk(q) for q in local.q[::25]])
        reference, _, _ = straight_line(start, problem.goal, 1.0, local.t[::25], timing)
        assert np.max(np.linalg.norm(tips - reference, axis=1)) < 0.01  # tracks the line
        # the executed acceleration integrates to the recorded motion
        np.testing.assert_allclose(np.diff(local.qd, axis=0), local.qdd * 2e-3, atol=1e-12)
        assert local.cost >= ours.cost


def test_null_space_gradient_raises_the_manipulability():
    setup = paper_setup()
    problem = setup.problem(TABLE2_GOALS[2])
    plain = resolved_rate(problem, setup.weights, null_gain=0.0, dt=2e-3)
    ascent = resolved_rate(problem, setup.weights, null_gain=1.0, dt=2e-3)
    assert ascent.endpoint_error < 1e-3
    robot = setup.robot
    gained = [manipulability(robot, a) - manipulability(robot, b)
              for a, b in zip(ascent.q[1:], plain.q[1:])]
    assert np.mean(gained) > 0 and manipulability(robot, ascent.q[-1]) > manipulability(
        robot, plain.q[-1])


def test_local_method_checks_its_arguments():
    setup = paper_setup()
    problem = setup.problem(TABLE2_GOALS[0])
    for bad in ({'inverse': 'transpose'}, {'timing': 'cubic'}, {'dt': 0.0},
                {'null_gain': -1.0}):
        with pytest.raises(ValueError):
            resolved_rate(problem, setup.weights, **bad)


# ------------------------------------------------------------ the bench
@pytest.mark.slow
@pytest.mark.bench
def test_bench_compare_quick_writes_every_section(tmp_path):
    report_path, plots = tmp_path / 'compare.json', tmp_path / 'plots'
    assert main(['bench', 'compare', '--quick', '--json', str(report_path),
                 '--plots', str(plots)]) == 0
    report = json.loads(report_path.read_text())
    for section in bench_compare.SECTIONS:
        assert section in report['sections']
    local = report['sections']['local']['rows']
    assert local and all(r['ours']['converged'] for r in local)
    assert all(r['best_local']['cost'] >= r['ours']['cost'] for r in local)
    paper_rows = report['sections']['paper']['rows']
    assert all(r['ours']['trials'] <= r['paper']['trials_total'] for r in paper_rows)
    memory = report['sections']['memory']['rows']
    assert [r['tasks'] for r in memory] == sorted(r['tasks'] for r in memory)
    written = {p.name for p in plots.glob('*.png')}
    assert written == {f'compare_{name}.png' for name in report['sections']}
    assert set(bench_compare.SECTIONS) | set(bench_compare.EXTRA_SECTIONS) == set(
        report['sections'])
