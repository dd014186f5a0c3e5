"""Computed-torque simulation of one trial (Lunde & Balchen 1989, eqns 2 and 16).

The controller holds a model of the robot (``controller``) and applies
``tau = M^(q) u + n^(q, qd)`` with ``u`` the feedforward acceleration plus optional PD
feedback on the reference; the plant (``plant``, the "true" robot) may differ. Integration
is at a fixed step with the torque held over each step (a digital controller): the
feedforward over a step is the reference's mean acceleration ``(v(t+h) - v(t)) / h``, so a
matched model reproduces the reference velocity exactly at the step instants and the
position to O(h^2) per step (about 2e-7 rad after a 1 s trial at 1 ms).

Pure numpy and Pinocchio: no ROS here.
"""

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .robot import COULOMB_VELOCITY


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
    q_final: np.ndarray
    qd_final: np.ndarray
    endpoint: np.ndarray
    record: TrialRecord
    limit_violations: list  # human-readable, empty when none


def simulate(controller, plant, reference, q0, qd0, dt=1e-3, kp=0.0, kd=0.0,
             record_every=1, check_limits=True):
    """Run one trial; returns a :class:`SimulationResult`.

    ``controller`` and ``plant`` are :class:`~paramlearn_ros.robot.RobotModel` of the same
    joints; ``kp`` [1/s^2] and ``kd`` [1/s] are PD gains on the reference. Torques beyond
    the plant's effort limits are saturated and reported, like joint positions outside
    the limits.
    """
    if not (dt > 0 and np.isfinite(dt)):
        raise ValueError('dt must be positive')
    n = plant.nq
    if reference.q.shape[1] != n or controller.nq != n:
        raise ValueError(f'reference and models must have {n} joints')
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
    # The hot loop calls Pinocchio directly: RobotModel.inverse_dynamics/forward_dynamics
    # inlined, friction included only where a model has any.
    rnea, aba, tanh = pin.rnea, pin.aba, np.tanh
    c_model, c_data, c_friction = controller.model, controller.data, controller.viscous_friction
    p_model, p_data, p_friction = plant.model, plant.data, plant.viscous_friction
    c_coulomb, p_coulomb = controller.coulomb_friction, plant.coulomb_friction
    c_rubs, p_rubs = bool(np.any(c_friction)), bool(np.any(p_friction))
    c_sticks, p_sticks = bool(np.any(c_coulomb)), bool(np.any(p_coulomb))
    for k in range(steps):
        h, q, qd = h_all[k], q_all[k], qd_all[k]
        u = feedforward[k]
        if feedback:
            u = u + kp * (q_ref[k] - q) + kd * (qd_ref[k] - qd)
        tau = rnea(c_model, c_data, q, qd, u)  # tau = M^ u + n^ (eqn 16)
        if c_rubs:
            tau = tau + c_friction * qd
        if c_sticks:
            tau = tau + c_coulomb * tanh(qd / COULOMB_VELOCITY)
        demand[k] = tau
        if saturate:
            tau = np.minimum(np.maximum(tau, -effort), effort)
        drive = tau - p_friction * qd if p_rubs else tau
        if p_sticks:
            drive = drive - p_coulomb * tanh(qd / COULOMB_VELOCITY)
        qdd = aba(p_model, p_data, q, qd, drive)  # eqn (2)
        qdd_all[k], tau_all[k] = qdd, tau
        q_all[k + 1] = q + h * qd + 0.5 * h * h * qdd
        qd_all[k + 1] = qd + h * qdd
    q, qd = q_all[-1], qd_all[-1]
    saturated = outside = np.zeros(n, dtype=bool)
    if check_limits:
        saturated = np.any(np.abs(demand) > effort, axis=0)
        outside = np.any((q_all[1:] < plant.lower) | (q_all[1:] > plant.upper), axis=0)
    kept = np.arange(0, steps, record_every)
    log_qdd, log_tau = qdd_all[kept], tau_all[kept]  # the last row repeats the one before
    log_qdd, log_tau = np.vstack([log_qdd, log_qdd[-1:]]), np.vstack([log_tau, log_tau[-1:]])
    kept = np.append(kept, steps)
    log_q, log_qd = q_all[kept], qd_all[kept]
    violations = [f'{plant.joint_names[j]}: effort limit {effort[j]:g} N m exceeded'
                  for j in np.flatnonzero(saturated)]
    violations += [f'{plant.joint_names[j]}: position left '
                   f'[{plant.lower[j]:g}, {plant.upper[j]:g}] rad'
                   for j in np.flatnonzero(outside)]
    record = TrialRecord(times[kept], log_q, log_qd, log_qdd, log_tau)
    return SimulationResult(q, qd, plant.fk(q), record, violations)


def reference_from_theta(problem, theta, period):
    """The feedforward of ``theta`` sampled every ``period`` [s] on [0, T] (knots at 0 and T)."""
    T = problem.structure.T
    count = max(1, int(round(T / period)))
    t = np.linspace(0.0, T, count + 1)
    q, qd, qdd = problem.trajectory(theta, t)
    return Reference(t, q, qd, qdd)
