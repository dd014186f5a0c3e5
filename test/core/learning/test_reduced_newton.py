"""The reduced problem's Newton solver against independent references: the Hessian of the
task map against finite differences of its Jacobian, the multi-start optimum against
scipy's SLSQP from the same starts, each solution against SLSQP started there."""

import copy

import numpy as np
import pytest
from scipy.optimize import minimize

from core_fixtures import TABLE2_GOALS, paper_setup, spatial_setup
from paramlearn_ros.bench.robust import robot_goals
from paramlearn_ros.core.config import node_parameters
from paramlearn_ros.core.learning import planning
from paramlearn_ros.core.learning.planning import (LinearEndpoint, ReducedProblem,
                                                   random_final_joints)

RNG = np.random.default_rng(19)


def setup_of(which):
    """(TaskSetup, the learner's random starts) of planar4 or the Panda."""
    if which == 'planar4':
        return paper_setup(), int(node_parameters('planar4.yaml', 'learner')['random_starts'])
    setup, values = spatial_setup('panda.yaml')
    return setup, int(values['random_starts'])


def reachable_goals(setup, count):
    robot = setup.robot
    return [robot.fk(RNG.uniform(robot.lower, robot.upper)) for _ in range(count)]


def reduced_problem(setup, goal, robot=None):
    problem = setup.problem(np.asarray(goal, float))
    if robot is not None:
        problem = type(problem)(robot, problem.structure, problem.q0, problem.qd0,
                                problem.goal)
    criterion = setup.criterion(problem)
    weight = criterion.quadratic_weight(np.zeros(problem.structure.dim))
    return problem, ReducedProblem(problem, LinearEndpoint.nominal(problem), weight)


def slsqp(reduced, q_start):
    """SLSQP on the reduced problem written out here: (q, cost) or None."""
    problem = reduced.problem
    robot, c, W = problem.robot, reduced.map.offset, reduced.W
    start = np.clip(q_start, robot.lower, robot.upper)
    result = minimize(lambda q: 0.5 * (q - c) @ W @ (q - c), start,
                      jac=lambda q: W @ (q - c), method='SLSQP',
                      bounds=list(zip(robot.lower, robot.upper)),
                      constraints=[{'type': 'eq', 'fun': lambda q: robot.fk(q) - problem.goal,
                                    'jac': robot.jacobian}],
                      options={'ftol': 1e-14, 'maxiter': 500})
    if np.linalg.norm(robot.fk(result.x) - problem.goal) > 1e-9:
        return None
    return result.x, 0.5 * float((result.x - c) @ W @ (result.x - c))


def python_newton(self, q_start):
    """ReducedProblem._newton (C++) in numpy, as its docstring says: (steps, (q, cost) or
    None); ``self`` the ReducedProblem."""
    robot = self.problem.robot
    c, W = self.map.offset, self.W
    lower, upper = robot.lower, robot.upper
    n, m = robot.nq, len(self.problem.goal)
    floor = planning.NEWTON_CURVATURE * float(np.max(np.abs(np.diag(W))))
    held = np.zeros(n, dtype=bool)
    restored = _restore(self, np.clip(np.asarray(q_start, dtype=float), lower, upper),
                        held, start=True)
    if restored is None:
        return 0, None
    q, J, hessians = restored
    for iteration in range(1, planning.NEWTON_ITERATIONS + 1):
        gradient = W @ (q - c)
        free = np.flatnonzero(~held)
        if len(free) <= m:
            return iteration, None
        Jf = J[:, free]
        lam = -np.linalg.solve(Jf @ Jf.T, Jf @ gradient[free])
        lagrangian = (W + np.tensordot(lam, hessians, 1))[np.ix_(free, free)]
        basis = np.linalg.qr(Jf.T, mode='complete')[0][:, m:]  # null space of Jf
        reduced = basis.T @ lagrangian @ basis
        curvature = np.linalg.eigvalsh(reduced)[0]
        shift = max(0.0, floor - curvature) if curvature <= 0.0 else 0.0
        tangent = -basis @ np.linalg.solve(reduced + shift * np.eye(len(reduced)),
                                           basis.T @ gradient[free])
        step = np.zeros(n)
        step[free] = tangent
        if shift == 0.0 and np.max(np.abs(step)) < planning.NEWTON_STEP:
            pull = gradient + J.T @ lam  # >= 0 holds a joint at its lower limit
            off = held & np.where(q <= lower, pull < 0.0, pull > 0.0)
            if not off.any():
                return iteration, (q, self.cost(q))
            held[np.argmax(np.where(off, np.abs(pull), -1.0))] = False
            continue
        room = np.where(step < 0, lower - q, upper - q)
        moving = step != 0.0
        ratios = np.where(moving, room / np.where(moving, step, 1.0), np.inf)
        blocking = int(np.argmin(ratios))
        longest = min(1.0, float(ratios[blocking]))
        if longest <= 0.0:
            held[blocking] = True  # at its limit and pushed out: held there
            continue
        cost, slope = self.cost(q), float(gradient @ step)
        alpha, accepted = longest, None
        while alpha > planning.NEWTON_SMALLEST_STEP:
            trial = q + alpha * step
            hold = held.copy()
            if alpha == longest < 1.0:
                trial[blocking] = lower[blocking] if step[blocking] < 0 else upper[blocking]
                hold[blocking] = True
            found = _restore(self, trial, hold)
            if found is not None and self.cost(found[0]) <= cost + 1e-4 * alpha * slope:
                accepted = found
                break
            alpha *= 0.5
        if accepted is None:
            return iteration, None
        (q, J, hessians), held = accepted, hold
    return planning.NEWTON_ITERATIONS, None


def _restore(self, q, held, start=False):
    """``q`` moved onto h(q) = p* by Newton-Raphson steps of least norm in the joints not
    ``held``: (q, J, d2h/dq2) there, or None when that leaves the joint limits or does
    not converge in planning.RESTORE_ITERATIONS. From a ``start`` (anywhere within the limits)
    the steps are at most planning.START_STEP long and clipped into the limits, for at most
    planning.START_ITERATIONS."""
    robot, goal = self.problem.robot, self.problem.goal
    free = np.flatnonzero(~held)
    for _ in range(planning.START_ITERATIONS if start else planning.RESTORE_ITERATIONS):
        p, J, hessians = robot.task_derivatives(q)
        miss = p - goal
        if np.max(np.abs(miss)) < planning.NEWTON_FEASIBILITY:
            return q, J, hessians
        q = q.copy()
        if start:
            q = _start_step(self, q, J, miss)
            continue
        Jf = J[:, free]
        q[free] -= Jf.T @ np.linalg.solve(Jf @ Jf.T, miss)
        if np.any(q < robot.lower) or np.any(q > robot.upper):
            return None
    return None


def _start_step(self, q, J, miss):
    """A Newton-Raphson step of least norm towards h(q) = p* from a start: in the joints
    not at a limit it would push them beyond, at most planning.START_STEP [rad] long, clipped
    into the limits."""
    robot = self.problem.robot
    free = np.ones(len(q), dtype=bool)
    while free.sum() >= len(miss):
        Jf = J[:, free]
        step = np.zeros(len(q))
        step[free] = -Jf.T @ np.linalg.solve(Jf @ Jf.T, miss)
        out = free & (((q <= robot.lower) & (step < 0)) | ((q >= robot.upper) & (step > 0)))
        if not out.any():
            step *= planning.START_STEP / max(planning.START_STEP, float(np.max(np.abs(step))))
            return np.clip(q + step, robot.lower, robot.upper)
        free &= ~out
    raise np.linalg.LinAlgError('the joints off their limits cannot reach the goal')


@pytest.mark.parametrize('which', ['planar4', 'panda'])
def test_the_compiled_solve_is_the_python_one(which):
    """_tangent.reduced_newton against the solver written out in numpy above: the same
    solutions to 1e-9 rad where both converge (the rounding of Eigen's and LAPACK's
    factorisations can decide a line search differently: a few starts of a hundred)."""
    setup, _ = setup_of(which)
    same = 0
    goals = (list(TABLE2_GOALS[:2]) if which == 'planar4' else []) + reachable_goals(setup, 3)
    for goal in goals:
        _, reduced = reduced_problem(setup, goal)
        for q_start in random_final_joints(reduced.problem, 16, seed=3):
            ours = reduced._newton(q_start)[1]
            try:
                reference = python_newton(reduced, q_start)[1]
            except np.linalg.LinAlgError:
                reference = None
            if (ours is None) == (reference is None):
                same += 1
            if ours is not None and reference is not None:
                np.testing.assert_allclose(ours[0], reference[0], atol=1e-9)
                assert ours[1] == pytest.approx(reference[1], rel=1e-12)
    assert same >= 0.9 * 16 * len(goals)


@pytest.mark.parametrize('which', ['planar4', 'panda'])
def test_task_derivatives_are_fk_its_jacobian_and_their_finite_differences(which):
    robot = setup_of(which)[0].robot
    step = 1e-6
    for _ in range(5):
        q = RNG.uniform(robot.lower, robot.upper)
        p, J, H = robot.task_derivatives(q)
        np.testing.assert_array_equal(p, robot.fk(q))
        np.testing.assert_allclose(J, robot.jacobian(q), atol=1e-14)
        numeric = np.stack([(robot.jacobian(q + step * e) - robot.jacobian(q - step * e))
                            / (2 * step) for e in np.eye(robot.nq)], axis=2)
        np.testing.assert_allclose(H, numeric, atol=1e-8)
        np.testing.assert_allclose(H, H.transpose(0, 2, 1), atol=1e-14)


def distinct(solutions):
    """The solutions (q, cost), not None, more than 1e-6 rad apart."""
    kept = []
    for found in solutions:
        if found is not None and all(np.max(np.abs(found[0] - q)) > 1e-6 for q, _ in kept):
            kept.append(found)
    return kept


def assert_local_minimum(reduced, found):
    """Feasible to 1e-12 m, and SLSQP started at it finds nothing cheaper nearby."""
    problem = reduced.problem
    q, cost = found
    assert np.max(np.abs(problem.robot.fk(q) - problem.goal)) < 1e-12
    assert np.all(q >= problem.robot.lower) and np.all(q <= problem.robot.upper)
    assert cost == pytest.approx(reduced.cost(q), rel=1e-14)
    polished = slsqp(reduced, q)
    assert polished is not None
    assert polished[1] >= cost * (1 - 1e-9)
    np.testing.assert_allclose(polished[0], q, atol=1e-5)


def multi_start(setup, goal, count):
    """(the solver's best cost over ``count`` random starts, SLSQP's; the reduced problem)
    after checking every solution the solver found is a local minimum."""
    _, reduced = reduced_problem(setup, goal)
    starts = random_final_joints(reduced.problem, count, seed=3)
    ours = [reduced.solve_from(q) for q in starts]
    for found in distinct(ours):
        assert_local_minimum(reduced, found)
    assert reduced.fallbacks < len(starts) / 2  # most starts solved by Newton
    return (min(found[1] for found in ours if found is not None),
            min(found[1] for found in (slsqp(reduced, q) for q in starts) if found is not None),
            reduced)


@pytest.mark.slow
@pytest.mark.parametrize('which', ['planar4', 'panda'])
def test_the_benches_goals_have_slsqps_optimum(which):
    """The goals of the benches (Table 2; the Panda's three around its start tip) from the
    learner's number of random starts."""
    setup, count = setup_of(which)
    for goal in robot_goals(setup):
        ours, reference, _ = multi_start(setup, goal, count)
        assert ours == pytest.approx(reference, rel=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize('which', ['planar4', 'panda'])
def test_random_goals_mostly_have_slsqps_optimum_or_better(which):
    """Newton's basins are not SLSQP's: from the same starts either may miss the other's
    best (40 random goals of each arm: Newton cheaper on 0 and 4, dearer on none; a Panda
    goal drawn by an earlier version of this test was dearer by 1.6 %)."""
    setup, count = setup_of(which)
    outcomes = [multi_start(setup, goal, count)[:2] for goal in reachable_goals(setup, 4)]
    assert sum(ours <= reference * (1 + 1e-9) for ours, reference in outcomes) >= 3
    assert all(ours <= reference * 1.05 for ours, reference in outcomes)


@pytest.mark.slow
def test_a_joint_held_at_its_limit_as_slsqp_finds_it():
    setup = paper_setup()
    robot = copy.copy(setup.robot)
    robot.lower, robot.upper = setup.robot.lower.copy(), setup.robot.upper.copy()
    robot.upper[1] = -0.5  # the elbow cannot straighten: goals far out need it at the limit
    robot.lower[2], robot.upper[2] = -2.5, 0.3
    held = 0
    for goal in ((2.0, 1.5), (1.5, 1.8), (2.5, 0.5)):
        problem, reduced = reduced_problem(setup, goal, robot)
        starts = random_final_joints(problem, 16, seed=5)
        ours = [reduced._newton(q)[1] for q in starts]
        reference = [slsqp(reduced, q) for q in starts]
        solved = [found for found in ours if found is not None]
        assert solved
        best = min(solved, key=lambda found: found[1])
        assert best[1] == pytest.approx(min(found[1] for found in reference
                                            if found is not None), rel=1e-9)
        for found in distinct(solved):
            assert_local_minimum(reduced, found)
        held += int(np.any(np.isclose(best[0], robot.upper) | np.isclose(best[0], robot.lower)))
    assert held >= 2  # the limits are in the way of most of these optima


def test_an_unreachable_goal_has_no_solution_and_falls_back_to_slsqp():
    _, reduced = reduced_problem(paper_setup(), (4.5, 0.5))  # beyond the 4 m reach
    assert reduced.solve(random_final_joints(reduced.problem, 4, seed=1)) is None
    assert reduced.fallbacks == 4


def test_newton_converges_in_few_steps_near_a_solution():
    setup = paper_setup()
    _, reduced = reduced_problem(setup, TABLE2_GOALS[0])
    q, _ = reduced.solve(random_final_joints(reduced.problem, 8, seed=2))
    steps, found = reduced._newton(q + 1e-3 * RNG.normal(size=q.shape))
    assert found is not None and np.allclose(found[0], q, atol=1e-9)
    assert steps <= planning.NEWTON_ITERATIONS // 10


def test_the_polish_reaches_the_optimum_of_slsqp_on_theta():
    """The polish (SLSQP in theta scaled by the criterion's local quadratic weight) against
    SLSQP on theta unscaled, the Panda's inertia criterion, from the same start (the
    reduced problem's optimum), on goals whose optimal path keeps inside the limits."""
    setup, _ = setup_of('panda')
    for goal in robot_goals(setup)[:2]:
        problem = setup.problem(goal)
        criterion = setup.criterion(problem)
        endpoint_map = LinearEndpoint.nominal(problem)
        _, reduced = reduced_problem(setup, goal)
        q_final, _ = reduced.solve(random_final_joints(problem, 8, seed=4))
        start = reduced.theta(q_final)
        polished, _ = planning._polish(problem, criterion, endpoint_map, start,
                                       planning.PATH_SAMPLES)
        assert planning.predicted_path_violation(problem, polished) == 0.0
        robot = problem.robot
        reference = minimize(criterion.value_and_gradient, start, jac=True, method='SLSQP',
                             constraints=[{'type': 'eq',
                                           'fun': lambda th: problem.endpoint(th) - goal,
                                           'jac': lambda th: robot.jacobian(
                                               problem.final_joints(th))
                                           @ problem.structure.endpoint_matrix}],
                             options={'ftol': 1e-15, 'maxiter': 1000}).x
        assert np.linalg.norm(problem.endpoint(polished) - goal) < 1e-9
        assert criterion.value(polished) == pytest.approx(criterion.value(reference), rel=1e-7)
        assert criterion.value(polished) < criterion.value(start)
