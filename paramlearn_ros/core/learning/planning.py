"""Planning on a model: the min-acceleration problem reduced to the final joint vector.

:func:`learn_optimal` — ours on the double-integrator model: the problem reduced to the
final joint vector (docs/method.md, "Ours: the global plan") solved globally by
multi-start SQP (:func:`plan_optimal` on a :class:`ReducedProblem` with the trial map
:class:`LinearEndpoint`, the path kept inside the joint limits), executed, and corrected
from the measured final joint state until the measured endpoint meets the goal."""

import threading
from dataclasses import dataclass

import numpy as np
from numpy.polynomial.polynomial import polyval
from scipy.optimize import minimize

from .results import TrialBudgetExceeded, _Session
from .timing import NO_TIMES
from ..sim.compiled import tangent as _tangent


# ----------------------------------------------------------------- ours
@dataclass(frozen=True)
class LinearEndpoint:
    """The joint-space trial map q_T = offset + gain theta; nominally eqn (18)."""

    offset: np.ndarray
    gain: np.ndarray

    @classmethod
    def nominal(cls, problem):
        return cls(problem.drift, problem.structure.endpoint_matrix)

    def __call__(self, theta):
        return self.offset + self.gain @ theta

    def corrected(self, theta, q_measured, previous=None):
        """The map updated by a measured trial: a secant (Broyden) update of the gain from
        the previous (theta, q) pair, then the offset through the measurement."""
        gain = self.gain
        if previous is not None:
            step = theta - previous[0]
            if float(step @ step) > 1e-18:
                change = q_measured - previous[1]
                gain = gain + np.outer(change - gain @ step, step) / float(step @ step)
        return LinearEndpoint(q_measured - gain @ theta, gain)


class ReducedProblem:
    """min 1/2 (q - c)^T W (q - c) s.t. h(q) = p*: the task reduced to q_T (docs/method.md).

    For the quadratic criterion ``1/2 theta^T S theta`` and ``q_T = c + B theta``, the best
    theta reaching a given q_T is ``S^-1 B^T W (q_T - c)`` with ``W = (B S^-1 B^T)^-1``.
    """

    def __init__(self, problem, endpoint_map, weight):
        self.problem = problem
        self.map = endpoint_map
        s_inv_bt = np.linalg.solve(weight, endpoint_map.gain.T)
        self.W = np.linalg.inv(endpoint_map.gain @ s_inv_bt)
        self.W = 0.5 * (self.W + self.W.T)
        self._to_theta = s_inv_bt @ self.W
        self.iterations = 0  # Newton and SLSQP iterations
        self.fallbacks = 0  # solves left to SLSQP
        self._spec = None  # _newton's arguments to _tangent.reduced_newton

    def theta(self, q_final):
        return self._to_theta @ (q_final - self.map.offset)

    def cost(self, q_final):
        dq = q_final - self.map.offset
        return 0.5 * float(dq @ self.W @ dq)

    def solve_from(self, q_start, fallback=True):
        """Local solution from ``q_start``: (q_T, cost), or None when infeasible. Newton's
        method on the KKT conditions (:meth:`_newton`); SLSQP (:meth:`_slsqp`) where it
        does not converge to a local minimum, unless ``fallback`` is False (another start
        has given a solution: on 43 Panda goals of 16 random starts, SLSQP solved 24 of the
        107 starts left to it, and never one cheaper than the best of the others, while it
        took more time than Newton's method on all 688)."""
        try:
            iterations, found = self._newton(q_start)
        except np.linalg.LinAlgError:  # a singular KKT system: the Jacobian loses rank
            iterations, found = 0, None
        self.iterations += iterations
        if found is not None or not fallback:
            return found
        return self._slsqp(q_start)

    def _slsqp(self, q_start):
        """scipy's SLSQP from ``q_start``: (q_T, cost), or None when infeasible."""
        robot, goal = self.problem.robot, self.problem.goal
        c, W = self.map.offset, self.W

        def objective(q):
            dq = q - c
            return 0.5 * float(dq @ W @ dq), W @ dq

        result = minimize(
            objective, np.clip(q_start, robot.lower, robot.upper), jac=True, method='SLSQP',
            bounds=list(zip(robot.lower, robot.upper)),
            constraints=[{'type': 'eq', 'fun': lambda q: robot.fk(q) - goal,
                          'jac': robot.jacobian}],
            options={'ftol': 1e-14, 'maxiter': 200})
        self.iterations += int(result.nit)
        self.fallbacks += 1
        if np.linalg.norm(robot.fk(result.x) - goal) > 1e-9:
            return None
        return result.x, self.cost(result.x)

    def _newton(self, q_start):
        """Newton's method on the constraint manifold from ``q_start`` (clipped into the
        joint limits): (its steps, (q_T, cost) at a strict local minimum, or None where it
        does not get there in NEWTON_ITERATIONS).

        Every iterate meets the goal (to NEWTON_FEASIBILITY): the start is moved onto
        h(q) = p* by Newton-Raphson steps of least norm (at most START_STEP long, in the
        joints not at a limit they would push beyond, clipped into the limits), and so is
        every trial point (plain steps, none leaving the limits). At an iterate the
        multipliers are the least-squares ones, the step the Newton step on the null space
        of the Jacobian of the joints off their limits, with the exact Hessian of the
        Lagrangian, W + sum_i lambda_i d2h_i/dq2, shifted up to NEWTON_CURVATURE x the
        largest weight where it is not positive definite there; the step is back-tracked
        until the restored point lowers the cost (Armijo) and cut where a joint meets a
        limit, which then holds it; a held joint whose multiplier pulls it off its limit is
        released. Converged: a step below NEWTON_STEP from an unshifted Hessian, no held
        joint pulled off. In C++ (``_tangent.reduced_newton``: h, J and the Hessian
        as :meth:`~..model.robot.RobotModel.task_derivatives` computes them).
        """
        if self._spec is None:
            robot = self.problem.robot
            self._spec = {
                **robot.kinematics_spec(),
                'W': np.ascontiguousarray(self.W), 'c': np.array(self.map.offset, float),
                'goal': np.array(self.problem.goal, float),
                'lower': np.array(robot.lower, float), 'upper': np.array(robot.upper, float),
                'iterations': NEWTON_ITERATIONS, 'restore_iterations': RESTORE_ITERATIONS,
                'start_iterations': START_ITERATIONS, 'feasibility': NEWTON_FEASIBILITY,
                'step': NEWTON_STEP, 'start_step': START_STEP, 'curvature': NEWTON_CURVATURE,
                'smallest_step': NEWTON_SMALLEST_STEP}
        q = np.array(q_start, dtype=float)
        if q.shape != (len(self.W),) or not np.all(np.isfinite(q)):
            raise ValueError(f'a start must be {len(self.W)} finite joint values, got {q_start!r}')
        result = np.zeros(2)
        self._spec.update(q=q, result=result)
        _tangent.reduced_newton(self._spec)
        return int(result[0]), ((q, self.cost(q)) if result[1] else None)

    def solve(self, q_starts):
        """Best local solution over the starts: (q_T, cost) or None."""
        best = None
        for q_start in q_starts:
            found = self.solve_from(q_start, fallback=best is None)
            if found is not None and (best is None or found[1] < best[1] - 1e-12):
                best = found
        return best


# ReducedProblem._newton: at most NEWTON_ITERATIONS steps; every iterate meets the goal to
# NEWTON_FEASIBILITY [m] (SLSQP's plans are accepted at 1e-9 m), restored in at most
# RESTORE_ITERATIONS Newton-Raphson steps (quadratic: from a millimetre, 3); converged at
# a step below NEWTON_STEP [rad] (Newton's step is the error of the iterate it starts
# from); where the reduced Hessian is not positive definite it is shifted to NEWTON_CURVATURE
# x the largest weight (a gradient step of that scale); a line search shorter than
# NEWTON_SMALLEST_STEP gives up (to SLSQP).
NEWTON_ITERATIONS = 60
NEWTON_FEASIBILITY = 1e-12
RESTORE_ITERATIONS = 12
NEWTON_STEP = 1e-10
START_ITERATIONS = 40
START_STEP = 1.0
NEWTON_CURVATURE = 0.1
NEWTON_SMALLEST_STEP = 1e-8


def random_final_joints(problem, count, seed=0, spread=np.pi):
    """``count`` final joint vectors [rad] within the joint limits: the zero-effort q_T
    (clipped), then uniform draws within ``spread`` of it (none piled up on a bound)."""
    rng = np.random.default_rng(seed)
    robot = problem.robot
    centre = np.clip(problem.drift, robot.lower, robot.upper)
    low = np.maximum(centre - spread, robot.lower)
    high = np.minimum(centre + spread, robot.upper)
    return np.vstack([centre, rng.uniform(low, high, size=(count - 1, robot.nq))])[:count]


# Planned paths keep this far from every joint limit [rad] (where q0 allows), so that the
# executed, discretised trial stays inside; a plan must meet the goal on the model to
# PLAN_ENDPOINT_TOLERANCE [m].
PATH_MARGIN = 1e-4
PLAN_ENDPOINT_TOLERANCE = 1e-8
# The grid over [0, T] (and at least 8 points per basis function) on which the sign changes
# of each joint's acceleration are bracketed before the path's extrema are found exactly
# (:func:`_path_extrema`): 40 intervals, 25 ms of a 1 s trial, more than the zeros an
# acceleration of the structures here has (a degree-2 polynomial 2; a size-k Fourier or
# block-pulse basis about 2k, which the 8-per-function floor covers).
PATH_SAMPLES = 41
_BISECTIONS = 48  # halvings of a grid cell (25 ms) to a spacing of t near T (2.2e-16 s)
# A root of the path's acceleration or rate is found to this many floating-point spacings
# of its time: the bracket bisection would end with (its ends differ in the last bits).
ROOT_SPACINGS = 4
# _roots bisects a bracket that this many Illinois steps have not halved (a secant that
# creeps along one end, as at a step of a block-pulse acceleration): at worst one bisection
# every ILLINOIS_STEPS + 1 steps, superlinear on the smooth paths here.
ILLINOIS_STEPS = 3
_EXCHANGE_ROUNDS = 10


def _path_shift(problem, endpoint_map, theta):
    """The map's correction of q_T [rad]: endpoint_map(theta) - q_T(theta) of eqn (18)."""
    return endpoint_map(theta) - problem.final_joints(theta)


def _roots(function, a, b, joints, scale):
    """Roots of ``function(t, joints)`` bracketed by sign changes on [a, b]: the Illinois
    method (a secant step inside the bracket; the value at an end kept twice in a row
    halved), a bisection where ILLINOIS_STEPS steps have not halved the bracket, until each
    bracket is ROOT_SPACINGS floating-point spacings of its ends (or of ``scale`` [s], the
    grid's last time) wide or a root is hit: about ten steps, where bisection alone takes
    _BISECTIONS."""
    fa, fb = function(a, joints), function(b, joints)
    scale = np.maximum(np.maximum(np.abs(a), np.abs(b)), scale)  # [s]: the spacing's floor
    kept = np.zeros(len(a))  # the end kept by the last step: -1 a, +1 b, 0 neither
    widths = [b - a] * ILLINOIS_STEPS  # the bracket's widths before the last steps
    for _ in range(2 * _BISECTIONS):
        width = b - a
        if not np.any(width > ROOT_SPACINGS * np.spacing(scale)):
            break
        with np.errstate(divide='ignore', invalid='ignore'):
            secant = b - fb * width / (fb - fa)
        bisect = ~((secant > a) & (secant < b)) | (width > 0.5 * widths[0])
        middle = np.where(bisect, 0.5 * (a + b), secant)
        widths = widths[1:] + [width]
        fm = function(middle, joints)
        hit = fm == 0.0
        left = (np.sign(fm) == np.sign(fa)) & ~hit  # the root is in [middle, b]
        right = ~left & ~hit  # in [a, middle]
        a_halved = np.where(kept == -1, 0.5 * fa, fa)  # a kept twice in a row
        b_halved = np.where(kept == 1, 0.5 * fb, fb)
        a, fa = np.where(right, a, middle), np.where(right, a_halved, fm)
        b, fb = np.where(left, b, middle), np.where(left, b_halved, fm)
        kept = np.where(left, 1.0, np.where(right, -1.0, 0.0))
    return 0.5 * (a + b)


def _crossings(function, grid, n):
    """Every sign change of ``function(t, joint)`` for each joint on the sorted times
    ``grid[j]`` (a list of arrays): the refined roots and their joints."""
    a, b, joints = [], [], []
    for j in range(n):
        values = function(grid[j], np.full(len(grid[j]), j))
        cells = np.flatnonzero(np.sign(values[:-1]) * np.sign(values[1:]) < 0)
        a.append(grid[j][cells])
        b.append(grid[j][cells + 1])
        joints.append(np.full(len(cells), j))
    a, b, joints = np.concatenate(a), np.concatenate(b), np.concatenate(joints)
    return (_roots(function, a, b, joints, grid[0][-1]) if len(a) else a), joints


def _path_extrema(problem, endpoint_map, theta, samples):
    """Exact extrema of each joint's predicted path on [0, T]: (t_min, q_min, t_max, q_max).

    The predicted path is eqn (18)'s q(t) with the map's correction of q_T blended in
    linearly in time. Its extrema lie at 0, T or a zero of qd_j; between consecutive zeros of
    qdd_j = u_j, qd_j is monotone, so a grid refined by the zeros of u_j brackets every zero
    of qd_j, each then found by bisection. The last EXTREMA_KEPT are kept: a plan's path is
    checked, then polished from the same theta, and the polish's last extrema are the
    polished plan's check.
    """
    theta = np.asarray(theta, dtype=float)
    key = (theta.tobytes(), int(samples))
    with _EXTREMA_LOCK:
        for kept_problem, kept_map, kept_key, extrema in _EXTREMA:
            if kept_problem is problem and kept_map is endpoint_map and kept_key == key:
                return tuple(array.copy() for array in extrema)
    extrema = _exact_extrema(problem, endpoint_map, theta, samples)
    with _EXTREMA_LOCK:  # the entry holds problem and map, so their ids are not reused
        _EXTREMA.append((problem, endpoint_map, key, tuple(a.copy() for a in extrema)))
        del _EXTREMA[:-EXTREMA_KEPT]
    return extrema


# _path_extrema keeps its last EXTREMA_KEPT results (a plan's check and its polish's start
# are two apart at most; a few more for the candidates of one plan).
EXTREMA_KEPT = 4
_EXTREMA = []
_EXTREMA_LOCK = threading.Lock()


def _exact_extrema(problem, endpoint_map, theta, samples):
    """:func:`_path_extrema`, computed."""
    s = problem.structure
    n = s.n_joints
    coefficients = s.coefficients(theta)
    rate_shift = problem.qd0 + _path_shift(problem, endpoint_map, theta) / s.T

    accelerations, rates = s.power_series(0), s.power_series(1)
    if accelerations is None:
        def acceleration(t, joints):
            return np.sum(s.basis(t) * coefficients[joints], axis=1)

        def rate(t, joints):
            return rate_shift[joints] + np.sum(s.integral(t) * coefficients[joints], axis=1)
    else:  # each joint's u_j and qd_j as polynomials in t / T, evaluated by Horner's rule
        accelerations, rates = coefficients @ accelerations, coefficients @ rates
        rates[:, 0] += rate_shift

        def acceleration(t, joints):
            return polyval(t / s.T, accelerations[joints].T, tensor=False)

        def rate(t, joints):
            return polyval(t / s.T, rates[joints].T, tensor=False)

    grid = np.linspace(0.0, s.T, max(samples, 8 * s.size + 1))
    turns, turn_joints = _crossings(acceleration, [grid] * n, n)
    refined = [np.union1d(grid, turns[turn_joints == j]) for j in range(n)]
    stops, stop_joints = _crossings(rate, refined, n)
    times = np.concatenate([grid, stops])
    q = _predicted_path(problem, endpoint_map, theta, times)
    candidate = np.zeros((len(times), n), dtype=bool)
    candidate[:len(grid)] = True
    candidate[len(grid) + np.arange(len(stops)), stop_joints] = True
    low = np.argmin(np.where(candidate, q, np.inf), axis=0)
    high = np.argmax(np.where(candidate, q, -np.inf), axis=0)
    columns = np.arange(n)
    return times[low], q[low, columns], times[high], q[high, columns]


def _predicted_path(problem, endpoint_map, theta, t):
    """q(t) [rad] the model predicts under ``endpoint_map``, shape (len(t), n)."""
    s = problem.structure
    shift = _path_shift(problem, endpoint_map, theta)
    return s.position(theta, t, problem.q0, problem.qd0) + np.outer(t / s.T, shift)


def _path_rows(problem, endpoint_map, joints, times):
    """(c, A) with q_j(t) = c + A theta for each (joint, time) pair of the predicted path."""
    s = problem.structure
    ramp = times / s.T
    drift_change = endpoint_map.offset - problem.drift
    gain_change = endpoint_map.gain - s.endpoint_matrix
    rows = ramp[:, None] * gain_change[joints]
    columns = joints[:, None] * s.size + np.arange(s.size)
    np.put_along_axis(rows, columns, np.take_along_axis(rows, columns, 1)
                      + s.double_integral(times), axis=1)
    offset = problem.q0[joints] + times * problem.qd0[joints] + ramp * drift_change[joints]
    return offset, rows


def _path_bounds(problem):
    """Limits the planned path must keep: PATH_MARGIN inside, but never excluding q0."""
    robot = problem.robot
    return (np.minimum(robot.lower + PATH_MARGIN, problem.q0),
            np.maximum(robot.upper - PATH_MARGIN, problem.q0))


def _polish(problem, criterion, endpoint_map, theta, path_samples):
    """Solve in theta-space with the exact criterion and the joint limits on the whole path.

    The path is linear in theta and constrained at finitely many (joint, time) pairs, the
    times of each joint's exact extrema; after each solve the extrema of the new path that
    leave the limits join the set (an exchange method for the semi-infinite constraint).
    """
    robot = problem.robot
    lower, upper = _path_bounds(problem)
    t_min, _, t_max, _ = _path_extrema(problem, endpoint_map, theta, path_samples)
    joints = np.concatenate([np.arange(robot.nq)] * 2)
    times = np.concatenate([t_min, t_max])
    iterations = 0
    # theta = start + scale z with scale^T S scale = I, S the criterion's local quadratic
    # weight: SLSQP's first Hessian (the identity) is then the criterion's, near enough
    scale = np.linalg.inv(np.linalg.cholesky(criterion.quadratic_weight(theta))).T
    for _ in range(_EXCHANGE_ROUNDS):
        keep = times > 0.0  # q(0) = q0 whatever theta
        offset, rows = _path_rows(problem, endpoint_map, joints[keep], times[keep])
        offset, rows = offset + rows @ theta, rows @ scale
        low, high = lower[joints[keep]], upper[joints[keep]]
        start, gain = theta, endpoint_map.gain @ scale

        def objective(z, start=start):
            value, gradient = criterion.value_and_gradient(start + scale @ z)
            return value, scale.T @ gradient

        constraints = [
            {'type': 'eq',
             'fun': lambda z, start=start: robot.fk(endpoint_map(start + scale @ z))
             - problem.goal,
             'jac': lambda z, start=start, gain=gain: robot.jacobian(
                 endpoint_map(start + scale @ z)) @ gain},
            {'type': 'ineq',
             'fun': lambda z, offset=offset, rows=rows, low=low, high=high: np.concatenate(
                 [high - offset - rows @ z, offset + rows @ z - low]),
             'jac': lambda z, rows=rows: np.vstack([-rows, rows])},
        ]
        result = minimize(objective, np.zeros(len(theta)), jac=True, method='SLSQP',
                          constraints=constraints, options={'ftol': 1e-12, 'maxiter': 300})
        theta, iterations = start + scale @ result.x, iterations + int(result.nit)
        t_min, q_min, t_max, q_max = _path_extrema(problem, endpoint_map, theta, path_samples)
        below, above = q_min < lower - 1e-12, q_max > upper + 1e-12
        if not (below.any() or above.any()):
            break
        joints = np.concatenate([joints, np.flatnonzero(below), np.flatnonzero(above)])
        times = np.concatenate([times, t_min[below], t_max[above]])
    return theta, iterations


def _path_violation(problem, endpoint_map, theta, samples=101):
    """Largest excursion [rad] of the predicted path beyond the joint limits (0 inside)."""
    _, q_min, _, q_max = _path_extrema(problem, endpoint_map, theta, samples)
    robot = problem.robot
    return float(max(np.max(q_max - robot.upper), np.max(robot.lower - q_min), 0.0))


def predicted_path_violation(problem, theta, endpoint_map=None):
    """Largest excursion [rad] beyond the joint limits of theta's path on the model
    (eqn 18, exact extrema over [0, T]); 0 when the whole path is inside."""
    return _path_violation(problem, endpoint_map or LinearEndpoint.nominal(problem), theta)


def _plan(problem, criterion, endpoint_map, seeds, path_samples, candidates=4,
          timings=NO_TIMES):
    """:func:`plan_optimal` with the reason when there is no plan: (theta, its, reason);
    ``timings`` (a :class:`~.timing.PhaseTimes`) records its ``'polish'``."""
    robot = problem.robot
    reduced = ReducedProblem(problem, endpoint_map,
                             criterion.quadratic_weight(np.zeros(problem.structure.dim)))
    optima = []  # distinct local optima of the reduced problem
    for q_start in seeds:
        found = reduced.solve_from(q_start, fallback=not optima)
        if found is not None and all(np.max(np.abs(found[0] - q)) > 1e-6 for q, _ in optima):
            optima.append(found)
    iterations = reduced.iterations
    if not optima:
        return None, iterations, 'the goal is not reachable on the model'
    best, best_cost, miss = None, np.inf, (np.inf, np.inf)
    for q_final, _ in sorted(optima, key=lambda found: found[1])[:candidates]:
        theta = reduced.theta(q_final)
        for _ in range(0 if criterion.quadratic else 2):  # fixed point on Q = mean diag M
            refined = ReducedProblem(problem, endpoint_map, criterion.quadratic_weight(theta))
            found = refined.solve_from(q_final)
            iterations += refined.iterations
            if found is None:
                break
            q_final, theta = found[0], refined.theta(found[0])
        violation = _path_violation(problem, endpoint_map, theta, path_samples)
        limited = violation > 0
        if limited or not criterion.quadratic:
            with timings.phase('polish'):
                theta, extra = _polish(problem, criterion, endpoint_map, theta, path_samples)
            iterations += extra
            violation = _path_violation(problem, endpoint_map, theta, path_samples)
        error = (float(np.linalg.norm(robot.fk(endpoint_map(theta)) - problem.goal)),
                 violation)
        if error[0] <= PLAN_ENDPOINT_TOLERANCE and error[1] == 0.0:
            if criterion.value(theta) < best_cost:
                best, best_cost = theta, criterion.value(theta)
            if not limited:
                break  # the cheapest basin's optimum, no limit in the way
        elif error[::-1] < miss[::-1]:
            miss = error
    if best is None:
        return None, iterations, (
            f'no plan keeps the joints inside their limits over [0, T] and meets the goal '
            f'on the model (closest: path {miss[1]:.3g} rad outside, endpoint {miss[0]:.3g} '
            f'm off)')
    return best, iterations, ''


def plan_optimal(problem, criterion, endpoint_map, seeds, path_samples=PATH_SAMPLES,
                 timings=NO_TIMES):
    """The model optimum for ``endpoint_map``: (theta, model iterations) or (None, its).

    Multi-start SQP on the reduced problem from the final joints of every seed; its
    cheapest distinct optima are refined (for the inertia criterion, a fixed point on
    Q = mean diag M(q)) and, when the criterion is not quadratic or the predicted path
    leaves a joint limit, polished in theta-space with the exact criterion and the limits
    over the whole of [0, T]. Only a theta whose predicted path stays inside the limits
    (checked at its exact extrema) and meets the goal on the model is returned.
    """
    theta, iterations, _ = _plan(problem, criterion, endpoint_map, seeds, path_samples,
                                 timings=timings)
    return theta, iterations


def plan_seeds(problem, theta_start=None, knowledge=(), random_starts=0, seed=0):
    """Final joint vectors [rad] that seed the plan: those of ``theta_start`` and of the
    ``knowledge`` thetas on the model (eqn 18), then ``random_starts`` random ones."""
    endpoint_map = LinearEndpoint.nominal(problem)
    thetas = ([] if theta_start is None else [theta_start]) + list(knowledge)
    seeds = [endpoint_map(problem.structure.check_theta(th)) for th in thetas]
    if random_starts:
        seeds += list(random_final_joints(problem, random_starts, seed))
    if not seeds:
        raise ValueError('no seed: give theta_start, knowledge or random_starts > 0')
    return seeds


def learn_optimal(problem, criterion, execute, theta_start=None, knowledge=(),
                  random_starts=32, tolerance=1e-4, max_trials=20, on_trial=None, seed=0,
                  path_samples=PATH_SAMPLES):
    """Ours: plan the global optimum on the model, execute, correct from measurements.

    ``theta_start`` and ``knowledge`` (thetas of learned neighbours) seed the search; with
    ``random_starts`` more seeds around the zero-effort posture (use 0 when warm). After
    each trial the joint-space map is corrected through the measured final joints (offset,
    and a secant update of the gain), and the goal of the next plan shifted by the
    kinematic residual ``p_measured - h(q_measured)`` (what the joints cannot explain, e.g.
    a link-length error), and the plan repeated locally from the last solution.
    No trial is executed whose predicted path leaves the joint limits anywhere on [0, T]
    (:func:`plan_optimal`): learning stops unconverged with the reason instead.
    """
    session = _Session(problem, criterion, execute, max_trials, on_trial)
    endpoint_map = LinearEndpoint.nominal(problem)
    seeds = plan_seeds(problem, theta_start, knowledge, random_starts, seed)
    previous, aimed = None, problem
    try:
        while True:
            theta, iterations, reason = _plan(aimed, criterion, endpoint_map, seeds,
                                              path_samples)
            session.result.model_iterations += iterations
            if theta is None:  # never execute what the model says misses or leaves limits
                return session.finish(False, reason)
            measured = session.trial(theta, 'learning' if previous is None else 'optimizing')
            if session.result.history[-1].endpoint_error < tolerance:
                return session.finish(True)
            endpoint_map = endpoint_map.corrected(theta, measured.q_final, previous)
            residual = measured.endpoint - problem.robot.fk(measured.q_final)
            aimed = problem.with_goal(problem.goal - residual)
            previous = (theta, measured.q_final)
            seeds = [measured.q_final]
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))
