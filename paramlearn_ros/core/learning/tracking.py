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
  on DYNAMIC_STEP_S for a new reference;
- **at T, the rigid-body loop** (:data:`RIGID_FORM`): the nominal model's inverse dynamics
  along a measured trace, ``M(q) q'' + n(q, q') = tau``, regressed per joint on what a
  joint_trajectory_controller's PID on the tracking error and the arm around it apply:
  ``tau_j = p_j (r_j - q_j) + d_j (r_j' - q_j') + a_j g_j(q) + c_j s(q_j' / v_j)
  - m_j q_j''`` (a gravity compensation off by a fraction a_j, Coulomb friction of the
  smooth sign s, a rotor inertia m_j >= 0 that a URDF does not give; the gains are per
  joint, as a JTC's are); a new reference's q_T is the nominal model with those rotor
  inertias driven by that torque, simulated from rest (:data:`RIGID_STEP_S`).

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

import weakref
from dataclasses import dataclass, field, fields

import numpy as np
import pinocchio as pin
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
# The rigid-body loop (module doc): per joint the torque's regressors beside the model's
# inverse dynamics: the position and velocity errors, the nominal gravity torque, the
# Coulomb friction's smooth sign and the joint's acceleration (its rotor inertia).
RIGID_FORM = 'pd_gravity_coulomb_armature'
# [s] the rigid-body loop's simulation step (Heun's trapezoidal rule, second order): on
# planar4's effort arm with a PD of about 6 Hz and Coulomb friction the tip at T = 1 s comes
# out 6 um from a 0.1 ms RK4 integration (1.5 um at 1 ms; semi-implicit Euler at 1 ms: 186
# um), within a twentieth of the 1e-4 m tolerance, at about 7 ms of CPU a prediction.
RIGID_STEP_S = 2e-3
# The rigid-body loop's held-out trials are simulated this many side by side (the per-step
# numpy work shared; a form that cannot beat the best so far stops after one such chunk).
RIGID_BATCH = 4
# The rigid-body loop's simulations kept per model (TrackingModel.runs): the offsets of the
# learned goals (8 neighbours) and a plan's few re-linearisations.
RIGID_RUNS = 16
# [rad] a rigid-body simulation whose joints leave this far is diverging (an unstable fit):
# ten turns, beyond any joint's range.
RIGID_DIVERGED = 20 * np.pi
GRAVITY_SAMPLES = 41  # the gravity regressor along a predicted path, interpolated between
# Per record, its share of a trace fit (the normal equations of _dynamic_normal and
# _rigid_normal) by form, structure, start and theta: computed once for every subset of the
# trials and every refit while the record is kept (the memory refits after each trial).
_SHARES = weakref.WeakKeyDictionary()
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
    """A validated model of the closed loop (module doc): ``kind`` 'static', 'end',
    'dynamic' or 'rigid', ``form`` its name in STATIC_FORMS, END_OFFSET_FORM, DYNAMIC_FORMS
    or RIGID_FORM, ``coefficients`` per joint (arrays: p_j; (c_j,); the rows A_j, B_j, C_j,
    p_j; or (p_j, d_j, a_j, c_j, m_j) of the rigid-body loop),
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
    # the rigid-body loop's recent simulations: (structure, q0, theta) bytes -> q_T [rad]
    runs: dict = field(default_factory=dict, repr=False)

    def describe(self):
        kind = 'rigid-body loop' if self.kind == 'rigid' else f'{self.kind} error'
        return (f'the closed loop learned from the joint states ({kind}, form '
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
        if self.kind == 'rigid':  # exact at theta, the nominal gain (module doc)
            theta = np.asarray(theta, float)
            return LinearEndpoint(self._rigid_final(problem, theta) - nominal.gain @ theta,
                                  nominal.gain)
        gain, offset = _dynamic_response(problem, theta, self)
        return LinearEndpoint(nominal.offset + offset, nominal.gain + gain)

    def _rigid_final(self, problem, theta):
        """q_T [rad] of ``theta`` on this model (:func:`_rigid_finals`), the last RIGID_RUNS
        kept (a plan's prediction is asked again by its check, its aim estimate and the
        offsets)."""
        self.prepare(problem, [theta])
        return self.runs[_run_key(problem, theta)].copy()

    def prepare(self, problem, thetas):
        """Simulate those of ``thetas`` (on ``problem``'s structure and start) whose q_T
        this rigid-body loop does not keep, side by side (the offsets of the learned goals
        ask for several at once); nothing for the other kinds."""
        if self.kind != 'rigid':
            return
        thetas = [np.asarray(theta, float) for theta in thetas]
        missing = list({_run_key(problem, theta): theta for theta in thetas
                        if _run_key(problem, theta) not in self.runs}.items())
        if not missing:
            return
        finals = _rigid_finals(problem, [(theta, self.coefficients, problem.q0 + self.e_start)
                                         for _, theta in missing])
        for (key, _), final in zip(missing, finals):
            self.runs[key] = final
        while len(self.runs) > max(RIGID_RUNS, len(missing)):
            del self.runs[next(iter(self.runs))]


def _run_key(problem, theta):
    """What a rigid-body run depends on beside the model: structure, start, theta."""
    return (problem.structure.key, problem.q0.tobytes(), np.asarray(theta, float).tobytes())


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


def _samples(problem, theta, record):
    """A trace's samples on [0, T + DYNAMIC_TAIL_S] with finite velocities: (t, q, q', q'',
    r, r', r'') (q'' the measured velocity differentiated, the ends' one-sided differences
    dropped; the reference held at rest after T), or None."""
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
    return t[inner], q[inner], qd[inner], qdd[inner], r[inner], rd[inner], rdd[inner]


def _trace(problem, theta, record):
    """The samples of a trace for the dynamic fit: (t, e, e', e'', r'', q) (:func:`_samples`),
    or None."""
    samples = _samples(problem, theta, record)
    if samples is None:
        return None
    t, q, qd, qdd, r, rd, rdd = samples
    return t, q - r, qd - rd, qdd - rdd, rdd, q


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


def _summed(trials, normal):
    """The normal equations of ``trials`` summed: (gram, moment, rows) of the shares
    ``normal(trial)`` gives (None for a trial without a usable trace), or None without one."""
    shares = [share for share in map(normal, trials) if share is not None]
    if not shares:
        return None
    return (sum(share[0] for share in shares), sum(share[1] for share in shares),
            sum(share[2] for share in shares))


def _fit_dynamic(trials, form, normal=None):
    """The error dynamics of ``form`` by least squares on the traces of ``trials``, per
    joint j the row (A_j, B_j, C_j, p_j) of e_j'' = -A_j e - B_j e' - C_j r'' + phi_j^T p_j
    (A_j, B_j, C_j rows over every joint: the arm's inertia couples them), or None without
    usable traces or when the fitted loop is not stable (an eigenvalue of its state matrix
    with a real part >= 0). ``normal(trial)`` gives a trial's :func:`_dynamic_normal`
    (default: computed here; a caller fitting many subsets of the same trials caches it)."""
    summed = _summed(trials, normal or (lambda trial: _dynamic_normal(*trial, form)))
    if summed is None:
        return None
    gram, moment, count = summed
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


def _rigid_trace(problem, theta, record):
    """The samples of a trace for the rigid-body fit: (q, q', q'', r, r') (:func:`_samples`),
    or None."""
    samples = _samples(problem, theta, record)
    return None if samples is None else samples[1:6]


def _rigid_regressors(robot, q, qd, qdd, r, rd):
    """Per joint the rigid-body loop's regressor row at one state (n, 5): the position error
    r - q [rad], the velocity error r' - q' [rad/s], the nominal gravity torque g(q) [N m],
    the Coulomb friction's smooth sign tanh(q' / v) (v the model's Coulomb velocity
    [rad/s], as its identification takes it) and -q'' [rad/s^2], whose coefficient is the
    joint's rotor inertia (armature) that the nominal model lacks."""
    return np.stack([r - q, rd - qd, _gravity(robot, q),
                     np.tanh(qd / robot.coulomb_velocity), -qdd], axis=1)


def _rigid_normal(problem, theta, record):
    """One trial's share of the rigid-body fit: per joint the normal equations (G_j, b_j) of
    its trace's rows (:func:`_rigid_regressors`) against the nominal inverse dynamics
    tau_j(q, q', q'') [N m], and the row count; None without a usable trace."""
    trace = _rigid_trace(problem, theta, record)
    if trace is None:
        return None
    robot = problem.robot
    rows = np.array([_rigid_regressors(robot, *state) for state in zip(*trace)])  # (k, n, 5)
    torque = np.array([robot.inverse_dynamics(q, qd, qdd) for q, qd, qdd, _, _ in zip(*trace)])
    return (np.einsum('kjp,kjq->jpq', rows, rows), np.einsum('kjp,kj->jp', rows, torque),
            len(rows))


def _fit_rigid(trials, normal=None):
    """Per joint (p_j, d_j, a_j, c_j, m_j) of the rigid-body loop by least squares on the
    traces of ``trials`` (:func:`_rigid_normal`; ``normal(trial)`` gives it, default
    computed here) with the rotor inertia m_j [kg m^2] >= 0 (where the free fit gives it
    negative, the joint is refitted without it: the least squares optimum on that bound),
    or None without usable traces or where a joint's fitted stiffness p_j [N m/rad] or
    damping d_j [N m s/rad] is not positive (not a PD that holds the joint)."""
    summed = _summed(trials, normal or (lambda trial: _rigid_normal(*trial)))
    if summed is None:
        return None
    gram, moment, count = summed
    coefficients = []
    for j in range(len(gram)):
        row = _normal_least_squares(gram[j], moment[j], count)
        if row[4] < 0.0:  # a negative inertia: the optimum with none
            row = np.append(_normal_least_squares(gram[j][:4, :4], moment[j][:4], count), 0.0)
        coefficients.append(row)
    if not all(row[0] > 0 and row[1] > 0 for row in coefficients):
        return None
    return tuple(coefficients)


def _rigid_finals(problem, runs):
    """q_T [rad] of each run (theta, coefficients (p, d, a, c, m per joint:
    :func:`_rigid_regressors`), q_start [rad]) of the nominal model with the rotor inertias
    m driven by the rigid-body loop's torque along theta's reference of ``problem``'s
    structure, from rest at q_start, by Heun's rule on RIGID_STEP_S, the runs side by side
    (n, per run; NaN where a run diverges)."""
    robot, T = problem.robot, problem.structure.T
    steps = max(1, int(round(T / RIGID_STEP_S)))
    h = T / steps
    times = np.linspace(0.0, T, steps + 1)
    p, d, a, c, m = np.moveaxis(np.array([coefficients for _, coefficients, _ in runs]), 2, 0)
    # (runs, steps + 1, n) [N m]: the torque's share of the reference
    drive = np.array([p[i] * r + d[i] * rd for i, (r, rd, _) in enumerate(
        problem.trajectory(theta, times) for theta, _, _ in runs)])
    slope = 1.0 / robot.coulomb_velocity
    models = {}  # the nominal model with each run's rotor inertias, one per distinct set
    for inertia in m:
        if inertia.tobytes() not in models:
            model = robot.model.copy()
            model.armature = model.armature + inertia
            models[inertia.tobytes()] = (model, model.createData())
    plants = [models[inertia.tobytes()] for inertia in m]
    gravity = bool(np.any(a != 0.0))
    friction = bool(np.any(robot.viscous_friction) or np.any(robot.coulomb_friction))

    def acceleration(q, qd, k):
        tau = drive[:, k] - p * q - d * qd + c * np.tanh(slope * qd)
        if gravity:
            g = np.array([pin.computeGeneralizedGravity(*plant, row)
                          for plant, row in zip(plants, q)])
            tau = tau + a * np.where(np.abs(g) < GRAVITY_FLOOR, 0.0, g)
        if friction:  # the model's own friction law, as its inverse dynamics has it
            tau = tau - robot.friction_torque(qd)
        return np.array([pin.aba(*plant, *state) for plant, state in zip(plants, zip(q, qd, tau))])

    q = np.array([q_start for _, _, q_start in runs], float)
    qd = np.zeros_like(q)
    with np.errstate(all='ignore'):
        for k in range(steps):
            qdd = acceleration(q, qd, k)
            q_next, qd_next = q + h * qd, qd + h * qdd
            qdd_next = acceleration(q_next, qd_next, k + 1)
            q, qd = q + 0.5 * h * (qd + qd_next), qd + 0.5 * h * (qdd + qdd_next)
    diverged = ~(np.all(np.isfinite(q), axis=1) & (np.max(np.abs(q), axis=1) < RIGID_DIVERGED))
    q[diverged] = np.nan
    return q


def _goal_key(problem):
    """A trial's goal, rounded so that the trials of one goal share it."""
    return tuple(np.round(problem.goal, 9))


def _held_out_of(judged, trials, predict, bound=np.inf, batch=1):
    """Per trial of ``judged``, the task-space size [m] of ``predict``'s miss of its final
    joints when fitted on the trials of the other goals (on every other trial while all are
    of one goal): predict([(others, held), ...]) -> [q_T or None, ...], ``batch`` trials at
    a time. A goal's trials are near copies of each other: fitted on its own others, a model
    is judged on what it has seen. The misses stop (fewer than judged) once their RMS over
    every judged trial is bound to reach ``bound`` [m] whatever the rest (a form that cannot
    beat the best so far)."""
    goals = {_goal_key(problem) for problem, _, _ in trials}
    pairs = []
    for held in judged:
        goal = _goal_key(held[0])
        pairs.append(([trial for trial in trials if trial is not held and (
            len(goals) == 1 or _goal_key(trial[0]) != goal)], held))
    misses = []
    for start in range(0, len(pairs), batch):
        if np.sum(np.square(misses)) >= len(judged) * bound ** 2:
            break
        chunk = pairs[start:start + batch]
        for (_, (problem, _, record)), predicted in zip(chunk, predict(chunk)):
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
    rest the static forms compete, at T the static, the dynamic and the rigid-body ones."""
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

    def normal_of(form):
        def normal(trial):
            problem, theta, record = trial
            kept = _SHARES.setdefault(record, {})
            key = (form, problem.structure.key, problem.q0.tobytes(),
                   np.asarray(theta, float).tobytes())
            if key not in kept:
                kept[key] = (_rigid_normal(*trial) if form == RIGID_FORM
                             else _dynamic_normal(*trial, form))
            return kept[key]
        return normal
    if at_T and several:
        for form in DYNAMIC_FORMS:
            def predict(others, held, form=form):
                problem, theta, _ = held
                return _predicted('dynamic', form, _fit_dynamic(others, form, normal_of(form)),
                                  _start_error(others), problem, theta)
            candidates.append(('dynamic', form, predict))

        def predict_rigid(pairs):  # the chunk's simulations side by side
            runs = [(held[1], _fit_rigid(others, normal_of(RIGID_FORM)),
                     held[0].q0 + _start_error(others)) for others, held in pairs]
            fitted = [run for run in runs if run[1] is not None]
            finals = iter(_rigid_finals(pairs[0][1][0], fitted) if fitted else ())
            return [None if run[1] is None else next(finals) for run in runs]
        candidates.append(('rigid', RIGID_FORM, predict_rigid, RIGID_BATCH))  # the costliest
    best = None
    for kind, form, predict, *batch in candidates:
        if not batch:  # one trial at a time
            predict = (lambda one: lambda pairs: [one(*pair) for pair in pairs])(predict)
        misses = _held_out_of(judged, trials, predict, np.inf if best is None else best[0],
                              *batch)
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
             if kind == 'end' else _fit_rigid(trials, normal_of(form)) if kind == 'rigid'
             else _fit_dynamic(trials, form, normal_of(form)))
    if found is None:
        return None, f'the closed-loop model {form!r} could not be refitted on every trial'
    return TrackingModel(kind, form, found, _start_error(trials), score, nominal_score,
                         len(judged)), ''
