"""Computed-torque simulation of one trial (Lunde & Balchen 1989, eqns 2 and 16).

The controller holds a model of the robot (``controller``) and applies
``tau = M^(q) u + n^(q, qd)`` with ``u`` the feedforward acceleration plus optional PD
feedback on the reference; the plant (``plant``, the "true" robot) may differ. Integration
is at a fixed step with the torque held over each step (a digital controller): the
feedforward over a step is the reference's mean acceleration ``(v(t+h) - v(t)) / h``, so a
matched model reproduces the reference velocity exactly at the step instants and the
position to O(h^2) per step (about 2e-7 rad after a 1 s trial at 1 ms). The plant's
Coulomb friction, too stiff for an explicit step on light joints, is integrated implicitly
(the Coulomb step, :func:`simulate`); a controller that knows it compensates it at the
velocity it measures, so it then lags by O(h) (1.4e-3 rad after a 1 s planar4 trial at
1 ms). :class:`Effects` adds what a real robot has (actuator lag and delay, sensor noise:
the controller then acts on what it measures, its velocity low-passed by the velocity
filter), and the plant may be integrated by another engine
(:class:`~paramlearn_ros.core.sim.true_robot.MujocoPlant`); a result keeps the measured values and
the ground truth apart.

The step loop is C++ (``_rollout.cpp``, built by ``make``, calling Pinocchio and MuJoCo
directly); everything before and after it is numpy here. No ROS here.
"""

import functools
from dataclasses import dataclass

import numpy as np

from ..model.robot import AXES, RobotModel

from .compiled import rollout as _rollout


def _numpy_tanh():
    """np.tanh's float64 strided loop, for _rollout (numpy's SIMD tanh differs from the C
    library's by an ulp for about a quarter of the arguments)."""
    double = np.dtype(float)
    _, call = np.tanh._resolve_dtypes_and_context((double, double))
    np.tanh._get_strided_loop(call, fixed_strides=(double.itemsize, double.itemsize))
    return call


_TANH = _numpy_tanh()


@dataclass(frozen=True)
class Reference:
    """A feedforward trajectory: knot times [s] and positions, velocities, accelerations
    per knot (rows in the robot's joint order), as carried by a JointTrajectory."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float)
        if t.ndim != 1 or len(t) < 2:
            raise ValueError('a reference needs at least two knots')
        if not np.all(np.isfinite(t)) or t[0] < 0 or np.any(np.diff(t) <= 0):
            raise ValueError('knot times must be finite, non-negative and strictly increasing')
        for name in ('q', 'qd', 'qdd'):
            value = np.ascontiguousarray(getattr(self, name), dtype=float)  # rows gathered
            if value.shape[0] != len(t) or value.ndim != 2:
                raise ValueError(f'{name} must have one row per knot')
            if not np.all(np.isfinite(value)):
                raise ValueError(f'{name} must be finite')
            object.__setattr__(self, name, value)
        object.__setattr__(self, 't', t)
        if not (self.q.shape == self.qd.shape == self.qdd.shape):
            raise ValueError('positions, velocities and accelerations differ in size')

    @property
    def duration(self):
        return float(self.t[-1])

    def sample(self, times):
        """Positions and velocities at ``times`` by cubic Hermite interpolation of (q, qd)
        on each knot interval, held constant before the first and after the last knot."""
        times = np.asarray(times, dtype=float)
        index, h, position, velocity = _hermite_basis(self.t.tobytes(), times.tobytes())
        span = np.diff(self.t)[:, None]  # [s] per interval: h of the rows that fall in it
        ends = np.concatenate([self.q[:-1], self.qd[:-1] * span, self.q[1:],
                               self.qd[1:] * span], axis=1)
        ends = ends.reshape(len(self.t) - 1, 4, -1).take(index, axis=0)  # q0, h qd0, q1, h qd1
        return (np.einsum('kb,kbj->kj', position, ends),
                np.einsum('kb,kbj->kj', velocity, ends) / h)


@functools.lru_cache(maxsize=16)
def _hermite_basis(knots, times):
    """The cubic Hermite basis at ``times`` between ``knots`` (both float64 bytes): interval
    index, interval length [s] (a column), and one row per time (read-only) of the basis
    (h00, h10, h01, h11) of (q0, h qd0, q1, h qd1) and of its derivative in s. A simulator's
    trials share their knots and steps: computed once for them."""
    knots = np.frombuffer(knots)
    times = np.clip(np.frombuffer(times), knots[0], knots[-1])
    index = np.clip(np.searchsorted(knots, times, side='right') - 1, 0, len(knots) - 2)
    start = knots.take(index)
    h = (knots.take(index + 1) - start)[:, None]
    s = ((times - start)[:, None]) / h
    s2, s3 = s ** 2, s ** 3
    basis = np.hstack([2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2])
    slopes = np.hstack([6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s])
    for array in (index, h, basis, slopes):
        array.flags.writeable = False
    return index, h, basis, slopes


@dataclass
class TrialRecord:
    """What the simulator measured over a trial, one row per step (decimated)."""

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    tau: np.ndarray


@dataclass
class SimulationResult:
    """A trial: what the controller measured (``q_final``, ``qd_final``, ``endpoint`` on the
    task axes, ``tip`` in 3-D, ``record``) and the ground truth (``true_*``, the limit
    violations). Without :class:`Effects` the measured values are the true ones."""

    q_final: np.ndarray
    qd_final: np.ndarray
    endpoint: np.ndarray
    record: TrialRecord
    limit_violations: list  # human-readable, empty when none
    tip: np.ndarray
    true_q_final: np.ndarray
    true_qd_final: np.ndarray
    true_endpoint: np.ndarray
    true_tip: np.ndarray


VELOCITY_FILTER = 50.0  # [Hz], the controller's default velocity filter (README measures it)


@dataclass(frozen=True)
class Effects:
    """What makes a trial like one on a real robot (all off by default).

    ``torque_lag`` [s]: the applied torque follows the command through a first-order lag,
    discretised per step, ``tau_a <- a tau_a + (1 - a) tau_c``, ``a = exp(-h / lag)``,
    starting from the model's holding torque ``n^(q0, qd0)``; ``torque_delay`` [s]: the
    command reaches the joints that much later (rounded to whole steps; the holding torque
    before). ``encoder_noise`` [rad]: sigma of the measured positions; the controller then
    acts on them and on a velocity estimate, the backward difference of the encoder
    ``qd_m[k] = (q_m[k] - q_m[k-1]) / h`` (``qd_m[0] = qd0``) low-passed by the velocity
    filter at ``velocity_filter`` [Hz] (0: the raw difference; below the Nyquist frequency
    ``1 / (2 dt)``): the critically damped second-order low-pass ``w^2 / (s + w)^2``,
    ``w = 2 pi velocity_filter`` (gain 1/2 at the cutoff, -3 dB at 0.644 of it, no
    overshoot, low-frequency lag ``2 / w`` [s]), discretised as two matched first-order
    stages ``y <- a y + (1 - a) x``, ``a = exp(-w h)`` (``h`` the step since the last
    sample), unit gain at DC, starting at rest at ``qd0``. The record keeps the raw signals:
    ``qd_m`` and the acceleration ``(qd_m[k+1] - qd_m[k]) / h`` (the central second
    difference), unlagged for offline identification. Without encoder noise the state is
    measured exactly (and ``velocity_filter`` does nothing). ``torque_noise``: relative
    sigma of the recorded torque, a noisy reading of the command (the joints get the exact
    command).
    ``endpoint_noise`` [m]: sigma per axis of the measured tip. The noise is drawn from
    ``noise_seed`` and ``trial_index`` (deterministic).
    """

    torque_lag: float = 0.0
    torque_delay: float = 0.0
    encoder_noise: float = 0.0
    torque_noise: float = 0.0
    endpoint_noise: float = 0.0
    noise_seed: int = 0
    trial_index: int = 0
    velocity_filter: float = VELOCITY_FILTER

    def __post_init__(self):
        for name in ('torque_lag', 'torque_delay', 'encoder_noise', 'torque_noise',
                     'endpoint_noise', 'velocity_filter'):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f'{name} must be finite and >= 0, got {value!r}')
        if self.noise_seed < 0 or self.trial_index < 0:
            raise ValueError('noise_seed and trial_index must be >= 0')

    def noise(self, steps, n):
        """(encoder [rad], relative torque, endpoint [m]) noise of a trial of ``steps``,
        each None when its sigma is 0; the three streams are independent."""
        sigmas = (self.encoder_noise, self.torque_noise, self.endpoint_noise)
        if not any(sigmas):
            return None, None, None
        streams = np.random.SeedSequence((int(self.noise_seed), int(self.trial_index))).spawn(3)
        return tuple(sigma * np.random.default_rng(stream).standard_normal(shape) if sigma
                     else None for sigma, stream, shape in
                     zip(sigmas, streams, ((steps + 1, n), (steps, n), 3)))


def simulate(controller, plant, reference, q0, qd0, dt=1e-3, kp=0.0, kd=0.0,
             record_every=1, check_limits=True, effects=None):
    """Run one trial; returns a :class:`SimulationResult`.

    ``controller`` is a :class:`~paramlearn_ros.core.model.robot.RobotModel`; ``plant`` is one
    of the same joints or a :class:`~paramlearn_ros.core.sim.true_robot.MujocoPlant` (the
    MuJoCo engine: ``model``, ``data``, the ``dofs`` of the joints and their ``coulomb``
    friction [N m], with the RobotModel's limits, ``joint_names``, ``check_q`` and
    ``tip_position``). ``kp`` [1/s^2] and ``kd`` [1/s] are PD gains on the reference, acting
    on the measured state like
    the computed torque. Torques beyond the plant's effort limits are saturated and
    reported, like joint positions outside the limits. ``effects`` (:class:`Effects`) adds
    actuator dynamics and sensor noise.

    A RobotModel plant steps ``q += h qd + h^2/2 qdd``, ``qd += h qdd`` with the torque held
    and ``qdd`` from eqn (2) at the step's start (ABA), its viscous friction at ``qd``; with
    Coulomb friction, that term at the step's end velocity, so the record then satisfies
    ``tau_k = M(q_k) qdd_k + n(q_k, qd_k) + b qd_k + c s((qd_{k+1} + l qdd_k) / v)`` per
    joint (``v`` its ``coulomb_velocity``, ``l`` its ``coulomb_lead``, 0 unless identified: a
    friction that acts on the velocity a time ``l`` ahead, and ``s`` its ``coulomb_shape``,
    tanh or clip: a dry friction whose stick is soft, as MuJoCo's friction loss; a MuJoCo
    plant's Coulomb friction is tanh at COULOMB_VELOCITY).
    The record's ``qdd`` is the step's acceleration. A RobotModel whose ``integrator`` is
    ``'rk4'`` (a continuous arm under the digital controller) takes a classical Runge-Kutta
    step of the held torque, its viscous friction in each stage, its Coulomb friction that
    of the Coulomb step below at the step's end velocity, held; its ``qdd`` is the step's
    mean acceleration. A MuJoCo plant takes one ``mj_step``
    of the held torque less its Coulomb friction at the step's start; its ``qdd`` is the
    step's mean acceleration.

    The Coulomb step solves, with ``drive`` the held torque less the viscous friction,

        M(q) qdd + n(q, qd) + c s((qd + (h + l) qdd) / v) = drive   [N m]

    (backward Euler in the friction; below for s = tanh, clip alike with the potential
    y^2 / 2 inside its linear zone and |y| - 1/2 outside, and slope 1 or 0). Explicitly,
    the smoothed friction is a damping ``c / v`` (50 N m s/rad for 0.5 N m), far too stiff
    for a 1 ms step on a light joint (``h c / (v M) > 2``: its velocity flips sign every
    step); implicitly a joint held by less than ``c`` stays, creeping at ``v atanh(tau /
    c)``, and a moving one comes to rest. The equation is the gradient of the strictly
    convex ``1/2 a'Ma - (drive - n)'a + sum(c v / g log cosh((qd + g a) / v))`` in ``a =
    qdd``, ``g = h + l``, so Newton's method (Hessian ``M + g diag(c / v sech^2)``, one ABA
    on a copy of the model whose armature holds ``g c / v sech^2``) with a backtracking line
    search converges from anywhere; it starts at the last step's ``qdd`` and stops at a
    residual (2-norm) of 1e-12 of the torques, about 2 iterations per step
    in trials, up to 16 from random states (FloatingPointError after 50).
    """
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError('dt must be positive')
    n = plant.nq
    if reference.q.shape[1] != n or controller.nq != n:
        raise ValueError(f'reference and models must have {n} joints')
    effects = effects or Effects()
    steps = max(1, int(round((reference.duration - reference.t[0]) / dt)))
    times = reference.t[0] + dt * np.arange(steps + 1)
    times[-1] = reference.duration
    q_ref, qd_ref = reference.sample(times)
    # Every step's state is kept (a few kB) so that the loop does only the dynamics; the
    # limit checks and the decimated record are taken from the arrays afterwards.
    q_all, qd_all = np.empty((steps + 1, n)), np.empty((steps + 1, n))
    qdd_all, tau_all = np.empty((steps, n)), np.empty((steps, n))
    q_all[0], qd_all[0] = plant.check_q(q0), np.asarray(qd0, dtype=float)
    effort = np.where(plant.effort_limit > 0, plant.effort_limit, np.inf).astype(float)
    h_all = np.diff(times)
    encoder_noise, torque_noise, endpoint_noise = effects.noise(steps, n)
    spec = {
        'steps': steps, 'n': n, 'h': h_all, 'q_ref': q_ref, 'qd_ref': qd_ref,
        'feedforward': np.diff(qd_ref, axis=0) / h_all[:, None],
        'kp': float(kp), 'kd': float(kd), 'feedback': bool(kp != 0.0 or kd != 0.0),
        'effort': effort, 'saturate': bool(check_limits and np.any(np.isfinite(effort))),
        'lower': _floats(plant.lower, n), 'upper': _floats(plant.upper, n),
        'beyond': np.zeros((2, n)),  # steps beyond the effort and position limits
        'controller': controller.model,
        'coulomb_velocity': _floats(controller.coulomb_velocity, n),
        'coulomb_saturated': _floats(controller.coulomb_saturated, n),
        'plant_coulomb_velocity': _floats(plant.coulomb_velocity, n),
        'tanh': _TANH,
        'c_viscous': _floats(controller.viscous_friction, n),
        'c_coulomb': _floats(controller.coulomb_friction, n),
        'q': q_all, 'qd': qd_all, 'qdd': qdd_all, 'tau': tau_all,
        'encoder_noise': None, 'filter_omega': 0.0, 'lag': None,
        'delay': int(round(effects.torque_delay / dt)), 'held': np.zeros(n)}
    noisy = effects.encoder_noise > 0
    if noisy:
        if effects.velocity_filter >= 0.5 / dt:
            raise ValueError(f'velocity_filter {effects.velocity_filter:g} Hz must be below '
                             f'the Nyquist frequency {0.5 / dt:g} Hz of step {dt:g} s')
        q_meas, qd_meas = np.empty_like(q_all), np.empty_like(qd_all)
        qd_meas[0] = qd_all[0]
        spec.update(encoder_noise=encoder_noise, q_meas=q_meas, qd_meas=qd_meas,
                    filter_omega=2.0 * np.pi * float(effects.velocity_filter))
    if effects.torque_lag > 0:
        spec['lag'] = np.exp(-h_all / effects.torque_lag)
    if spec['delay'] > 0 or spec['lag'] is not None:
        spec['held'] = np.asarray(
            controller.inverse_dynamics(q_all[0], qd_all[0], np.zeros(n)), dtype=float)
    if isinstance(plant, RobotModel):
        spec.update(plant=plant.model, mujoco=None, plant_rk4=plant.integrator == 'rk4',
                    p_viscous=_floats(plant.viscous_friction, n),
                    plant_coulomb_lead=_floats(plant.coulomb_lead, n),
                    plant_coulomb_saturated=_floats(plant.coulomb_saturated, n),
                    p_coulomb=_floats(plant.coulomb_friction, n))
    else:
        spec['mujoco'] = plant
    _rollout.run(spec)
    if noisy:
        q_meas[steps] = q_all[steps] + encoder_noise[steps]
        qd_meas[steps] = (q_meas[steps] - q_meas[steps - 1]) / h_all[-1]
        qdd_meas = np.diff(qd_meas, axis=0) / h_all[:, None]
    else:
        q_meas, qd_meas, qdd_meas = q_all, qd_all, qdd_all
    tau_meas = tau_all * (1.0 + torque_noise) if effects.torque_noise > 0 else tau_all
    saturated = outside = np.zeros(n, dtype=bool)
    if check_limits:  # |demanded torque| > effort, q_all[1:] outside the limits: loop counts
        saturated, outside = spec['beyond'] > 0
    kept = np.append(np.arange(0, steps, record_every), steps)
    repeated = np.append(kept[:-1], kept[-2])  # the last row repeats the one before
    log_qdd, log_tau = qdd_meas.take(repeated, axis=0), tau_meas.take(repeated, axis=0)
    log_q, log_qd = q_meas.take(kept, axis=0), qd_meas.take(kept, axis=0)
    violations = [f'{plant.joint_names[j]}: effort limit {effort[j]:g} N m exceeded'
                  for j in np.flatnonzero(saturated)]
    violations += [f'{plant.joint_names[j]}: position left '
                   f'[{plant.lower[j]:g}, {plant.upper[j]:g}] rad'
                   for j in np.flatnonzero(outside)]
    record = TrialRecord(times.take(kept), log_q, log_qd, log_qdd, log_tau)
    q, qd = q_all[-1], qd_all[-1]
    true_tip = plant.tip_position(q)
    tip = true_tip + endpoint_noise if effects.endpoint_noise > 0 else true_tip
    rows = [AXES[axis] for axis in controller.task_axes]
    return SimulationResult(q_meas[-1], qd_meas[-1], tip[rows], record, violations, tip, q,
                            qd, true_tip[rows], true_tip)


def _floats(values, n):
    """``values`` (a scalar or one per joint) as a C-contiguous float64 array of ``n`` (the
    array itself when it is one: the loop only reads it)."""
    values = np.asarray(values, dtype=float)
    if values.shape == (n,) and values.flags.c_contiguous:
        return values
    return np.ascontiguousarray(np.broadcast_to(values, (n,)))


def reference_from_theta(problem, theta, period):
    """The feedforward of ``theta`` sampled every ``period`` [s] on [0, T] (knots at 0 and T)."""
    T = problem.structure.T
    count = max(1, int(round(T / period)))
    t = np.linspace(0.0, T, count + 1)
    q, qd, qdd = problem.trajectory(theta, t)
    return Reference(t, q, qd, qdd)
