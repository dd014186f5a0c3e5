"""Learning by repeated trials (Lunde & Balchen 1989, §4) and our global method.

Every algorithm here drives a *trial executor*: a callable ``theta -> TrialResult`` that
runs one motion and reports what was measured. :class:`ModelExecutor` executes on the
double-integrator model; the simulator node is the other executor. Computing on the model
is free; only executions count as trials.

- :func:`find_feasible` — the positional algorithm: the paper's gradient method
  (eqns 24-25), the pseudoinverse operator (eqn 23) or a damped (Levenberg-Marquardt) one.
- :func:`optimize_projection` — the paper's gradient projection with restoration (eqns 26-27).
- :func:`learn_optimal` — ours: the min-acceleration problem reduced to the final joint vector
  (DESIGN.md §1) solved globally on the model by multi-start SQP, executed, and corrected from
  the measured final joint state until the measured endpoint meets the goal.
"""

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from .model.problem import PointToPoint, make_criterion


@dataclass
class TrialResult:
    """What one executed trial reports: endpoint [m], final joints [rad] and rates [rad/s]."""

    theta: np.ndarray
    endpoint: np.ndarray
    q_final: np.ndarray
    qd_final: np.ndarray
    record: object = None  # optional executed trajectory (simulation.TrialRecord)


class ModelExecutor:
    """Executes a trial on the double-integrator model ``qdd = u`` in closed form (eqn 18)."""

    def __init__(self, problem):
        self.problem = problem
        self.count = 0

    def __call__(self, theta):
        self.count += 1
        p = self.problem
        q_final = p.final_joints(theta)
        qd_final = p.qd0 + np.kron(np.eye(p.structure.n_joints),
                                   p.structure.integral(p.structure.T)) @ theta
        return TrialResult(np.asarray(theta, float).copy(), p.robot.fk(q_final), q_final,
                           qd_final)


@dataclass
class TrialEntry:
    """One line of a learning curve."""

    trial: int
    phase: str  # 'learning' or 'optimizing'
    endpoint_error: float
    cost: float
    theta: np.ndarray
    endpoint: np.ndarray

    @property
    def J_f(self):
        return self.endpoint_error ** 2


@dataclass
class LearningResult:
    """The outcome of learning one task."""

    theta: np.ndarray
    converged: bool
    history: list = field(default_factory=list)
    model_iterations: int = 0
    compute_s: float = 0.0
    reason: str = ''
    last: TrialResult = None
    chosen: TrialEntry = None  # the trial whose theta is the result; default: the last

    @property
    def trials(self):
        return len(self.history)

    @property
    def result_entry(self):
        return self.chosen or (self.history[-1] if self.history else None)

    @property
    def endpoint_error(self):
        entry = self.result_entry
        return entry.endpoint_error if entry else float('nan')

    @property
    def cost(self):
        entry = self.result_entry
        return entry.cost if entry else float('nan')

    def keep_cheapest_within(self, tolerance, reason):
        """Make the cheapest executed trial with endpoint error below ``tolerance`` [m] the
        result (converged, with ``reason``); False when there is none."""
        within = [entry for entry in self.history if entry.endpoint_error < tolerance]
        if not within:
            return False
        self.chosen = min(within, key=lambda entry: entry.cost)
        self.theta, self.converged, self.reason = self.chosen.theta, True, reason
        return True

    def trials_in(self, phase):
        return sum(1 for h in self.history if h.phase == phase)


class TrialBudgetExceeded(RuntimeError):
    """Raised inside a learning loop when no trial is left."""


class _Session:
    """Bookkeeping shared by the algorithms: executes, logs, times the model work."""

    def __init__(self, problem, criterion, execute, max_trials, on_trial, result=None):
        self.problem = problem
        self.criterion = criterion
        self.execute = execute
        self.max_trials = max_trials
        self.on_trial = on_trial
        self.result = result or LearningResult(theta=None, converged=False)
        self._model_since = time.perf_counter()

    def trial(self, theta, phase):
        if self.result.trials >= self.max_trials:
            raise TrialBudgetExceeded(f'no convergence within {self.max_trials} trials')
        self.result.compute_s += time.perf_counter() - self._model_since
        measured = self.execute(theta)
        self._model_since = time.perf_counter()
        error = float(np.linalg.norm(measured.endpoint - self.problem.goal))
        entry = TrialEntry(self.result.trials + 1, phase, error, self.criterion.value(theta),
                           np.asarray(theta, float).copy(), measured.endpoint.copy())
        self.result.history.append(entry)
        self.result.theta = entry.theta
        self.result.last = measured
        if self.on_trial is not None:
            self.on_trial(entry)
        return measured

    def finish(self, converged, reason=''):
        self.result.compute_s += time.perf_counter() - self._model_since
        self.result.converged = converged
        self.result.reason = reason
        return self.result


# ----------------------------------------------------------------- feasibility
FEASIBLE_METHODS = ('gradient', 'pinv', 'damped')


def _feasible_step(method, H, dp, damping):
    if method == 'gradient':
        g = H.T @ dp  # eqn (24), the constant factor 2 absorbed in alpha
        Hg = H @ g
        alpha = float(g @ g) / max(float(Hg @ Hg), 1e-300)  # inverse 2nd derivative along g
        step = -alpha * g  # eqn (25)
        norm = np.linalg.norm(step)
        return step if norm < 1.0 else step / norm * (1.0 - 1e-9)  # |d theta| < 1
    if method == 'pinv':
        return -np.linalg.pinv(H) @ dp  # eqn (21) with L = -H^+ (eqn 23)
    return -H.T @ np.linalg.solve(H @ H.T + damping * np.eye(len(dp)), dp)


def find_feasible(problem, criterion, execute, theta, method='gradient', tolerance=1e-4,
                  max_trials=200, on_trial=None, damping=1e-3, session=None):
    """Repeat trials ``theta <- theta + L dp`` until J_f = |dp|^2 < ``tolerance`` (§4.1).

    The operator uses the model Jacobian at the *measured* final joints.
    """
    if method not in FEASIBLE_METHODS:
        raise ValueError(f'feasibility method must be one of {FEASIBLE_METHODS}')
    session = session or _Session(problem, criterion, execute, max_trials, on_trial)
    theta = problem.structure.check_theta(theta).copy()
    try:
        measured = session.trial(theta, 'learning')
        best_error = np.inf
        while True:
            dp = measured.endpoint - problem.goal
            if float(dp @ dp) < tolerance:
                return session.finish(True)
            if method == 'damped':
                error = float(np.linalg.norm(dp))
                damping = damping / 3 if error < best_error else damping * 10
                best_error = min(best_error, error)
            H = problem.sensitivity(measured.q_final)
            theta = theta + _feasible_step(method, H, dp, damping)
            measured = session.trial(theta, 'learning')
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))


def estimated_error(mean_deviation, noise=0.0, count=1):
    """The true endpoint error [m] estimated from the mean of ``count`` measured deviations
    p - p* [m] whose sensor has ``noise`` [m, sigma per axis]: E|mean|^2 = e^2 + m sigma^2 /
    count, so e ~ sqrt(max(|mean|^2 - m sigma^2 / count, 0))."""
    square, floor = _square_and_floor(mean_deviation, noise, count)
    return float(np.sqrt(max(square - floor, 0.0)))


def rms_error(mean_deviation, noise=0.0, count=1):
    """The root-mean-square true endpoint error [m] given the mean of ``count`` measured
    deviations p - p* [m] whose sensor has ``noise`` [m, sigma per axis]: the true deviation
    is then N(mean, sigma^2 / count I) (a flat prior), so E e^2 = |mean|^2 + m sigma^2 /
    count. Below a tolerance, the error is within it with the measurements' confidence
    (:func:`estimated_error` only removes the floor, and is as often above it as below)."""
    square, floor = _square_and_floor(mean_deviation, noise, count)
    return float(np.sqrt(square + floor))


def _square_and_floor(mean_deviation, noise, count):
    """(|mean|^2, m sigma^2 / count) [m^2] of the mean of ``count`` deviations measured by a
    sensor of ``noise`` [m, sigma per axis] on m axes."""
    mean_deviation = np.asarray(mean_deviation, dtype=float)
    return (float(mean_deviation @ mean_deviation),
            len(mean_deviation) * noise ** 2 / max(count, 1))


def plain_step(problem, theta, measured):
    """One step of plain endpoint learning: theta - H^+ (p_measured - p*), with the model's
    H at the measured final joints (eqns 21, 23)."""
    deviation = measured.endpoint - problem.goal
    return theta + _feasible_step('pinv', problem.sensitivity(measured.q_final), deviation, 0.0)


def learn_plain(problem, criterion, execute, theta_start=None, knowledge=(), random_starts=32,
                tolerance=1e-4, max_trials=20, on_trial=None, seed=0, endpoint_noise=0.0,
                session=None):
    """Plain endpoint learning from the model optimum: the baseline everyone can run.

    Trial 1 is the optimum on the model (:func:`plan_optimal`, eqn 18; ``theta_start`` and
    ``knowledge`` seed it), then ``theta <- theta - H^+ (p_measured - p*)`` (eqn 23) until
    the true error estimated against the sensor's ``endpoint_noise`` [m, sigma per axis]
    (:func:`estimated_error` of the last measurement) is below ``tolerance`` [m].
    """
    session = session or _Session(problem, criterion, execute, max_trials, on_trial)
    seeds = plan_seeds(problem, theta_start, knowledge, random_starts, seed)
    theta, iterations, reason = _plan(problem, criterion, LinearEndpoint.nominal(problem),
                                      seeds, 41)
    session.result.model_iterations += iterations
    if theta is None:
        return session.finish(False, reason)
    try:
        measured = session.trial(theta, 'learning')
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))
    return continue_plain(session, theta, measured, tolerance, endpoint_noise)


def continue_plain(session, theta, measured, tolerance, endpoint_noise=0.0, reason=''):
    """Plain endpoint learning (:func:`plain_step`) from the executed ``theta`` and its
    ``measured`` trial until the estimated true error is below ``tolerance`` [m]; the
    session's result, with ``reason`` when converged."""
    problem = session.problem
    try:
        while estimated_error(measured.endpoint - problem.goal, endpoint_noise) >= tolerance:
            theta = plain_step(problem, theta, measured)
            measured = session.trial(theta, 'learning')
        return session.finish(True, reason)
    except TrialBudgetExceeded as error:
        return session.finish(False, '; '.join(filter(None, [reason, str(error)])))


# ------------------------------------------------------- gradient projection
def optimize_projection(problem, criterion, execute, theta, tolerance=1e-4,
                        max_steps=100, max_trials=400, max_deviation=0.05, on_trial=None,
                        restore_method='gradient', relative_decrease=1e-4, measured=None):
    """The paper's constrained optimization (§4.2) from a feasible ``theta``.

    Each step slides along the null space of H (eqn 26) by a line search on the model that
    reduces J_c while the predicted endpoint deviation stays below ``max_deviation`` [m];
    the step is executed and, if the measured J_f exceeds ``tolerance``, restored with the
    positional algorithm (eqns 24-25), every restoration step a trial. ``measured`` is the
    trial already executed at ``theta`` (e.g. the last of :func:`find_feasible`), if any.
    The default ``max_deviation`` reproduces the paper's 11 steps on its example.
    """
    session = _Session(problem, criterion, execute, max_trials, on_trial)
    theta = problem.structure.check_theta(theta).copy()
    try:
        if measured is None:
            measured = session.trial(theta, 'optimizing')
        session.result.theta, session.result.last = theta, measured
        for _ in range(max_steps):
            H = problem.sensitivity(measured.q_final)
            gradient = criterion.gradient(theta)
            direction = -(gradient - np.linalg.pinv(H) @ (H @ gradient))  # eqn (26)
            slope = float(gradient @ direction)
            if -slope < 1e-12 * max(1.0, float(gradient @ gradient)):
                break
            curvature = float(direction @ criterion.quadratic_weight(theta) @ direction)
            beta = -slope / max(curvature, 1e-300)
            cost = criterion.value(theta)
            session.result.model_iterations += 1
            while beta > 1e-12:
                trial_theta = theta + beta * direction
                deviation = np.linalg.norm(problem.endpoint(trial_theta) - problem.goal)
                if deviation <= max_deviation and criterion.value(trial_theta) < cost:
                    break
                beta *= 0.5
            else:
                break
            theta = trial_theta
            measured = session.trial(theta, 'optimizing')
            while float(np.sum((measured.endpoint - problem.goal) ** 2)) >= tolerance:
                dp = measured.endpoint - problem.goal
                theta = theta + _feasible_step(restore_method, problem.sensitivity(
                    measured.q_final), dp, 1e-3)
                measured = session.trial(theta, 'optimizing')
            if cost - criterion.value(theta) < relative_decrease * cost:
                break
        converged = float(np.sum((measured.endpoint - problem.goal) ** 2)) < tolerance
        return session.finish(converged, '' if converged else 'endpoint not restored')
    except TrialBudgetExceeded as error:
        return session.finish(False, str(error))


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
    """min 1/2 (q - c)^T W (q - c) s.t. h(q) = p*: the task reduced to q_T (DESIGN.md §1).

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
        self.iterations = 0

    def theta(self, q_final):
        return self._to_theta @ (q_final - self.map.offset)

    def cost(self, q_final):
        dq = q_final - self.map.offset
        return 0.5 * float(dq @ self.W @ dq)

    def solve_from(self, q_start):
        """Local SQP from ``q_start``; returns (q_T, cost) or None when infeasible."""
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
        if np.linalg.norm(robot.fk(result.x) - goal) > 1e-9:
            return None
        return result.x, self.cost(result.x)

    def solve(self, q_starts):
        """Best local solution over the starts: (q_T, cost) or None."""
        best = None
        for q_start in q_starts:
            found = self.solve_from(q_start)
            if found is not None and (best is None or found[1] < best[1] - 1e-12):
                best = found
        return best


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
_BISECTIONS = 48
_EXCHANGE_ROUNDS = 10


def _path_shift(problem, endpoint_map, theta):
    """The map's correction of q_T [rad]: endpoint_map(theta) - q_T(theta) of eqn (18)."""
    return endpoint_map(theta) - problem.final_joints(theta)


def _roots(function, a, b, joints):
    """Roots of ``function(t, joints)`` bracketed by sign changes on [a, b], by bisection."""
    fa = function(a, joints)
    for _ in range(_BISECTIONS):
        middle = 0.5 * (a + b)
        fm = function(middle, joints)
        left = np.sign(fm) == np.sign(fa)
        a, fa = np.where(left, middle, a), np.where(left, fm, fa)
        b = np.where(left, b, middle)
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
    return (_roots(function, a, b, joints) if len(a) else a), joints


def _path_extrema(problem, endpoint_map, theta, samples):
    """Exact extrema of each joint's predicted path on [0, T]: (t_min, q_min, t_max, q_max).

    The predicted path is eqn (18)'s q(t) with the map's correction of q_T blended in
    linearly in time. Its extrema lie at 0, T or a zero of qd_j; between consecutive zeros of
    qdd_j = u_j, qd_j is monotone, so a grid refined by the zeros of u_j brackets every zero
    of qd_j, each then found by bisection.
    """
    s = problem.structure
    n = s.n_joints
    coefficients = s.coefficients(theta)
    rate_shift = problem.qd0 + _path_shift(problem, endpoint_map, theta) / s.T

    def acceleration(t, joints):
        return np.sum(s.basis(t) * coefficients[joints], axis=1)

    def rate(t, joints):
        return rate_shift[joints] + np.sum(s.integral(t) * coefficients[joints], axis=1)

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
    for _ in range(_EXCHANGE_ROUNDS):
        keep = times > 0.0  # q(0) = q0 whatever theta
        offset, rows = _path_rows(problem, endpoint_map, joints[keep], times[keep])
        low, high = lower[joints[keep]], upper[joints[keep]]
        constraints = [
            {'type': 'eq', 'fun': lambda th: robot.fk(endpoint_map(th)) - problem.goal,
             'jac': lambda th: robot.jacobian(endpoint_map(th)) @ endpoint_map.gain},
            {'type': 'ineq',
             'fun': lambda th: np.concatenate([high - offset - rows @ th,
                                               offset + rows @ th - low]),
             'jac': lambda th: np.vstack([-rows, rows])},
        ]
        result = minimize(criterion.value_and_gradient, theta,
                          jac=True, method='SLSQP', constraints=constraints,
                          options={'ftol': 1e-12, 'maxiter': 300})
        theta, iterations = result.x, iterations + int(result.nit)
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


def _plan(problem, criterion, endpoint_map, seeds, path_samples, candidates=4):
    """:func:`plan_optimal` with the reason when there is no plan: (theta, its, reason)."""
    robot = problem.robot
    reduced = ReducedProblem(problem, endpoint_map,
                             criterion.quadratic_weight(np.zeros(problem.structure.dim)))
    optima = []  # distinct local optima of the reduced problem
    for q_start in seeds:
        found = reduced.solve_from(q_start)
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
        limited = _path_violation(problem, endpoint_map, theta, path_samples) > 0
        if limited or not criterion.quadratic:
            theta, extra = _polish(problem, criterion, endpoint_map, theta, path_samples)
            iterations += extra
        error = (float(np.linalg.norm(robot.fk(endpoint_map(theta)) - problem.goal)),
                 _path_violation(problem, endpoint_map, theta, path_samples))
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


def plan_optimal(problem, criterion, endpoint_map, seeds, path_samples=41):
    """The model optimum for ``endpoint_map``: (theta, model iterations) or (None, its).

    Multi-start SQP on the reduced problem from the final joints of every seed; its
    cheapest distinct optima are refined (for the inertia criterion, a fixed point on
    Q = mean diag M(q)) and, when the criterion is not quadratic or the predicted path
    leaves a joint limit, polished in theta-space with the exact criterion and the limits
    over the whole of [0, T]. Only a theta whose predicted path stays inside the limits
    (checked at its exact extrema) and meets the goal on the model is returned.
    """
    theta, iterations, _ = _plan(problem, criterion, endpoint_map, seeds, path_samples)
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
                  path_samples=41):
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


# ------------------------------------------------- curve fitting by feedback
def feedback_theta(problem, gain=25.0, damping=10.0, null_damping=2.0, dt=1e-3):
    """First theta by curve fitting a feedback controller's u(t) (§3.2.2, eqns 14-15).

    A resolved-acceleration controller tracks a min-jerk straight line to the goal in task
    space on the model ``qdd = u``; its recorded u(t) is projected on the structure.
    """
    s, robot = problem.structure, problem.robot
    steps = int(round(s.T / dt))
    t = np.linspace(0.0, s.T, steps + 1)
    q, qd = problem.q0.copy(), problem.qd0.copy()
    start = robot.fk(q)
    u_log = np.empty((steps + 1, robot.nq))
    for k, tk in enumerate(t):
        r = tk / s.T
        shape = np.array([10 * r ** 3 - 15 * r ** 4 + 6 * r ** 5,
                          (30 * r ** 2 - 60 * r ** 3 + 30 * r ** 4) / s.T,
                          (60 * r - 180 * r ** 2 + 120 * r ** 3) / s.T ** 2])
        p_ref = start + shape[0] * (problem.goal - start)
        v_ref, a_ref = shape[1:, None] * (problem.goal - start)
        J = robot.jacobian(q)
        eps = 1e-6
        jdot_qd = (robot.jacobian(q + eps * qd) - J) @ qd / eps
        command = a_ref + damping * (v_ref - J @ qd) + gain * (p_ref - robot.fk(q)) - jdot_qd
        J_pinv = np.linalg.pinv(J)
        u = J_pinv @ command - null_damping * (np.eye(robot.nq) - J_pinv @ J) @ qd
        u_log[k] = u
        q = q + dt * qd + 0.5 * dt ** 2 * u
        qd = qd + dt * u
    weights = np.full(steps + 1, dt)
    weights[[0, -1]] = dt / 2
    return s.fit(t, u_log, weights)


# ------------------------------------------------------ structure identification
def identify_structure(robot, q0, qd0, goals, candidates, weights, random_starts=16):
    """Evaluate candidate structures on sample goals (§3.3); best first.

    Returns a list of dicts with ``structure``, ``mean_cost``, ``trials`` and ``parameters``,
    sorted by mean cost (to 6 significant digits, so that equal spans tie), then by the number
    of parameters.
    """
    rows = []
    for structure in candidates:
        problem = PointToPoint(robot, structure, q0, qd0, goals[0])
        costs, trials = [], []
        for goal in goals:
            task = problem.with_goal(goal)
            result = learn_optimal(task, make_criterion(task, weights), ModelExecutor(task),
                                   random_starts=random_starts)
            costs.append(result.cost if result.converged else np.inf)
            trials.append(result.trials)
        rows.append({'structure': structure, 'mean_cost': float(np.mean(costs)),
                     'trials': float(np.mean(trials)), 'parameters': structure.dim})
    return sorted(rows, key=lambda r: (float(f"{r['mean_cost']:.6g}"), r['parameters']))
