"""Physically consistent identification of an arm's dynamics from its trial records, the
signal treatment chosen by held-out prediction, and its validation.

The model is the rigid-body model of the literature with joint friction and drives
(Siciliano et al., *Robotics*, 2009, sec. 7.2 and 7.3; Swevers et al., IEEE T-RA 1997), per
joint j

    tau = Y(q, qd, qdd) pi + b qd + c tanh(qd / v) + r qdd + L (tau - tau_a(L)) / L   [N m]

with ``pi`` the 10 inertial parameters per body (Pinocchio's order), ``b`` viscous
[N m s/rad] and ``c`` Coulomb [N m] friction, ``r`` the armature [kg m^2] (the reflected
rotor inertia of each joint's drive; not of a joint on the fixed base, where it is one with
the first link's inertia about the joint axis: that link's takes it), ``v`` [rad/s] the
width of the Coulomb friction's smooth sign change (fitted per joint among the nominal's
and COULOMB_WIDTHS, :meth:`Identification._laws`), and a first-order **actuator lag**
``L`` [s] shared by the joints: the recorded torque is the command, the joints get
``tau_a`` with ``L tau_a' + tau_a = tau`` from the torque that held the arm before the
trial (the nominal model's at the start); so the command is ``tau_a + L (tau - tau_a) /
L``: one more column, ``(tau - tau_a(L)) / L`` (:func:`~.signals.lag_rates` on the recorded
command), and one more parameter, its coefficient ``L >= 0``
(:attr:`Estimate.torque_lag`). The column depends on L: it is computed for each of
LAG_CANDIDATES, interpolated between them, and the estimate takes the lag whose regression
fits best. A lag within one control ``period`` is not resolved by the data: the estimate is
then made without it (the lag 0). :meth:`Identification.predictor` simulates the lag.

**Signals** (:data:`~.signals.SIGNALS`), the treatment chosen per robot by held-out
prediction (:meth:`Identification._treatment`): every record is regressed

- as recorded (``'raw'``): the record's q, qd, qdd and tau at each sample;
- at the control period's midpoint (``'midpoint'``, with a ``period`` h): a record's qdd is
  the mean acceleration over the period that follows its sample (the forward difference of
  the velocity, ``(qd(t + h) - qd(t)) / h``), which a continuous arm has at the period's
  midpoint, so the state is taken there, ``q + h/2 qd + h^2/8 qdd``, ``qd + h/2 qdd``;
- filtered (``'filtered'``, :func:`~.signals.filtered_signals`): q smoothed and
  differentiated by a zero-phase cubic Savitzky-Golay filter over ``smoothing`` [s], tau
  and the lag columns filtered alike so that both sides of the dynamics see the same
  filter, half a window dropped at each end; the record's own qd and qdd unused.

Each treatment is regressed with every sample and away from rest (its name with the suffix
AWAY_FROM_REST: a moving joint's samples near rest weigh 0 in its row, MOVING_VELOCITY,
for the joints of a clear dry friction, DRY_FRACTION; tried only where there is one).
Each is fitted on half the samples and judged by how well it predicts the other half's
torques away from rest (blocked cross-validation: each record cut into HOLD_OUT_BLOCK
blocks, alternately fitted and held out): the sum over joints of the held-out residual
torque's mean square relative to that joint's mean square torque, a filtered residual
referred to unfiltered samples (divided by the filter's noise gain, so that smoothing white
noise does not count as prediction). The treatment predicting best (one away from rest only
where it predicts better by REST_MARGIN) is then fitted on both halves. Exact
records predict best as recorded, a continuous arm's at the midpoint, encoder noise through
finite differences only once filtered.

**The model's form**, chosen the same way for the treatment chosen: the whole model, or
the nominal inertias (rigid body and armatures) with the friction and the lag estimated
alone. The inertias are estimated only where that predicts the held-out torques clearly
better (BODY_MARGIN, :meth:`Identification._rigid_body`): a record in which a dry friction holds
the arm, its joints creeping, tells the friction and hardly the inertias, and what the
friction law misses there the inertias would otherwise absorb.

What is estimated, and how:

- **Physical by construction.** Each body's pseudo-inertia ``J = [[Sigma, h], [h^T, m]]``
  (``Sigma = tr(I)/2 1 - I``, ``h = m c``; ``J`` positive definite iff the body is a real
  mass distribution: m > 0, inertia PD and satisfying the triangle inequalities) is
  ``J = L0 E E^T L0^T``, ``L0`` the Cholesky factor of the nominal body's ``J0`` and ``E``
  lower triangular with diagonal ``exp(theta)``: a log-Cholesky parameterization (Rucker &
  Wensing 2022) relative to the nominal, 10 free numbers per body, 0 at the nominal.
  Friction and armature are bounded ``b, c, r >= 0``. Masses are positive, link inertias
  PD, and so M(q) is PD along every path.
- **Regularized by what the data supports.** A Gaussian prior: ``theta ~ N(0, s^2)``
  (``s = prior_scale``, a relative change), viscous friction ``~ N(nominal, (s tau_rms /
  qd_rms)^2)``, Coulomb ``~ N(nominal, (s tau_rms)^2)``, armature ``~ N(nominal, (s
  tau_rms / qdd_rms)^2)`` per joint and the lag ``~ N(0, (s LAG_SCALE)^2)``. The data term
  weighs joint j by ``g / sigma_j^2``: ``sigma_j`` its residual torque sigma, profiled out
  (the empirical Bayes fixed point ``sigma_j^2 = RSS_j / N``, floored at SIGMA_FLOOR of the
  RMS torque: :mod:`.posterior`), ``g`` the filter's noise gain (filtered samples are
  correlated over ~1/g samples; 1 unfiltered). Where the data is informative it rules;
  where it is silent, or the model cannot explain it (large sigma), the nominal stays. The
  MAP is found by a bounded Newton method in the inertial parameters (:mod:`.posterior`);
  each fit starts from its own last estimate (each held-out fit from its previous one,
  the estimate from the last estimate).
- **Friction away from rest.** Where a joint with a clear dry friction (its Coulomb
  friction above DRY_FRACTION of its RMS torque) moves faster than MOVING_VELOCITY in a
  record, its samples slower than that weigh 0 in its torque row: near rest a dry friction
  is not a smooth law of the velocity. A joint that stays near rest keeps its samples;
  where its RMS velocity stays within its Coulomb width, ``b qd`` and ``(b v) tanh(qd /
  v)`` are one column and the slope at rest is kept as the Coulomb friction (a joint held
  at rest against a torque is held by dry friction), and its armature is held at the
  nominal (its accelerations are its friction's dynamics at rest, not its drive's).
- **Never raises on bad data** except ``ValueError`` for a malformed record; a numerical
  failure yields the nominal model with a reason (:attr:`Estimate.reason`).

What the model cannot represent (a joint spring, a dry friction whose stick is soft, the
integration of the true arm) is left to the measured-endpoint correction of the learner.

**Validation before use** (for the learner):
``check = identification.validated_model(settings, trials)`` with ``trials`` a sequence of
``(problem, trial)`` pairs (a PointToPoint problem and the TrialResult measured for its
``trial.theta``, with ``trial.record``). The identified plant and the nominal model are
each run in the closed loop (``settings.run(problem, plant, trial.theta)``: the nominal
controller driving the plant), and their joint paths compared with the measured ones;
the identified plant is simulated as the digital controller's arm is (the torque held over
each control period) either by the step or by RK4 (robot.INTEGRATORS), and the one
predicting the trials better is kept. ``check.plant`` is the identified RobotModel if its
RMS path error [rad] is below the nominal model's, else None; ``check.reason`` says why not;
``check.identified_error`` and ``check.nominal_error`` [rad] are the figures.
:func:`validate` does the same for any plant.

Pure numpy, scipy and Pinocchio: no ROS here.
"""

import copy
import hashlib
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar

from ..model.robot import INTEGRATORS, RobotModel
from ..sim.true_robot import TrueRobot
from . import posterior
from .inertial import _BODY, _nominal_factor, is_physical
from .normals import Normals, lag_weights
from .signals import LAG_CANDIDATES, SIGNALS, filtered_signals, lag_rates, raw_signals
from .validation import Validation, validate


# The prior's sigma of the bodies' log-Cholesky coordinates (and, in units of the RMS torque
# and motion, of friction and armature): a body's pseudo-inertia changed by a factor
# e^(2 x 0.3) = 1.8 at one sigma, which covers CAD inertias tens of per cent off and a
# payload of a fraction of the link. Where the records do not determine a parameter (a planar
# arm's out-of-plane inertias, a link's mass apart from its first moment) the prior sets it
# and the plans are made on the whole model: 1 (a factor 7.4 at one sigma) let such
# parameters wander for a negligible gain in fit. bench robust (2 x 40 goals and cases,
# the MAP converged): 258 trials to the tolerance in all with 1, 245 with 0.3 (the
# unconverged solver before it: 245), the next trial's torques predicted alike (median
# relative misfit 3.22e-6 both, planar4).
PRIOR_SCALE = 0.3
LAG_SCALE = 0.05  # [s] the prior's sigma of the torque lag (times prior_scale): the drives'
# lags are a few to tens of ms (LAG_CANDIDATES), so 50 ms is a loose prior
# [rad/s] the widths v of tanh(qd / v) a joint's Coulomb friction is fitted with, besides
# the nominal's (robot.COULOMB_VELOCITY, 0.01 rad/s): a dry friction reverses over a velocity
# range between a sharp stick (1e-4 rad/s, below any joint's speed in a trial but near its
# reversals) and a soft one (0.03 rad/s), in steps of about 3x: finer steps change the
# fitted torque by less than the records' noise
COULOMB_WIDTHS = (1e-4, 3e-4, 1e-3, 3e-3, 3e-2)
# Another Coulomb width than the nominal's replaces it only where its RMS residual is at
# least 10 % lower (its residual sum of squares 19 % lower): the fits of noisy, filtered
# records differ between widths by chance by a few per cent, which must not switch the law;
# on exact records the width that matches the robot fits by a far larger factor than 10 %,
# so the margin costs nothing there.
LAW_MARGIN = 0.1
SIGMA_FLOOR = 1e-6  # a joint's residual sigma is never taken below this of its RMS torque:
# the weights 1 / sigma^2 stay finite on an exact fit (double precision's residuals of a
# regression are ~1e-12 of the torque; 1e-6 is well above and far below any real noise)
HOLD_OUT_BLOCK = 0.25  # [s] the records are cut into blocks this long, alternately fitted
# and held out: longer than the filter's window (0.15 s) so that a held-out block's
# filtered noise is nearly independent of its fitted neighbours', short enough that both
# halves cover every phase of a 1 s trial (its start, its motion and its stop)
# A fit's gain below this fraction of the torques' sum of squares is rounding, not data:
# double precision's residuals of these regressions are about 1e-12 of the torque, so 1e-8
# of the sum of squares (1e-4 in RMS) is far above them and far below any effect modelled.
ROUNDING = 1e-8
# [rad/s] a joint that moves faster than this in a record has its slower samples left out
# of its torque row: near rest a dry friction is not a smooth law of the velocity (stiction,
# presliding and the Stribeck effect: Armstrong-Helouvry, Dupont & Canudas de Wit,
# Automatica 30(7), 1994) and it changes within less than the records' 10 ms, so the
# model's law holds for the samples away from rest only.
# 0.05 rad/s is five times the nominal Coulomb width (tanh(5) = 1 - 9e-5: the friction is
# saturated there) and below 3 % of the joints' speeds in a 1 s trial (2 rad/s). A joint
# that never reaches it in a record keeps all its samples: at rest against a torque it
# tells its friction's slope at rest.
MOVING_VELOCITY = 0.05
AWAY_FROM_REST = '_moving'  # the suffix of a treatment without the samples near rest
# Samples near rest are left out only where that predicts the held-out torques away from
# rest with an RMS at least 10 % lower (a sum of squares 19 % lower) than every treatment
# keeping them: leaving data out must earn its keep beyond the few per cent by which fits
# of the same records differ by chance; an arm whose friction the model represents keeps
# every sample (they carry the accelerations from rest, which inform the inertias most).
REST_MARGIN = 0.1
# Samples near rest are left out only for the joints whose Coulomb friction (the least
# squares of every sample) exceeds this fraction of the joint's RMS torque: a joint without
# dry friction has a smooth law at rest, and leaving out its samples there only loses the
# accelerations from rest (a 10 ms lag was then identified as 9.47 ms for 9.0). 1 % is far
# above the Coulomb friction fitted to a frictionless arm's exact records (3e-4 of the
# torque: planar4 mild and lag_10ms, as recorded and at the midpoint) and below the dry
# friction of the Coulomb scenarios (0.06 and more on planar4 coulomb_0.5).
DRY_FRACTION = 0.01
# The inertias (rigid body and armatures) are estimated only where that predicts the
# held-out torques with an RMS at least 30 % lower (a sum of squares halved) than the
# nominal inertias with the friction and the lag estimated alone: the principle of
# parsimony in the choice of a model structure by cross-validation (Ljung, System
# Identification, 1999, sec. 16.4-16.5), forty-odd parameters against a handful. The held-out
# blocks are of the same trials as the fitted ones, so they share those trials' systematic
# misfit, and a new trial's motion is predicted by the inertias less well than they are.
# A record in which the arm barely moves (a dry friction holding it, the joints creeping)
# tells the friction and hardly the inertias, and what the friction law misses there the
# inertias absorb: planar4 with 2 N m of Coulomb friction, the first trial of the Table 2
# goals: the estimated inertias predict the held-out torques with an RMS 0-30 % lower than
# the nominal ones, or higher. An arm whose inertias differ from the nominal's predicts far
# better with them estimated (MuJoCo's planar4: an RMS 3-5 times lower; planar4 with 10 %
# more mass: 100 times and more), so the margin costs nothing there.
BODY_MARGIN = 0.3
NOMINAL_BODY = '_nominal_body'  # the suffix of a held-out score of the nominal rigid body
WARM_HELD = 'warm_held_'  # the state's key prefix of a held-out fit's last coordinates


# ------------------------------------------------------------ estimation
@dataclass(frozen=True)
class Estimate:
    """An identification: inertial parameters (10 per body), viscous [N m s/rad] and Coulomb
    [N m] friction and the armature [kg m^2] per joint, the residual torque sigma per joint
    [N m], the signal treatment used (one of SIGNALS), ``reason`` (empty when the estimate
    is usable; otherwise the values are the nominal ones), the actuators' first-order
    ``torque_lag`` [s] (one time constant for all joints), the Coulomb friction's width
    ``coulomb_velocity`` [rad/s] per joint, ``held_out``: each treatment's held-out
    misfit (:meth:`Identification._treatment`), ``away_from_rest``: whether the moving
    joints' samples near rest were left out (MOVING_VELOCITY), and ``rigid_body``: whether
    the rigid body's parameters were estimated (else they are the nominal's, BODY_MARGIN)."""

    inertial: np.ndarray
    viscous: np.ndarray
    coulomb: np.ndarray
    armature: np.ndarray
    sigma: np.ndarray
    signals: str
    reason: str
    torque_lag: float
    coulomb_velocity: np.ndarray
    held_out: dict
    away_from_rest: bool = False
    rigid_body: bool = True


class Identification:
    """Accumulates trial records of one robot and identifies its plant (module doc).

    ``prior_scale`` is the prior's standard deviation of the relative log-Cholesky
    coordinates and of friction in units of the joint's RMS torque (and RMS velocity);
    ``smoothing`` [s] is the filter window of :func:`~.signals.filtered_signals`;
    ``period`` [s] is the control period: a record's accelerations are the mean over one
    period (the ``'midpoint'`` treatment; 0: unknown, the treatment is not tried) and a lag
    within it is not resolved. Each joint's Coulomb width is the nominal's or one of
    ``coulomb_widths`` [rad/s] (:meth:`_laws`). Data are kept as per-joint normal equations
    per treatment, of the fitted and of the held-out blocks (each joint's Coulomb column once
    per width): memory
    does not grow with the records.
    """

    def __init__(self, nominal, prior_scale=PRIOR_SCALE, smoothing=0.15, period=0.0,
                 coulomb_widths=COULOMB_WIDTHS):
        if not isinstance(nominal, RobotModel):
            raise ValueError('nominal must be a RobotModel')
        for name, value in (('prior_scale', prior_scale), ('smoothing', smoothing)):
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f'{name} must be positive, got {value!r}')
        if not (np.isfinite(period) and period >= 0):
            raise ValueError(f'period must be finite and >= 0 [s], got {period!r}')
        if not all(np.isfinite(value) and value > 0 for value in coulomb_widths):
            raise ValueError(f'coulomb_widths must be > 0 [rad/s], got {coulomb_widths!r}')
        n = nominal.nq
        laws = [tuple(nominal.coulomb_velocity)] + [(float(v),) * n for v in coulomb_widths]
        # (laws, n): per joint the Coulomb width [rad/s]; distinct, the nominal's first
        self.coulomb_laws = np.array(list(dict.fromkeys(laws)))
        self.nominal = nominal
        self.prior_scale, self.smoothing = float(prior_scale), float(smoothing)
        self.period = float(period)
        parameters = nominal.inertial_parameters()
        self._factors = np.array([_nominal_factor(body)  # (bodies, 4, 4)
                                  for body in parameters.reshape(-1, _BODY)])
        self._friction_nominal = np.concatenate([np.maximum(nominal.viscous_friction, 0.0),
                                                 np.maximum(nominal.coulomb_friction, 0.0),
                                                 np.maximum(nominal.model.armature, 0.0)])
        self._tail_nominal = np.append(self._friction_nominal, 0.0)  # + lag rate 0
        model = nominal.model
        self._separable = np.ones(nominal.nq)  # armature columns: 0 on the fixed base's
        for j in range(1, model.njoints):
            if model.parents[j] == 0:
                self._separable[model.joints[j].idx_v:][:model.joints[j].nv] = 0.0
        self._base = len(parameters) + 3 * nominal.nq  # columns before the lag's
        self._coulomb_first = len(parameters) + nominal.nq  # the Coulomb columns
        self._width = self._base + len(LAG_CANDIDATES)
        self._signals = SIGNALS if period > 0 else tuple(s for s in SIGNALS
                                                         if s != 'midpoint')
        # the treatments: each signal treatment with every sample, and without the samples
        # near rest of the joints that move (MOVING_VELOCITY)
        self._treatments = tuple(signals + part for signals in self._signals
                                 for part in ('', AWAY_FROM_REST))
        # per treatment: the fitted and the held-out blocks
        self._data = {(treatment, part): self._normals() for treatment in self._treatments
                      for part in self._PARTS}
        self.records = 0
        self._cached = self._warm = None
        self._warm_held = {}  # per held-out fit (treatment and form): its last coordinates
        self._dry_joints = {}  # per signal treatment: the joints of a clear dry friction
        # per treatment: its fitted blocks' normals in the form found on them (_form) and
        # the held-out blocks' in that form (cached until the next add)
        self._held_forms = {}

    _PARTS = ('fitted', 'held')

    def _normals(self):
        return Normals(self.nominal.nq, self._width, len(self.coulomb_laws))

    def fingerprint(self):
        """A digest of what the accumulated data mean: the nominal robot (joints, inertial
        parameters, friction, armature) and the settings the normal equations depend on
        (the period, the filter, the lags and Coulomb widths regressed, the treatments);
        not the prior, which weighs the data only when they are estimated from."""
        digest = hashlib.sha256()
        digest.update(repr((self.nominal.joint_names, self.period, self.smoothing,
                            LAG_CANDIDATES, sorted(self._data))).encode())
        for values in (self.nominal.inertial_parameters(), self._friction_nominal,
                       self.coulomb_laws):
            digest.update(np.ascontiguousarray(values, dtype=float).tobytes())
        return digest.hexdigest()

    def state(self):
        """The accumulated data as named arrays (:meth:`restore` takes them back): each
        treatment's normal equations, the last estimate's coordinates and each held-out
        fit's (the starts of the next estimate)."""
        state = {'records': np.array(self.records)}
        for (signals, part), data in self._data.items():
            for name in Normals.ARRAYS:
                state[f'normals_{signals}_{part}_{name}'] = getattr(data, name)
            state[f'normals_{signals}_{part}_counts'] = np.array([data.samples,
                                                                  data.independent])
        if self._warm is not None:
            state['warm'] = self._warm
        for key, z in self._warm_held.items():
            state[f'{WARM_HELD}{key}'] = z
        return state

    def restore(self, state):
        """Take back the data of :meth:`state` of an identification with the same
        :meth:`fingerprint` (the caller checks it); ValueError if the arrays do not fit."""
        restored = {}
        try:
            for (signals, part), data in self._data.items():
                data = copy.copy(data)
                key = f'normals_{signals}_{part}'
                for name in Normals.ARRAYS:
                    value = np.array(state[f'{key}_{name}'], dtype=float)
                    if (value.shape != getattr(data, name).shape
                            or not np.all(np.isfinite(value))):
                        raise ValueError(f'identification data {name} of {signals} '
                                         f'does not fit')
                    setattr(data, name, value)
                samples, independent = state[f'{key}_counts']
                data.samples, data.independent = int(samples), float(independent)
                restored[signals, part] = data
            records = int(state['records'])
        except KeyError as error:
            raise ValueError(f'identification data lack {error}') from None
        warm = state.get('warm')
        self._data, self.records = restored, records
        self._warm = None if warm is None else np.array(warm, dtype=float)
        self._warm_held = {key[len(WARM_HELD):]: np.array(value, dtype=float)
                           for key, value in state.items() if key.startswith(WARM_HELD)
                           and np.shape(value) == np.shape(self._start())}
        self._cached, self._dry_joints, self._held_forms = None, {}, {}

    @property
    def samples(self):
        """Samples added so far (of the raw records)."""
        return self._data['raw', 'fitted'].samples + self._data['raw', 'held'].samples

    def rows(self, q, qd, qdd, law=0):
        """The regressor rows [Y(q, qd, qdd), diag(qd), diag(tanh(qd / v)), diag(qdd)] of one
        sample (n x (10 n_b + 3 n)); ``v`` the widths of :attr:`coulomb_laws` [``law``]."""
        qd, qdd = np.atleast_2d(qd), np.atleast_2d(qdd)
        coulomb = self._coulomb_columns(qd, [law])[..., 0]
        return self._rows(self.nominal.regressor(q, qd[0], qdd[0])[None], qd, qdd,
                          coulomb)[0]

    def _coulomb_columns(self, qd, laws):
        """Each joint's Coulomb column (K, n, len(laws)) for ``laws`` (indices into
        :attr:`coulomb_laws`) of K samples of the velocity [rad/s]."""
        return np.stack([np.tanh(qd / velocity) for velocity in self.coulomb_laws[list(laws)]],
                        axis=2)

    def _rows(self, inertial_rows, qd, qdd, coulomb):
        """The rows (K, n, 10 n_b + 3 n) of K samples (rows of qd, qdd and of the Coulomb
        columns ``coulomb``) from their inertial rows (K, n, 10 n_b)."""
        diagonal = np.eye(qd.shape[1])
        return np.concatenate([inertial_rows, qd[:, :, None] * diagonal,
                               coulomb[:, :, None] * diagonal,
                               (self._separable * qdd)[:, :, None] * diagonal], axis=2)

    def add(self, record):
        """Add a simulation.TrialRecord of this robot (module doc)."""
        t, q, qd, qdd, tau = raw_signals(record)
        if q.shape[1] != self.nominal.nq:
            raise ValueError(f'the record has {q.shape[1]} joints, the robot '
                             f'{self.nominal.nq}')
        held = self.nominal.inverse_dynamics(q[0], qd[0], np.zeros(len(q[0])))
        rates, half = lag_rates(t, tau, held), 0.5 * self.period
        treated = {'raw': (q, qd, qdd, tau, rates, 1.0)}
        if 'midpoint' in self._signals:  # the period's mean acceleration at its midpoint
            treated['midpoint'] = (q + half * qd + 0.5 * half * half * qdd, qd + half * qdd,
                                   qdd, tau, rates, 1.0)
        treated['filtered'] = filtered_signals(record, held, self.smoothing, rates)
        laws = range(len(self.coulomb_laws))
        for signals, (q, qd, qdd, tau, rates, gain) in treated.items():
            inertial = np.stack([self.nominal.regressor(*sample)
                                 for sample in zip(q, qd, qdd)])
            rows = np.concatenate([self._rows(inertial, qd, qdd, np.zeros_like(qd)), rates],
                                  axis=2)  # and the lag candidates'; the Coulomb columns:
            coulomb = self._coulomb_columns(qd, laws)
            block = max(1, int(round(HOLD_OUT_BLOCK / float(np.median(np.diff(t))))))
            held_out = (np.arange(len(tau)) // block) % 2 == 1
            # without the samples near rest: each joint's slower than MOVING_VELOCITY, where
            # it moves in this record, weigh 0 in its row
            moving = np.abs(qd) >= MOVING_VELOCITY
            weight = (moving | ~np.any(moving, axis=0)).astype(float)
            for treatment, w in ((signals, np.ones_like(weight)),
                                 (signals + AWAY_FROM_REST, weight)):
                for part, kept in (('fitted', ~held_out), ('held', held_out)):
                    self._data[treatment, part].add(
                        (rows * w[:, :, None])[kept], (tau * w)[kept], (qd * w)[kept],
                        (qdd * w)[kept], gain, (coulomb * w[:, :, None])[kept])
        self.records += 1
        self._cached, self._dry_joints, self._held_forms = None, {}, {}

    def estimate(self):
        """The :class:`Estimate` from all records added so far (cached until the next add)."""
        if self.samples == 0:
            raise ValueError('no data: add a trial record first')
        if self._cached is None:
            self._cached = self._estimate()
        return self._cached

    def _map(self, data, z, lag, held=None, warm=False):
        """The MAP estimate (:func:`~.posterior.maximum`) from ``z`` on ``data`` (normals
        with one lag column): (z, x, residual variance per joint [N^2 m^2], its floor);
        without ``lag`` its rate (the last coordinate) is held at 0; the coordinates where
        ``held`` (a mask over z, or None) is true are held at the prior's centre (the
        nominal); ``warm``: z is this fit's estimate from fewer records."""
        tau_rms = np.maximum(np.sqrt(data.energy / data.samples), 1e-6)
        qd_rms = np.maximum(np.sqrt(data.qd_energy / data.samples), 1e-6)
        qdd_rms = np.maximum(np.sqrt(data.qdd_energy / data.samples), 1e-6)
        friction_scale = np.concatenate([tau_rms / qd_rms, tau_rms, tau_rms / qdd_rms,
                                         [LAG_SCALE]])
        floor = (SIGMA_FLOOR * tau_rms) ** 2
        used = slice(None) if lag else slice(0, -1)
        split = _BODY * len(self._factors)
        centre = np.concatenate([np.zeros(split), self._tail_nominal])[used]
        free = np.ones(len(centre), dtype=bool)
        if held is not None:
            free &= ~np.asarray(held, dtype=bool)[used]
        start = np.where(free, z[used], centre)
        normals = (data.normal[:, used, used], data.moment[:, used], data.energy,
                   data.samples, data.independent)
        sigma = (self.prior_scale * friction_scale)[:len(centre) - split]
        # from a cold start, first the MAP with the weights of the start's residuals (its
        # data term a quadratic), then the profiled posterior's from there: from a start
        # far from an exact fit the profiled term's Gauss-Newton steps take the residual
        # variances toward their floor by a few per cent each (exact records of planar4:
        # 100 steps not enough), the weighted fit takes them near it at once; a warm start
        # (this fit from fewer records) is near it already
        if not warm:
            variance = data.residual_variance(posterior.parameters_of(self._factors, z))
            weights = data.independent / data.samples / (variance + floor)
            start = posterior.maximum(normals, self._factors, start, self.prior_scale,
                                      centre[split:], sigma, floor, free, weights=weights)
        z = posterior.maximum(normals, self._factors, start, self.prior_scale,
                              centre[split:], sigma, floor, free)
        z = z if lag else np.append(z, 0.0)
        x = posterior.parameters_of(self._factors, z)
        return z, x, data.residual_variance(x), floor

    def _nominal_estimate(self, signals, reason, held_out=None):
        n = self.nominal.nq
        friction = self._friction_nominal
        return Estimate(self.nominal.inertial_parameters(), friction[:n], friction[n:2 * n],
                        friction[2 * n:], np.full(n, np.nan), signals, reason, 0.0,
                        self.nominal.coulomb_velocity.copy(), held_out or {})

    def _with_lag(self, data):
        """(normals, misfit, lag weights): ``data`` with the lag's rate column of the lag
        [s] whose regression fits best (relative misfit): the best of LAG_CANDIDATES, refined
        between its neighbours (:func:`lag_weights` interpolates the columns)."""
        fits, grid = data.lag_fits(self._base)

        def misfit(log_lag):
            return fits(lag_weights(np.exp(log_lag)))

        logs = np.log(LAG_CANDIDATES)
        k = int(np.argmin(grid))
        refined = minimize_scalar(misfit, bounds=(logs[max(k - 1, 0)],
                                                  logs[min(k + 1, len(logs) - 1)]),
                                  method='bounded', options={'xatol': 1e-4})
        log_lag, fit = (refined.x, refined.fun) if refined.fun < grid[k] else (logs[k], grid[k])
        weights = lag_weights(np.exp(log_lag))
        return data.combined(self._base, weights), fit, weights

    def _form(self, data, filtered):
        """(each joint's Coulomb law, normals with those laws and the best lag column, that
        column's lag weights) of ``data``: the laws (:meth:`_laws`) with the lag that fits
        best at the nominal laws, then the lag searched anew with those laws."""
        first, nominal = self._coulomb_first, np.zeros(self.nominal.nq, dtype=int)
        searched = self._with_lag(data.with_coulomb(first, nominal))
        laws = self._laws(data, searched[2], filtered)
        if np.any(laws != nominal):  # else the search with those laws is the one made
            searched = self._with_lag(data.with_coulomb(first, laws))
        return laws, searched[0], searched[2]

    def _all(self, treatment):
        """The normal equations of every sample of one treatment (:meth:`_part`)."""
        return self._part(treatment, 'fitted').plus(self._part(treatment, 'held'))

    def _part(self, treatment, part):
        """The normal equations of one treatment's ``part`` ('fitted' or 'held'): a
        treatment away from rest takes its rows away from rest for the joints with a clear
        dry friction (:meth:`_dry`) and every sample for the others."""
        signals = treatment.removesuffix(AWAY_FROM_REST)
        every = self._data[signals, part]
        if treatment == signals:
            return every
        return every.joints_of(self._data[treatment, part], self._dry(signals))

    def _dry(self, signals):
        """Which joints have a clear dry friction in the records of ``signals``: a Coulomb
        friction above DRY_FRACTION of the joint's RMS torque in the least squares of every
        sample (the nominal widths, the lag that fits best). Cached until the next add."""
        if signals not in self._dry_joints:
            data = self._all(signals)
            nominal = np.zeros(self.nominal.nq, dtype=int)
            normals = self._with_lag(data.with_coulomb(self._coulomb_first, nominal))[0]
            first = self._coulomb_first
            coulomb = normals.least_squares()[first:first + self.nominal.nq]
            rms = np.sqrt(data.energy / max(data.samples, 1))
            self._dry_joints[signals] = coulomb > DRY_FRACTION * rms
        return self._dry_joints[signals]

    def _start(self):
        """The coordinates an estimate starts from: the last estimate's, else the nominal."""
        return self._warm if self._warm is not None else np.concatenate(
            [np.zeros(_BODY * len(self._factors)), self._tail_nominal])

    def _held_out(self, treatment, body=True):
        """The held-out misfit of one treatment (module doc): the MAP estimate of its form
        (without ``body``, the inertias held at the nominal's, :meth:`_held`) on the
        fitted blocks, the held-out blocks' mean square residual away from rest (the
        samples that every treatment of these signals predicts) per joint relative to its
        mean square torque, summed, referred to unfiltered samples (divided by the noise
        gain); None where a part has no samples."""
        signals = treatment.removesuffix(AWAY_FROM_REST)
        fitted = self._data[treatment, 'fitted']
        held = self._data[signals + AWAY_FROM_REST, 'held']
        if fitted.samples == 0 or held.samples == 0:
            return None
        if treatment != signals and not np.any(self._dry(signals)):
            return None  # no joint's rows differ: not a treatment
        if treatment not in self._held_forms:  # the same for both forms of the model
            if treatment != signals:
                fitted = self._part(treatment, 'fitted')
            laws, normals, weights = self._form(fitted, signals == 'filtered')
            heard = held.with_coulomb(self._coulomb_first, laws).combined(self._base, weights)
            self._held_forms[treatment] = normals, heard
        normals, heard = self._held_forms[treatment]
        nominal = None if body else self._held(np.zeros(self.nominal.nq, dtype=bool), True)
        key = treatment + ('' if body else NOMINAL_BODY)
        z, x = self._map(normals, self._warm_held.get(key, self._start()), True, nominal,
                         key in self._warm_held)[:2]
        self._warm_held[key] = z
        mean_square = np.maximum(heard.energy / heard.samples, 1e-300)
        relative = heard.residual_variance(x) / mean_square
        return float(np.sum(relative) / (held.independent / held.samples))

    def _treatment(self):
        """(treatment, held-out misfit per treatment): the treatment that predicts the
        held-out torques best (module doc), a treatment without the samples near rest only
        where it predicts better than every treatment with them by REST_MARGIN and those do
        not fit to ROUNDING; raw with records too short to split."""
        scores = {treatment: self._held_out(treatment) for treatment in self._treatments}
        known = {name: score for name, score in scores.items() if score is not None}
        if not known:
            return 'raw', scores
        every = {name: score for name, score in known.items()
                 if not name.endswith(AWAY_FROM_REST)}
        best = min(known, key=known.get)
        if every and (known[best] > (1.0 - REST_MARGIN) ** 2 * min(every.values())
                      or min(every.values()) < ROUNDING):  # an exact fit keeps every sample
            best = min(every, key=every.get)
        return best, scores

    def _laws(self, data, weights, filtered=False):
        """Each joint's Coulomb law (indices into :attr:`coulomb_laws`): first one width for
        all joints, the nominal's unless another fits better by LAW_MARGIN (relative
        misfit); then joint by joint, twice over the joints, another width where it fits
        better by that margin (the joint's RMS residual that much lower, were the whole gain
        in the regression its own), each gain more than ROUNDING of the torques' sum of
        squares. A joint alone first would be misled by the others' wrong widths.
        ``filtered`` signals smooth the friction's sign change, which a softer width than
        the robot's then fits: there one width is chosen for all joints at once, among the
        nominal's and the sharper ones."""
        first, base, n = self._coulomb_first, self._base, self.nominal.nq
        laws = np.zeros(n, dtype=int)
        enough = 1.0 - (1.0 - LAW_MARGIN) ** 2  # of a residual sum of squares
        fits, _ = data.law_fits(first, base, weights, laws, np.arange(n))
        if filtered:
            fits = np.where(np.all(self.coulomb_laws <= self.coulomb_laws[0], axis=1),
                            fits, np.inf)
        best = int(np.argmin(fits))
        if fits[0] - fits[best] > max(enough * fits[0], ROUNDING * np.sum(data.energy)):
            laws[:] = best
        for _ in range(0 if filtered else 2):
            changed = False
            for joint in range(n):
                fits, own = data.law_fits(first, base, weights, laws, [joint])
                law = int(np.argmin(fits))
                gain = fits[laws[joint]] - fits[law]
                if gain > max(enough * own[joint], ROUNDING * np.sum(data.energy)):
                    laws[joint], changed = law, True
            if not changed:
                break
        return laws

    def _rigid_body(self, treatment, scores):
        """Whether the rigid body is estimated for ``treatment`` (BODY_MARGIN): its held-out
        misfit (``scores``) against that of the nominal rigid body, which is added to
        ``scores`` under the treatment's name with NOMINAL_BODY."""
        estimated = scores.get(treatment)
        if estimated is None:
            return True
        nominal = self._held_out(treatment, body=False)
        scores[treatment + NOMINAL_BODY] = nominal
        return not (nominal is not None and estimated > (1.0 - BODY_MARGIN) ** 2 * nominal)

    def _held(self, resting, body=False):
        """The mask over the coordinates z held at the nominal: the armatures of the
        ``resting`` joints (their RMS velocity within their Coulomb width) and, with
        ``body``, the inertias (the rigid body's coordinates and every armature: the
        nominal-inertia form, BODY_MARGIN). A joint that dry friction keeps near rest
        accelerates by its friction's dynamics at rest, not by its drive's inertia: its
        data do not tell its armature (planar4 with 2 N m of Coulomb friction: 0.1 kg m^2
        fitted on joints that never left 0.01 rad/s)."""
        n, split = self.nominal.nq, _BODY * len(self._factors)
        held = np.zeros(split + 3 * n + 1, dtype=bool)
        held[:split] = body
        held[split + 2 * n:split + 3 * n] = np.asarray(resting, dtype=bool) | body
        return held

    def _estimate(self):
        """Empirical Bayes MAP of the treatment that predicts the held-out torques best."""
        n, signals = self.nominal.nq, 'raw'
        if not all(np.all(np.isfinite(getattr(data, name))) for data in self._data.values()
                   for name in Normals.ARRAYS):
            return self._nominal_estimate(signals, 'identification failed: the regression '
                                                   'sums overflow (records out of range)')
        scores, treatment = {}, signals
        try:
            treatment, scores = self._treatment()
            signals = treatment.removesuffix(AWAY_FROM_REST)
            laws, data, _ = self._form(self._all(treatment), signals == 'filtered')
            velocity = self.coulomb_laws[laws, np.arange(n)]
            rms = np.sqrt(data.qd_energy / data.samples)
            slow = rms < velocity
            body = self._rigid_body(treatment, scores)
            held = self._held(slow, body=not body)
            start = self._start()
            z, x, variance, floor = self._map(data, start, True, held, self._warm is not None)
            if x[-1] <= self.period:  # a lag within one period is not resolved: none
                z, x, variance, floor = self._map(data, start, False, held)
        except (np.linalg.LinAlgError, ValueError, FloatingPointError) as error:
            return self._nominal_estimate(signals, f'identification failed: {error}', scores)
        split = len(x) - 3 * n - 1
        if not (np.all(np.isfinite(x)) and is_physical(x[:split])):
            return self._nominal_estimate(signals, 'identification failed: no physical '
                                                   'estimate found', scores)
        self._warm = z  # the next estimate starts here
        viscous, coulomb, armature = x[split:split + n], x[split + n:split + 2 * n], \
            x[split + 2 * n:split + 3 * n]
        # a joint kept within tanh's linear zone (its RMS velocity below the width) cannot
        # tell b qd from (b v) tanh(qd / v): the data fix the sum of their slopes at rest,
        # not the share of each; a joint held at rest against a torque is held by dry
        # friction (a viscous one holds nothing at rest), so there the slope is kept as the
        # Coulomb friction
        return Estimate(x[:split], np.where(slow, 0.0, viscous),
                        np.where(slow, coulomb + velocity * viscous, coulomb),
                        armature, np.sqrt(variance + floor), signals, '',
                        max(float(x[-1]), 0.0), velocity, scores, treatment != signals,
                        body)

    def model(self):
        """The identified plant as a RobotModel (the nominal one when identification fails)."""
        estimate = self.estimate()
        return self.nominal.with_inertial_parameters(
            estimate.inertial, estimate.viscous, estimate.coulomb, estimate.armature,
            estimate.coulomb_velocity)

    def predictor(self, integrator=INTEGRATORS[0]):
        """The identified robot as the closed loop is simulated on: :meth:`model` integrated
        by ``integrator`` (robot.INTEGRATORS), with the identified torque lag (a
        true_robot.TrueRobot of that lag alone) when it has one."""
        lag = self.estimate().torque_lag
        model = self.model().with_integrator(integrator)
        # the closed loop's step applies a fraction of each command at once (true_robot's
        # lag: tau_a <- a tau_a + (1 - a) tau per step h): the continuous lag L advanced by
        # one step, which is a continuous lag of L - h to first order; so the continuous
        # lag identified is simulated as the step's lag of L + h
        simulated = lag + self.period
        return TrueRobot(model, {'torque_lag': simulated}) if lag > 0 else model

    def validated_model(self, settings, trials):
        """:func:`validate` of the identified :meth:`predictor` on ``trials`` ((problem,
        TrialResult) pairs), simulated as the recorded trials are best predicted (by the
        step or by RK4, the torque held over each control period); a failed estimate gives
        ``plant=None`` with its reason."""
        estimate = self.estimate()
        if estimate.reason:
            return Validation(None, estimate.reason, np.nan, np.nan)
        return validate(settings, [self.predictor(integrator) for integrator in INTEGRATORS],
                        trials)
