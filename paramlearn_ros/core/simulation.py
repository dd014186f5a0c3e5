"""Computed-torque simulation of one trial (Lunde & Balchen 1989, eqns 2 and 16).

The controller holds a model of the robot (``controller``) and applies
``tau = M^(q) u + n^(q, qd)`` with ``u`` the feedforward acceleration plus optional PD
feedback on the reference; the plant (``plant``, the "true" robot) may differ. Integration
is at a fixed step with the torque held over each step (a digital controller): the
feedforward over a step is the reference's mean acceleration ``(v(t+h) - v(t)) / h``, so a
matched model reproduces the reference velocity exactly at the step instants and the
position to O(h^2) per step (about 2e-7 rad after a 1 s trial at 1 ms). The plant's
Coulomb friction, too stiff for an explicit step on light joints, is integrated implicitly
(:class:`CoulombStep`); a controller that knows it compensates it at the velocity it
measures, so it then lags by O(h) (1.4e-3 rad after a 1 s planar4 trial at 1 ms).
:class:`Effects` adds what a real robot has (actuator lag and delay, sensor noise: the
controller then acts on what it measures, its velocity low-passed by
:class:`VelocityFilter`), and the plant may be integrated by another engine
(:class:`~paramlearn_ros.core.true_robot.MujocoPlant`); a result keeps the measured values and
the ground truth apart.

Pure numpy and Pinocchio: no ROS here.
"""

import copy
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .robot import AXES, COULOMB_VELOCITY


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
            value = np.asarray(getattr(self, name), dtype=float)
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
        times = np.clip(np.asarray(times, dtype=float), self.t[0], self.t[-1])
        index = np.clip(np.searchsorted(self.t, times, side='right') - 1, 0, len(self.t) - 2)
        h = (self.t[index + 1] - self.t[index])[:, None]
        s = ((times - self.t[index])[:, None]) / h
        q0, q1 = self.q[index], self.q[index + 1]
        v0, v1 = self.qd[index] * h, self.qd[index + 1] * h
        h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
        h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
        q = h00 * q0 + h10 * v0 + h01 * q1 + h11 * v1
        dh00, dh10 = 6 * s ** 2 - 6 * s, 3 * s ** 2 - 4 * s + 1
        dh01, dh11 = -6 * s ** 2 + 6 * s, 3 * s ** 2 - 2 * s
        qd = (dh00 * q0 + dh10 * v0 + dh01 * q1 + dh11 * v1) / h
        return q, qd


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


class VelocityFilter:
    """A real controller's velocity estimate: the critically damped second-order low-pass
    ``w^2 / (s + w)^2``, ``w = 2 pi cutoff`` (gain 1/2 at ``cutoff`` [Hz], -3 dB at 0.644
    ``cutoff``, no overshoot, low-frequency lag ``2 / w`` [s]), discretised as two matched
    first-order stages ``y <- a y + (1 - a) x``, ``a = exp(-w h)``, unit gain at DC;
    starts at rest at ``initial`` [rad/s]. Calling it with a raw velocity [rad/s] and the
    step ``h`` [s] since the last sample returns the filtered one."""

    def __init__(self, cutoff, initial):
        if not (np.isfinite(cutoff) and cutoff > 0):
            raise ValueError(f'velocity filter cutoff must be finite and > 0, got {cutoff!r}')
        self.omega = 2.0 * math.pi * float(cutoff)
        self.first = self.second = np.array(initial, dtype=float)

    def __call__(self, raw, h):
        a = math.exp(-self.omega * h)
        self.first = a * self.first + (1.0 - a) * raw
        self.second = a * self.second + (1.0 - a) * self.first
        return self.second


@dataclass(frozen=True)
class Effects:
    """What makes a trial like one on a real robot (all off by default).

    ``torque_lag`` [s]: the applied torque follows the command through a first-order lag,
    discretised per step, ``tau_a <- a tau_a + (1 - a) tau_c``, ``a = exp(-h / lag)``,
    starting from the model's holding torque ``n^(q0, qd0)``; ``torque_delay`` [s]: the
    command reaches the joints that much later (rounded to whole steps; the holding torque
    before). ``encoder_noise`` [rad]: sigma of the measured positions; the controller then
    acts on them and on a velocity estimate, the backward difference of the encoder
    ``qd_m[k] = (q_m[k] - q_m[k-1]) / h`` (``qd_m[0] = qd0``) low-passed by
    :class:`VelocityFilter` at ``velocity_filter`` [Hz] (0: the raw difference; below the
    Nyquist frequency ``1 / (2 dt)``). The record keeps the raw signals: ``qd_m`` and the
    acceleration ``(qd_m[k+1] - qd_m[k]) / h`` (the central second difference), unlagged
    for offline identification. Without encoder noise the state is measured exactly (and
    ``velocity_filter`` does nothing). ``torque_noise``: relative sigma of the recorded
    torque, a noisy reading of the command (the joints get the exact command).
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


MAX_NEWTON = 50  # of CoulombStep: about 2 per step in trials, up to 16 from random states


class CoulombStep:
    """The plant's acceleration over a step with its Coulomb friction taken at the velocity
    the step ends with (backward Euler in the friction; the rest of the dynamics explicit as
    without it, ``drive`` the held torque less the viscous friction at ``qd``):

        M(q) qdd + n(q, qd) + c tanh((qd + h qdd) / v) = drive   [N m],  v = COULOMB_VELOCITY

    Explicitly, the smoothed friction is a damping ``c / v`` (50 N m s/rad for 0.5 N m),
    far too stiff for a 1 ms step on a light joint (``h c / (v M) > 2``: its velocity flips
    sign every step); implicitly a joint held by less than ``c`` stays, creeping at
    ``v atanh(tau / c)``, and a moving one comes to rest. The equation is the gradient of
    the strictly convex ``1/2 a'Ma - (drive - n)'a + sum(c v / h log cosh((qd + h a) / v))``
    in ``a = qdd``, so Newton's method (Hessian ``M + h diag(c / v sech^2)``) with a
    backtracking line search converges from anywhere (from ``a = 0`` its first iterate is
    the linearly implicit step, which alone can limit-cycle: a joint sliding at 15 v sees no
    stiffness). It stops at a residual (2-norm) of 1e-12 of the torques: one iteration when
    every rubbing joint slides at both ends of the step. Each Newton step is one ABA on a
    private copy of the model whose armature holds ``h c / v sech^2``: one instance per
    thread.
    """

    def __init__(self, model, coulomb):
        self.model, self.data = model, model.createData()
        self.stiff = copy.deepcopy(model)
        self.stiff_data = self.stiff.createData()
        self.armature = np.array(model.armature, dtype=float)
        self.coulomb = np.asarray(coulomb, dtype=float)
        if self.coulomb.shape != (model.nv,) or not np.all(self.coulomb >= 0):
            raise ValueError(f'Coulomb friction must be {model.nv} values >= 0 [N m], '
                             f'got {coulomb!r}')
        self.largest = float(np.max(self.coulomb))

    def __call__(self, q, qd, drive, h, guess=None):
        """qdd [rad/s^2] at q [rad], qd [rad/s] under ``drive`` [N m] over ``h`` [s]; Newton
        starts at ``guess`` [rad/s^2] (the last step's, say), by default at 0."""
        coulomb, gain, armature = self.coulomb, h / COULOMB_VELOCITY, self.armature
        stiffness = gain * coulomb
        holding = pin.nonLinearEffects(self.model, self.data, q, qd)
        tolerance = (1e-12 * (np.abs(drive).max() + np.abs(holding).max() + self.largest)) ** 2
        y0 = qd / COULOMB_VELOCITY
        a = np.zeros_like(qd) if guess is None else guess
        t, residual, potential = np.tanh(y0 + gain * a), None, None
        for _ in range(MAX_NEWTON):
            slope = stiffness - stiffness * t * t  # h d(c tanh(qd / v)) / d qd
            self.stiff.armature = armature + slope
            target = pin.aba(self.stiff, self.stiff_data, q, qd,
                             drive - coulomb * t + slope * a)  # the Newton step's end
            trial, length = target, 1.0
            while True:
                torque = pin.rnea(self.model, self.data, q, qd, trial)  # M a + n
                y = y0 + gain * trial
                t = np.tanh(y)
                new_residual = torque + coulomb * t - drive
                if new_residual @ new_residual <= tolerance:
                    return trial
                if potential is None:  # at the start
                    start = pin.rnea(self.model, self.data, q, qd, a)
                    residual, potential = self._merit(a, start, y0 + gain * a, holding, drive,
                                                      gain)
                new_potential = self._merit(trial, torque, y, holding, drive, gain)[1]
                if not math.isfinite(new_potential) or length < 1e-9:
                    return trial  # not finite in, not finite out (as ABA); rounding floor
                if new_potential <= potential + 1e-4 * length * (residual @ (target - a)):
                    break
                length *= 0.5
                trial = a + length * (target - a)
            a, residual, potential = trial, new_residual, new_potential
        raise FloatingPointError(
            f'the Coulomb friction step did not converge in {MAX_NEWTON} Newton iterations '
            f'(residual {np.sqrt(residual @ residual):.3g} N m)')

    def _merit(self, a, torque, y, holding, drive, gain):
        """(residual [N m], potential [N m rad/s^2] + sum(c v / h log 2)) at ``a`` from
        ``torque = M a + n`` and ``y = (qd + h a) / v``."""
        return (torque + self.coulomb * np.tanh(y) - drive,
                a @ (0.5 * (torque + holding) - drive)
                + self.coulomb @ np.logaddexp(y, -y) / gain)


def simulate(controller, plant, reference, q0, qd0, dt=1e-3, kp=0.0, kd=0.0,
             record_every=1, check_limits=True, effects=None):
    """Run one trial; returns a :class:`SimulationResult`.

    ``controller`` is a :class:`~paramlearn_ros.core.robot.RobotModel`; ``plant`` is one of the
    same joints, or any plant with ``step(q, qd, tau, h) -> (q, qd, qdd)`` and the
    RobotModel's limits, ``joint_names``, ``check_q``, ``fk`` and ``tip_position`` (the
    MuJoCo engine). ``kp`` [1/s^2] and ``kd`` [1/s] are PD gains on the reference, acting on
    the measured state like the computed torque. Torques beyond the plant's effort limits
    are saturated and reported, like joint positions outside the limits. ``effects``
    (:class:`Effects`) adds actuator dynamics and sensor noise.

    A RobotModel plant steps ``q += h qd + h^2/2 qdd``, ``qd += h qdd`` with the torque held
    and ``qdd`` from eqn (2) at the step's start (ABA), its viscous friction at ``qd``; with
    Coulomb friction, that term at the step's end velocity (:class:`CoulombStep`), so the
    record then satisfies ``tau_k = M(q_k) qdd_k + n(q_k, qd_k) + b qd_k + c tanh(qd_{k+1} /
    COULOMB_VELOCITY)``. The record's ``qdd`` is the step's acceleration.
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
    feedforward = np.diff(qd_ref, axis=0) / np.diff(times)[:, None]
    # Every step's state is kept (a few kB) so that the loop does only the dynamics; the
    # limit checks and the decimated record are taken from the arrays afterwards.
    q_all, qd_all = np.empty((steps + 1, n)), np.empty((steps + 1, n))
    qdd_all, tau_all, demand = (np.empty((steps, n)) for _ in range(3))
    q_all[0], qd_all[0] = plant.check_q(q0), np.asarray(qd0, dtype=float)
    effort = np.where(plant.effort_limit > 0, plant.effort_limit, np.inf)
    saturate = check_limits and bool(np.any(np.isfinite(effort)))
    feedback = kp != 0.0 or kd != 0.0
    h_all = np.diff(times)
    encoder_noise, torque_noise, endpoint_noise = effects.noise(steps, n)
    noisy = effects.encoder_noise > 0
    if noisy:
        q_meas, qd_meas = np.empty_like(q_all), np.empty_like(qd_all)
        qd_meas[0] = qd_all[0]
        if effects.velocity_filter >= 0.5 / dt:
            raise ValueError(f'velocity_filter {effects.velocity_filter:g} Hz must be below '
                             f'the Nyquist frequency {0.5 / dt:g} Hz of step {dt:g} s')
        smooth = VelocityFilter(effects.velocity_filter, qd_all[0]) \
            if effects.velocity_filter > 0 else None
    delay = int(round(effects.torque_delay / dt))
    lag = np.exp(-h_all / effects.torque_lag) if effects.torque_lag > 0 else None
    actuated = delay > 0 or lag is not None
    if actuated:
        held = controller.inverse_dynamics(q_all[0], qd_all[0], np.zeros(n))
        commands, applied = [held] * delay, held
    stepper = getattr(plant, 'step', None)
    # The hot loop calls Pinocchio directly: RobotModel.inverse_dynamics/forward_dynamics
    # inlined, friction included only where a model has any.
    rnea, aba, tanh = pin.rnea, pin.aba, np.tanh
    c_model, c_data, c_friction = controller.model, controller.data, controller.viscous_friction
    c_coulomb = controller.coulomb_friction
    c_rubs, c_sticks = bool(np.any(c_friction)), bool(np.any(c_coulomb))
    if stepper is None:
        p_model, p_data, p_friction = plant.model, plant.data, plant.viscous_friction
        p_coulomb = plant.coulomb_friction
        p_rubs, p_sticks = bool(np.any(p_friction)), bool(np.any(p_coulomb))
        p_step = CoulombStep(p_model, p_coulomb) if p_sticks else None
    for k in range(steps):
        h, q, qd = h_all[k], q_all[k], qd_all[k]
        if noisy:
            q_k = q_meas[k] = q + encoder_noise[k]
            qd_k = qd_meas[k] = (q_k - q_meas[k - 1]) / h_all[k - 1] if k else qd
            if smooth is not None and k:
                qd_k = smooth(qd_k, h_all[k - 1])  # what the controller acts on
        else:
            q_k, qd_k = q, qd
        u = feedforward[k]
        if feedback:
            u = u + kp * (q_ref[k] - q_k) + kd * (qd_ref[k] - qd_k)
        tau = rnea(c_model, c_data, q_k, qd_k, u)  # tau = M^ u + n^ (eqn 16)
        if c_rubs:
            tau = tau + c_friction * qd_k
        if c_sticks:
            tau = tau + c_coulomb * tanh(qd_k / COULOMB_VELOCITY)
        demand[k] = tau
        if saturate:
            tau = np.minimum(np.maximum(tau, -effort), effort)
        tau_all[k] = tau
        if actuated:
            commands.append(tau)
            tau = commands.pop(0)
            if lag is not None:
                tau = applied = lag[k] * applied + (1.0 - lag[k]) * tau
        if stepper is not None:
            q_all[k + 1], qd_all[k + 1], qdd_all[k] = stepper(q, qd, tau, h)
            continue
        drive = tau - p_friction * qd if p_rubs else tau
        if p_sticks:
            qdd = p_step(q, qd, drive, h, qdd_all[k - 1] if k else None)
        else:
            qdd = aba(p_model, p_data, q, qd, drive)  # eqn (2)
        qdd_all[k] = qdd
        q_all[k + 1] = q + h * qd + 0.5 * h * h * qdd
        qd_all[k + 1] = qd + h * qdd
    if noisy:
        q_meas[steps] = q_all[steps] + encoder_noise[steps]
        qd_meas[steps] = (q_meas[steps] - q_meas[steps - 1]) / h_all[-1]
        qdd_meas = np.diff(qd_meas, axis=0) / h_all[:, None]
    else:
        q_meas, qd_meas, qdd_meas = q_all, qd_all, qdd_all
    tau_meas = tau_all * (1.0 + torque_noise) if effects.torque_noise > 0 else tau_all
    saturated = outside = np.zeros(n, dtype=bool)
    if check_limits:
        saturated = np.any(np.abs(demand) > effort, axis=0)
        outside = np.any((q_all[1:] < plant.lower) | (q_all[1:] > plant.upper), axis=0)
    kept = np.arange(0, steps, record_every)
    log_qdd, log_tau = qdd_meas[kept], tau_meas[kept]  # the last row repeats the one before
    log_qdd, log_tau = np.vstack([log_qdd, log_qdd[-1:]]), np.vstack([log_tau, log_tau[-1:]])
    kept = np.append(kept, steps)
    log_q, log_qd = q_meas[kept], qd_meas[kept]
    violations = [f'{plant.joint_names[j]}: effort limit {effort[j]:g} N m exceeded'
                  for j in np.flatnonzero(saturated)]
    violations += [f'{plant.joint_names[j]}: position left '
                   f'[{plant.lower[j]:g}, {plant.upper[j]:g}] rad'
                   for j in np.flatnonzero(outside)]
    record = TrialRecord(times[kept], log_q, log_qd, log_qdd, log_tau)
    q, qd = q_all[-1], qd_all[-1]
    true_tip = plant.tip_position(q)
    tip = true_tip + endpoint_noise if effects.endpoint_noise > 0 else true_tip
    rows = [AXES[axis] for axis in controller.task_axes]
    return SimulationResult(q_meas[-1], qd_meas[-1], tip[rows], record, violations, tip, q,
                            qd, true_tip[rows], true_tip)


def reference_from_theta(problem, theta, period):
    """The feedforward of ``theta`` sampled every ``period`` [s] on [0, T] (knots at 0 and T)."""
    T = problem.structure.T
    count = max(1, int(round(T / period)))
    t = np.linspace(0.0, T, count + 1)
    q, qd, qdd = problem.trajectory(theta, t)
    return Reference(t, q, qd, qdd)
