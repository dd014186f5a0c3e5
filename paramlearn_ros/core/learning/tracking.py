"""What ``ours`` learns of an unknown closed loop from its trials: the map from the reference
it sends to the motion it measures.

An arm behind a joint_trajectory_controller reports its joint states, not its torques, and
the learner knows neither the controller's gains nor the plant. What it can learn is how the
measured joints differ from the reference sent. A :class:`TrackingRecord` is one trial's
joint-state trace on the reference's time axis (t = 0 the trajectory's start) with the
joints measured at rest before it and where the endpoint was measured. From the records,
:func:`fit_tracking` fits candidate low-order models of the joint error e = q - r:

- **at rest** (the endpoint measured once the arm settled): per joint j,
  ``e_j = phi_j(q_ref, s)^T p_j`` with the regressors of a form of :data:`STATIC_FORMS`:
  a constant, the nominal model's gravity torque g_j(q_ref) [N m] (a gravity compensation
  off by a fraction, or a payload, through a stiff PD leaves an error proportional to it),
  the sign s_j of the move that brought the joint to rest (a Coulomb band stops a PD short
  on its approach side); the samples are the rest states before each trial (at q0, after
  the reset) and after it (at the reference's last point);
- **the final error as a constant** per joint (:data:`END_OFFSET_FORM`), the mean of the
  trials' final errors measured as this endpoint is (at rest or at T);
- **at T** (the endpoint measured at the final time): a linear second-order error dynamics
  ``e'' = -A e - B e' - C r'' + phi(q) p`` (a PD driving an inertia from the reference's
  acceleration; A, B, C full n x n: the arm's inertia couples the joints; per joint the
  regressors phi of a form of :data:`DYNAMIC_FORMS`), fitted by least squares to the
  traces (e'' the measured velocity differentiated), and integrated with a zero-order hold
  on DYNAMIC_STEP_S for a new reference.

Each form is judged by **held-out validation**: fitted on the trials of the other goals
(while there is one goal: on its other trials, and the static forms only: one goal's
near-copies fit a constant final error or a regression on the reference whatever the
loop), it predicts a trial's measured final joints; the score is the RMS over the held-out
trials of the task-space size
``|J(q) (q_measured - q_predicted)|`` [m]. The nominal model (q = r) is scored the same
way; the best form is used only if it beats the nominal model by ACCEPT_RATIO, and is then
refitted on every trial. Each model's q_T is affine in theta near a given theta (the
reference is linear in theta; gravity and approach signs are taken at that theta), so it is
a :class:`~.planning.LinearEndpoint` that the planner of eqn (18) uses as it uses the
nominal one (:meth:`TrackingModel.endpoint_map`). Pure numpy and scipy (Pinocchio through
the robot model): no ROS here.
"""

from dataclasses import dataclass, fields

import numpy as np
from scipy.linalg import expm

from .planning import LinearEndpoint

# Regressors of the error at rest, per joint (module doc): 'one' a constant [rad], 'gravity'
# the nominal gravity torque at the rest pose [N m], 'approach' the sign of the joint's last
# move into that pose.
STATIC_FORMS = {
    'offset': ('one',),
    'gravity': ('gravity',),
    'gravity_offset': ('gravity', 'one'),
    'friction': ('approach',),
    'gravity_friction': ('gravity', 'approach'),
}
# Extra regressors of the error dynamics at T, beside the lag terms -e, -e', -r''.
DYNAMIC_FORMS = {
    'lag': (),
    'lag_gravity': ('gravity',),
    'lag_offset': ('one',),
}
# The final error as a constant per joint, fitted on the trials' ends (the lag at T of
# similar motions; a regression of it on the reference parameters extrapolates to a new
# goal without bound: planar4, effort_at_T, judged 9.7 mm on 4 held-out goals, it sent the
# new goal's first trial 0.47 m off).
END_OFFSET_FORM = 'end_offset'
# A model is used only when its held-out score is below this fraction of the nominal model's:
# one that removes less than a fifth of the nominal miss is within what the choice among
# forms on a handful of held-out trials can make look better by chance.
ACCEPT_RATIO = 0.8
DYNAMIC_STEP_S = 1e-3  # [s] the error dynamics' zero-order-hold step for a prediction
# Trace samples used by the dynamic fit: up to this long [s] after T (the arm still moving
# after the reference stopped is what the lag model describes).
DYNAMIC_TAIL_S = 0.5
# The dynamic fit solves its normal equations (summed per trial, so that the held-out fits
# on every subset of the trials share them): eigenvalues of the scaled Gram matrix below
# this fraction of the largest are dropped (singular values of the rows below 3e-7 of the
# largest: beyond what the Gram matrix resolves in double precision, about 1e-8).
GRAM_RCOND = 1e-13
GRAVITY_SAMPLES = 41  # the gravity regressor along a predicted path, interpolated between
KEEP_RECORDS = 16  # the most recent trials kept for fitting (every goal's, oldest dropped)
# A least-squares column whose RMS is below this fraction of the largest is dropped (its
# coefficient 0): a regressor that does not vary in the data (gravity of a horizontal arm).
COLUMN_FLOOR = 1e-9
# [N m] a gravity torque below this is 0: the rounding of a vertical axis's zero torque is
# about 1e-15 N m (the Panda's joint 1: fitted on it, the gravity form's coefficient came
# out at ~1e13 rad/(N m) and the planner's predicted paths left the limits by 2e7 rad),
# a torque that moves a stiff PD measurably is above 1e-3 N m.
GRAVITY_FLOOR = 1e-6


@dataclass(frozen=True, eq=False)
class TrackingRecord:
    """One trial's joint states against its reference (units in brackets).

    ``t`` (k,) [s] on the reference's time axis (0 at the trajectory's start on the arm's
    clock); ``q`` (k, n) [rad] and ``qd`` (k, n) [rad/s] measured (NaN where not reported);
    ``q_start`` (n,) [rad] at rest before the trial; ``start_approach`` (n,) the sign of the
    move that brought each joint to rest there (0: unknown); ``q_end`` (n,) [rad] the joints
    the endpoint was measured at; ``at_final_time``: at T (else once settled)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_start: np.ndarray
    start_approach: np.ndarray
    q_end: np.ndarray
    at_final_time: bool

    def __post_init__(self):
        for item in fields(self)[:-1]:
            object.__setattr__(self, item.name, np.asarray(getattr(self, item.name), float))
        object.__setattr__(self, 'at_final_time', bool(self.at_final_time))
        k, n = len(self.t), len(self.q_start)
        if self.q.shape != (k, n) or self.qd.shape != (k, n) or self.q_end.shape != (n,) or (
                self.start_approach.shape != (n,)):
            raise ValueError('a tracking record needs t (k,), q and qd (k, n), q_start, '
                             'start_approach and q_end (n,)')
        if not (np.all(np.isfinite(self.q_start)) and np.all(np.isfinite(self.q_end))):
            raise ValueError('a tracking record needs finite rest and final joints')


RECORD_FIELDS = tuple(item.name for item in fields(TrackingRecord))


@dataclass(frozen=True, eq=False)
class TrackingModel:
    """A validated model of the closed loop (module doc): ``kind`` 'static', 'end' or
    'dynamic', ``form`` its name in STATIC_FORMS, END_OFFSET_FORM or DYNAMIC_FORMS,
    ``coefficients`` per joint (arrays: p_j; (c_j,); or the rows A_j, B_j, C_j, p_j),
    ``e_start`` [rad] the error at rest at q0 (the dynamics' initial state), ``score`` and
    ``nominal_score`` [m] the held-out RMS of it and of the nominal model, ``trials`` the
    records it was judged on."""

    kind: str
    form: str
    coefficients: tuple
    e_start: np.ndarray
    score: float
    nominal_score: float
    trials: int

    def describe(self):
        return (f'the closed loop learned from the joint states ({self.kind} error, form '
                f'{self.form!r}): {1e6 * self.score:.3g} um held out on {self.trials} trials '
                f'against the nominal model\'s {1e6 * self.nominal_score:.3g} um')

    def error(self, problem, theta):
        """The predicted error q_T - r_T [rad] of ``theta``'s reference."""
        return self.endpoint_map(problem, theta)(theta) - problem.final_joints(theta)

    def endpoint_map(self, problem, theta):
        """The LinearEndpoint q_T = offset + gain theta of this model near ``theta``."""
        nominal = LinearEndpoint.nominal(problem)
        if self.kind == 'static':
            q_ref = problem.final_joints(theta)
            phi = _static_regressors(problem.robot, self.form, q_ref, _approach(problem, q_ref))
            error = np.array([row @ p for row, p in zip(phi, self.coefficients)])
            return LinearEndpoint(nominal.offset + error, nominal.gain)
        if self.kind == 'end':
            offset = np.array([c[0] for c in self.coefficients])
            return LinearEndpoint(nominal.offset + offset, nominal.gain)
        gain, offset = _dynamic_response(problem, theta, self)
        return LinearEndpoint(nominal.offset + offset, nominal.gain + gain)


def _approach(problem, q_ref):
    return np.sign(np.asarray(q_ref, float) - problem.q0)


def _gravity(robot, q):
    """The nominal model's gravity torque g(q) [N m] (joint velocities and accelerations 0),
    0 where below GRAVITY_FLOOR (a joint whose axis is vertical has rounding there, which a
    regression would scale up to anything)."""
    zero = np.zeros(robot.nq)
    g = robot.inverse_dynamics(np.asarray(q, float), zero, zero)
    return np.where(np.abs(g) < GRAVITY_FLOOR, 0.0, g)


def _static_regressors(robot, form, q_ref, approach):
    """Per joint the regressor row of ``form`` at the rest pose ``q_ref`` [rad]."""
    names = STATIC_FORMS[form]
    g = _gravity(robot, q_ref) if 'gravity' in names else None
    columns = {'one': np.ones(len(q_ref)), 'gravity': g, 'approach': np.asarray(approach, float)}
    return np.stack([columns[name] for name in names], axis=1)


def _rest_samples(problem, theta, record):
    """The rest samples of one trial: [(q_ref, approach, e, is_the_end)]; the end only when
    the endpoint was measured at rest."""
    samples = [(problem.q0, record.start_approach, record.q_start - problem.q0, False)]
    if not record.at_final_time:
        q_ref = problem.final_joints(theta)
        samples.append((q_ref, _approach(problem, q_ref), record.q_end - q_ref, True))
    return samples


def _least_squares(rows, targets):
    """Min-norm least squares on columns scaled to unit RMS, columns that do not vary in the
    data (below COLUMN_FLOOR of the largest) dropped: coefficients (their own units)."""
    rows, targets = np.asarray(rows, float), np.asarray(targets, float)
    scale = np.sqrt(np.mean(rows ** 2, axis=0))
    used = scale > COLUMN_FLOOR * max(float(np.max(scale)), 1e-300)
    out = np.zeros(rows.shape[1])
    if np.any(used):
        solution = np.linalg.lstsq(rows[:, used] / scale[used], targets, rcond=1e-10)[0]
        out[used] = solution / scale[used]
    return out


def _fit_static(trials, form):
    """Per joint p_j of ``form`` from the rest samples of ``trials`` [(problem, theta,
    record)], or None without samples."""
    rows, targets = [], []
    for problem, theta, record in trials:
        for q_ref, approach, e, _ in _rest_samples(problem, theta, record):
            rows.append(_static_regressors(problem.robot, form, q_ref, approach))
            targets.append(e)
    if not rows:
        return None
    rows, targets = np.array(rows), np.array(targets)  # (samples, n, columns), (samples, n)
    return tuple(_least_squares(rows[:, j], targets[:, j]) for j in range(rows.shape[1]))


def _fit_end_offset(trials, at_T):
    """Per joint (c_j,) the mean final error of the ends of ``trials`` measured ``at_T`` (or
    at rest), or None without them."""
    errors = [record.q_end - problem.final_joints(theta) for problem, theta, record in trials
              if record.at_final_time == at_T]
    if not errors:
        return None
    return tuple(np.array([value]) for value in np.mean(errors, axis=0))


def _trace(problem, theta, record):
    """The samples of a trace for the dynamic fit: (t, e, e', e'', r'', q) on [0, T +
    DYNAMIC_TAIL_S], finite velocities only."""
    T = problem.structure.T
    t = record.t
    keep = (t >= 0.0) & (t <= T + DYNAMIC_TAIL_S) & np.all(np.isfinite(record.qd), axis=1)
    t, q, qd = t[keep], record.q[keep], record.qd[keep]
    if len(t) < 5 or np.any(np.diff(t) <= 0):
        return None
    r, rd, rdd = problem.trajectory(theta, np.clip(t, 0.0, T))
    after = t > T
    rd[after], rdd[after] = 0.0, 0.0
    qdd = np.gradient(qd, t, axis=0)
    inner = slice(1, -1)  # the ends' one-sided differences are dropped
    return (t[inner], (q - r)[inner], (qd - rd)[inner], (qdd - rdd)[inner], rdd[inner],
            q[inner])


def _dynamic_normal(problem, theta, record, form):
    """One trial's share of the dynamic fit of ``form`` (:func:`_fit_dynamic`): per joint j
    the normal equations (G_j = R_j^T R_j, b_j = R_j^T e_j'') of its trace's rows R_j (the
    lag terms -e, -e', -r'' over every joint, then the form's regressors phi_j) and the row
    count; None without a usable trace."""
    trace = _trace(problem, theta, record)
    if trace is None:
        return None
    _, e, ed, edd, rdd, q = trace
    n = e.shape[1]
    names = DYNAMIC_FORMS[form]
    extra = []
    if 'gravity' in names:
        extra.append(np.array([_gravity(problem.robot, row) for row in q]))
    if 'one' in names:
        extra.append(np.ones_like(e))
    shared = np.concatenate([-e, -ed, -rdd], axis=1)  # (k, 3n)
    rows = np.stack([np.concatenate([shared] + [x[:, [j]] for x in extra], axis=1)
                     for j in range(n)], axis=1)  # (k, n, 3n + extras)
    return (np.einsum('kjp,kjq->jpq', rows, rows), np.einsum('kjp,kj->jp', rows, edd),
            len(rows))


def _normal_least_squares(gram, moment, count):
    """:func:`_least_squares` from the normal equations ``gram`` = R^T R, ``moment`` = R^T y
    of ``count`` rows: the columns scaled to unit RMS, those below COLUMN_FLOOR of the
    largest dropped, the min-norm solution over the scaled Gram matrix's eigenvalues above
    GRAM_RCOND of the largest."""
    scale = np.sqrt(np.maximum(np.diag(gram), 0.0) / max(count, 1))
    used = scale > COLUMN_FLOOR * max(float(np.max(scale)), 1e-300)
    out = np.zeros(len(scale))
    if np.any(used):
        s = scale[used]
        values, vectors = np.linalg.eigh(gram[np.ix_(used, used)] / np.outer(s, s))
        keep = values > GRAM_RCOND * max(float(np.max(values)), 1e-300)
        v = vectors[:, keep]
        out[used] = v @ ((v.T @ (moment[used] / s)) / values[keep]) / s
    return out


def _fit_dynamic(trials, form, normal=None):
    """The error dynamics of ``form`` by least squares on the traces of ``trials``, per
    joint j the row (A_j, B_j, C_j, p_j) of e_j'' = -A_j e - B_j e' - C_j r'' + phi_j^T p_j
    (A_j, B_j, C_j rows over every joint: the arm's inertia couples them), or None without
    usable traces or when the fitted loop is not stable (an eigenvalue of its state matrix
    with a real part >= 0). ``normal(trial)`` gives a trial's :func:`_dynamic_normal`
    (default: computed here; a caller fitting many subsets of the same trials caches it)."""
    normal = normal or (lambda trial: _dynamic_normal(*trial, form))
    shares = [share for share in map(normal, trials) if share is not None]
    if not shares:
        return None
    gram = sum(share[0] for share in shares)
    moment = sum(share[1] for share in shares)
    count = sum(share[2] for share in shares)
    coefficients = tuple(_normal_least_squares(gram[j], moment[j], count)
                         for j in range(len(gram)))
    A, B, _, _ = _dynamic_matrices(coefficients)
    n = len(A)
    state = np.block([[np.zeros((n, n)), np.eye(n)], [-A, -B]])
    if not np.all(np.linalg.eigvals(state).real < 0):
        return None
    return coefficients


def _dynamic_matrices(coefficients):
    """(A, B, C, P) of the fitted error dynamics (rows per joint; P the extra terms)."""
    n = len(coefficients)
    table = np.array(coefficients)
    return table[:, :n], table[:, n:2 * n], table[:, 2 * n:3 * n], table[:, 3 * n:]


def _dynamic_response(problem, theta, model):
    """(gain, offset) of the error at T, e_T = gain theta + offset [rad], of the fitted
    error dynamics driven by ``theta``'s reference (gravity regressors along it), integrated
    with a zero-order hold on DYNAMIC_STEP_S from rest at ``model.e_start``."""
    s, robot = problem.structure, problem.robot
    n, m, T = s.n_joints, s.size, s.T
    steps = max(1, int(round(T / DYNAMIC_STEP_S)))
    h = T / steps
    mid = (np.arange(steps) + 0.5) * h
    basis = s.basis(mid)  # (steps, m): the acceleration basis
    names = DYNAMIC_FORMS[model.form]
    A, B, C, P = _dynamic_matrices(model.coefficients)
    drive = np.zeros((steps, n))
    column = 0
    if 'gravity' in names:
        coarse = np.linspace(0.0, T, GRAVITY_SAMPLES)
        q_path = problem.trajectory(theta, coarse)[0]
        g = np.array([_gravity(robot, row) for row in q_path])
        drive += P[:, column] * np.stack([np.interp(mid, coarse, g[:, j])
                                          for j in range(n)], axis=1)
        column += 1
    if 'one' in names:
        drive += P[:, column]
    augmented = np.zeros((3 * n, 3 * n))
    augmented[:n, n:2 * n] = np.eye(n)
    augmented[n:2 * n, :n], augmented[n:2 * n, n:2 * n] = -A, -B
    augmented[n:2 * n, 2 * n:] = np.eye(n)
    step = expm(augmented * h)
    Ad, Bd = step[:2 * n, :2 * n], step[:2 * n, 2 * n:]
    powers = np.hstack([np.eye(n), np.zeros((n, n))])[None]  # C_out Ad^j, j = 0, 1, ...
    square = Ad
    while len(powers) < steps:  # doubling: j < 2^i from j < 2^(i-1)
        powers = np.concatenate([powers, powers @ square])
        square = square @ square
    powers = powers[:steps]
    weights = powers[::-1] @ Bd  # (steps, n, n): the error at T per unit input at step k
    row = powers[-1] @ Ad  # C_out Ad^N: the initial error's share
    through = weights @ C  # (steps, n, n): per unit r'' of each joint
    gain = -np.einsum('kij,km->ijm', through, basis).reshape(n, n * m)
    offset = np.einsum('kij,kj->i', weights, drive) + row[:, :n] @ model.e_start
    return gain, offset


def _goal_key(problem):
    """A trial's goal, rounded so that the trials of one goal share it."""
    return tuple(np.round(problem.goal, 9))


def _held_out_of(judged, trials, predict):
    """Per trial of ``judged``, the task-space size [m] of ``predict``'s miss of its final
    joints when fitted on the trials of the other goals (on every other trial while all are
    of one goal): predict(others, held) -> q_T or None. A goal's trials are near copies of
    each other: fitted on its own others, a model is judged on what it has seen."""
    goals = {_goal_key(problem) for problem, _, _ in trials}
    misses = []
    for held in judged:
        problem, theta, record = held
        goal = _goal_key(problem)
        others = [trial for trial in trials if trial is not held and (
            len(goals) == 1 or _goal_key(trial[0]) != goal)]
        predicted = predict(others, held)
        if predicted is None:
            continue
        J = problem.robot.jacobian(record.q_end)
        misses.append(float(np.linalg.norm(J @ (record.q_end - predicted))))
    return misses


def _start_record(record):
    """``record`` reduced to its rest state before the trial (what was known of a held-out
    trial before it ran): no trace, no end sample."""
    n = len(record.q_start)
    return TrackingRecord(np.zeros(0), np.zeros((0, n)), np.zeros((0, n)), record.q_start,
                          record.start_approach, record.q_start, True)


def _start_error(trials):
    """The error at rest at q0 [rad] of the latest trial (every trial starts there)."""
    problem, _, record = trials[-1]
    return record.q_start - problem.q0


def _predicted(kind, form, found, e_start, problem, theta):
    """The final joints [rad] a model of ``kind`` and ``form`` with the fitted coefficients
    ``found`` predicts for ``theta`` (None when nothing could be fitted)."""
    if found is None:
        return None
    model = TrackingModel(kind, form, found, e_start, 0.0, 0.0, 0)
    return model.endpoint_map(problem, theta)(theta)


def fit_tracking(trials):
    """The validated :class:`TrackingModel` of ``trials`` [(problem, theta,
    TrackingRecord)]: (model, '') or (None, reason) when none beats the nominal model on
    held-out trials (module doc). The kind follows the latest trial's endpoint time: at
    rest the static forms compete, at T the static and the dynamic ones."""
    trials = [trial for trial in trials if isinstance(trial[2], TrackingRecord)]
    if not trials:
        return None, 'no trial reported a joint-state record'
    at_T = trials[-1][2].at_final_time
    judged = [trial for trial in trials if trial[2].at_final_time == at_T]
    if at_T and len(trials) < 2:
        return None, 'too few trials to judge a closed-loop model on held-out ones'
    nominal = [float(np.linalg.norm(problem.robot.jacobian(record.q_end) @ (
        record.q_end - problem.final_joints(theta)))) for problem, theta, record in judged]
    nominal_score = float(np.sqrt(np.mean(np.square(nominal))))
    candidates = []
    for form in STATIC_FORMS:
        def predict(others, held, form=form):
            problem, theta, record = held
            found = _fit_static(others + [(problem, theta, _start_record(record))], form)
            return _predicted('static', form, found, np.zeros(problem.robot.nq), problem,
                              theta)
        candidates.append(('static', form, predict))

    def predict_end(others, held):
        problem, theta, _ = held
        return _predicted('end', END_OFFSET_FORM, _fit_end_offset(others, at_T),
                          np.zeros(problem.robot.nq), problem, theta)

    # the end offset and the dynamic forms are judged (and used) only once the trials span
    # two goals: one goal's trials are near copies, which a constant final error or a
    # regression on the reference fits whatever the closed loop (Panda, effort interface:
    # a model of the final error on the reference parameters, fitted on one goal, won its
    # held-out trial by 3 um and missed the next goal by 8.4 mm)
    several = len({_goal_key(problem) for problem, _, _ in trials}) > 1
    if several:
        candidates.append(('end', END_OFFSET_FORM, predict_end))
    shares = {}  # (form, id of a trial of trials) -> its normal equations, for every subset

    def normal_of(form):
        def normal(trial):
            key = (form, id(trial))
            if key not in shares:
                shares[key] = _dynamic_normal(*trial, form)
            return shares[key]
        return normal
    if at_T and several:
        for form in DYNAMIC_FORMS:
            def predict(others, held, form=form):
                problem, theta, _ = held
                return _predicted('dynamic', form, _fit_dynamic(others, form, normal_of(form)),
                                  _start_error(others), problem, theta)
            candidates.append(('dynamic', form, predict))
    best = None
    for kind, form, predict in candidates:
        misses = _held_out_of(judged, trials, predict)
        if len(misses) < len(judged):
            continue  # a form that cannot predict every judged trial is not judged
        score = float(np.sqrt(np.mean(np.square(misses))))
        if np.isfinite(score) and (best is None or score < best[0]):
            best = (score, kind, form)
    if best is None:
        return None, 'no closed-loop model could be fitted on held-out trials'
    score, kind, form = best
    if not score < ACCEPT_RATIO * nominal_score:
        return None, (f'no closed-loop model predicts held-out trials better than the nominal '
                      f'model (best {form!r}: {1e6 * score:.3g} um against '
                      f'{1e6 * nominal_score:.3g} um)')
    found = (_fit_static(trials, form) if kind == 'static' else _fit_end_offset(trials, at_T)
             if kind == 'end' else _fit_dynamic(trials, form, normal_of(form)))
    if found is None:
        return None, f'the closed-loop model {form!r} could not be refitted on every trial'
    return TrackingModel(kind, form, found, _start_error(trials), score, nominal_score,
                         len(judged)), ''
