"""The simulator's step loop in plain Python: the independent reference of ``_rollout.run``.

It is the loop ``simulation.simulate`` ran before the loop moved to C++ (_rollout.cpp), kept
as it was, on the same spec dict; :func:`reference_loop` swaps it in for a trial, so a test
can compare the two on everything before and after the loop unchanged.
"""

import contextlib
import copy
import math
from types import SimpleNamespace

import numpy as np
import pinocchio as pin

from paramlearn_ros.core.sim import simulation

MAX_NEWTON = 50


class VelocityFilter:
    """``w^2 / (s + w)^2``, ``w = 2 pi cutoff``, as two matched first-order stages
    ``y <- a y + (1 - a) x``, ``a = exp(-w h)``; starts at rest at ``initial`` [rad/s].
    Calling it with a raw velocity [rad/s] and the step ``h`` [s] returns the filtered one."""

    def __init__(self, cutoff, initial):
        self.omega = 2.0 * math.pi * float(cutoff)
        self.first = self.second = np.array(initial, dtype=float)

    def __call__(self, raw, h):
        a = math.exp(-self.omega * h)
        self.first = a * self.first + (1.0 - a) * raw
        self.second = a * self.second + (1.0 - a) * self.first
        return self.second


def shape(y, saturated):
    """The Coulomb law's s(y): clip(y, -1, 1) where ``saturated``, else tanh(y)."""
    return np.where(saturated, np.clip(y, -1.0, 1.0), np.tanh(y))


class CoulombStep:
    """qdd of ``M(q) qdd + n(q, qd) + c tanh((qd + (h + l) qdd) / v) = drive`` by Newton's method
    with a backtracking line search on its convex potential (simulation.simulate)."""

    def __init__(self, model, coulomb, velocity, lead, saturated):
        self.model, self.data = model, model.createData()
        self.velocity = velocity  # [rad/s] the plant's Coulomb smoothing, per joint
        self.lead = lead  # [s] and lead
        self.saturated = saturated  # and whose law is clip, not tanh
        self.stiff = copy.deepcopy(model)
        self.stiff_data = self.stiff.createData()
        self.armature = np.array(model.armature, dtype=float)
        self.coulomb = np.asarray(coulomb, dtype=float)
        self.largest = float(np.max(self.coulomb))

    def __call__(self, q, qd, drive, h, guess=None):
        coulomb, armature = self.coulomb, self.armature
        gain = (self.lead + h) / self.velocity
        stiffness = gain * coulomb
        holding = pin.nonLinearEffects(self.model, self.data, q, qd)
        tolerance = (1e-12 * (np.abs(drive).max() + np.abs(holding).max() + self.largest)) ** 2
        y0 = qd / self.velocity
        a = np.zeros_like(qd) if guess is None else guess
        t, residual, potential = shape(y0 + gain * a, self.saturated), None, None
        for _ in range(MAX_NEWTON):
            slope = np.where(self.saturated, np.where(np.abs(t) < 1.0, stiffness, 0.0),
                             stiffness - stiffness * t * t)  # g d(c s(qd / v)) / d qd
            self.stiff.armature = armature + slope
            target = pin.aba(self.stiff, self.stiff_data, q, qd,
                             drive - coulomb * t + slope * a)  # the Newton step's end
            trial, length = target, 1.0
            while True:
                torque = pin.rnea(self.model, self.data, q, qd, trial)  # M a + n
                y = y0 + gain * trial
                t = shape(y, self.saturated)
                new_residual = torque + coulomb * t - drive
                if new_residual @ new_residual <= tolerance:
                    return trial
                if potential is None:  # at the start
                    start = pin.rnea(self.model, self.data, q, qd, a)
                    residual, potential = self._merit(a, start, y0 + gain * a, holding, drive,
                                                      gain)
                new_potential = self._merit(trial, torque, y, holding, drive, gain)[1]
                if not math.isfinite(new_potential) or length < 1e-9:
                    return trial
                if new_potential <= potential + 1e-4 * length * (residual @ (target - a)):
                    break
                length *= 0.5
                trial = a + length * (target - a)
            a, residual, potential = trial, new_residual, new_potential
        raise FloatingPointError(
            f'the Coulomb friction step did not converge in {MAX_NEWTON} Newton iterations '
            f'(residual {np.sqrt(residual @ residual):.3g} N m)')

    def _merit(self, a, torque, y, holding, drive, gain):
        potential = np.where(self.saturated, np.where(np.abs(y) <= 1.0, 0.5 * y * y,
                                                      np.abs(y) - 0.5), np.logaddexp(y, -y))
        return (torque + self.coulomb * shape(y, self.saturated) - drive,
                a @ (0.5 * (torque + holding) - drive) + (self.coulomb / gain) @ potential)


def mujoco_step(engine, q, qd, tau, h, velocity):
    """(q, qd) after ``h`` [s] of the held torque on a MujocoPlant (its Coulomb friction
    smoothed by ``velocity`` [rad/s]), and their mean qdd."""
    import mujoco
    data, dofs = engine.data, list(engine.dofs)
    data.qpos[dofs], data.qvel[dofs] = q, qd
    sticks = bool(np.any(engine.coulomb))
    data.qfrc_applied[dofs] = (tau - engine.coulomb * np.tanh(qd / velocity)
                               if sticks else tau)
    engine.model.opt.timestep = h
    mujoco.mj_step(engine.model, data)
    q_next, qd_next = data.qpos[dofs].copy(), data.qvel[dofs].copy()
    return q_next, qd_next, (qd_next - qd) / h


def runge_kutta_step(acceleration, q, qd, h):
    """(q, qd) after one classical Runge-Kutta step of ``acceleration(q, qd)``."""
    a1 = acceleration(q, qd)
    v2 = qd + (0.5 * h) * a1
    a2 = acceleration(q + (0.5 * h) * qd, v2)
    v3 = qd + (0.5 * h) * a2
    a3 = acceleration(q + (0.5 * h) * v2, v3)
    v4 = qd + h * a3
    a4 = acceleration(q + h * v3, v4)
    return (q + (h / 6.0) * (qd + 2.0 * v2 + 2.0 * v3 + v4),
            qd + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4))


def run(spec):
    """The trial's loop in Python, in place in the arrays of ``spec`` (as _rollout.run)."""
    steps = spec['steps']
    h_all, feedforward = spec['h'], spec['feedforward']
    q_ref, qd_ref, kp, kd = spec['q_ref'], spec['qd_ref'], spec['kp'], spec['kd']
    q_all, qd_all, qdd_all = spec['q'], spec['qd'], spec['qdd']
    tau_all, effort = spec['tau'], spec['effort']
    demand = np.empty_like(tau_all)  # the torques before saturation
    feedback, saturate = spec['feedback'], spec['saturate']
    encoder_noise = spec['encoder_noise']
    noisy = encoder_noise is not None
    if noisy:
        q_meas, qd_meas = spec['q_meas'], spec['qd_meas']
        smooth = (VelocityFilter(spec['filter_omega'] / (2.0 * math.pi), qd_all[0])
                  if spec['filter_omega'] > 0 else None)
    delay, lag, held = spec['delay'], spec['lag'], spec['held']
    actuated = delay > 0 or lag is not None
    if actuated:
        commands, applied = [held] * delay, held
    rnea, aba = pin.rnea, pin.aba
    c_model = spec['controller']
    c_data = c_model.createData()
    c_friction, c_coulomb = spec['c_viscous'], spec['c_coulomb']
    c_rubs, c_sticks = bool(np.any(c_friction)), bool(np.any(c_coulomb))
    engine = spec['mujoco']
    if engine is None:
        p_model, p_friction, p_coulomb = spec['plant'], spec['p_viscous'], spec['p_coulomb']
        p_data = p_model.createData()
        p_rubs, p_sticks = bool(np.any(p_friction)), bool(np.any(p_coulomb))
        lead, saturated = spec['plant_coulomb_lead'], spec['plant_coulomb_saturated'] != 0
        p_step = (CoulombStep(p_model, p_coulomb, spec['plant_coulomb_velocity'], lead,
                              saturated) if p_sticks else None)
    for k in range(steps):
        h, q, qd = h_all[k], q_all[k], qd_all[k]
        if noisy:
            q_k = q_meas[k] = q + encoder_noise[k]
            qd_k = qd_meas[k] = (q_k - q_meas[k - 1]) / h_all[k - 1] if k else qd
            if smooth is not None and k:
                qd_k = smooth(qd_k, h_all[k - 1])
        else:
            q_k, qd_k = q, qd
        u = feedforward[k]
        if feedback:
            u = u + kp * (q_ref[k] - q_k) + kd * (qd_ref[k] - qd_k)
        tau = rnea(c_model, c_data, q_k, qd_k, u)
        if c_rubs:
            tau = tau + c_friction * qd_k
        if c_sticks:
            tau = tau + c_coulomb * shape(qd_k / spec['coulomb_velocity'],
                                          spec['coulomb_saturated'] != 0)
        demand[k] = tau
        if saturate:
            tau = np.minimum(np.maximum(tau, -effort), effort)
        tau_all[k] = tau
        if actuated:
            commands.append(tau)
            tau = commands.pop(0)
            if lag is not None:
                tau = applied = lag[k] * applied + (1.0 - lag[k]) * tau
        if engine is not None:
            q_all[k + 1], qd_all[k + 1], qdd_all[k] = mujoco_step(
                engine, q, qd, tau, h, spec['plant_coulomb_velocity'])
            continue
        drive = tau - p_friction * qd if p_rubs else tau
        if p_sticks:
            qdd = p_step(q, qd, drive, h, qdd_all[k - 1] if k else None)
        elif not spec['plant_rk4']:
            qdd = aba(p_model, p_data, q, qd, drive)
        if spec['plant_rk4']:
            force = (tau - p_coulomb * shape((qd + (h + lead) * qdd)
                                             / spec['plant_coulomb_velocity'], saturated)
                     if p_sticks else tau)
            q_all[k + 1], qd_all[k + 1] = runge_kutta_step(
                lambda q_, qd_: aba(p_model, p_data, q_, qd_,
                                    force - p_friction * qd_ if p_rubs else force), q, qd, h)
            qdd_all[k] = (qd_all[k + 1] - qd) / h
            continue
        qdd_all[k] = qdd
        q_all[k + 1] = q + h * qd + 0.5 * h * h * qdd
        qd_all[k + 1] = qd + h * qdd
    spec['beyond'][:] = (np.sum(np.abs(demand) > effort, axis=0),
                         np.sum((q_all[1:] < spec['lower']) | (q_all[1:] > spec['upper']), axis=0))


@contextlib.contextmanager
def reference_loop():
    """simulation.simulate with the Python loop in place of the compiled one."""
    compiled = simulation._rollout
    simulation._rollout = SimpleNamespace(run=run)
    try:
        yield
    finally:
        simulation._rollout = compiled
