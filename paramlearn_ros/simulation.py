"""Computed-torque simulation of one trial (Lunde & Balchen 1989, eqns 2 and 16).

The controller holds a model of the robot (``controller``) and applies
``tau = M^(q) u + n^(q, qd)`` with ``u`` the feedforward acceleration plus optional PD
feedback on the reference; the plant (``plant``, the "true" robot) may differ. Integration
is at a fixed step with the torque held over each step (a digital controller): the
feedforward over a step is the reference's mean acceleration ``(v(t+h) - v(t)) / h``, so a
matched model reproduces the double integrator exactly at the step instants.

Pure numpy and Pinocchio: no ROS here.
"""

from dataclasses import dataclass

import numpy as np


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
    q, qd = plant.check_q(q0).copy(), np.asarray(qd0, dtype=float).copy()
    kept = list(range(0, steps, record_every)) + [steps]
    log_q, log_qd = np.empty((len(kept), n)), np.empty((len(kept), n))
    log_qdd, log_tau = np.zeros((len(kept), n)), np.zeros((len(kept), n))
    effort = np.where(plant.effort_limit > 0, plant.effort_limit, np.inf)
    saturated = np.zeros(n, dtype=bool)
    outside = np.zeros(n, dtype=bool)
    row = 0
    for k in range(steps):
        h = times[k + 1] - times[k]
        u = feedforward[k] + kp * (q_ref[k] - q) + kd * (qd_ref[k] - qd)
        tau = controller.inverse_dynamics(q, qd, u)  # tau = M^ u + n^ (eqn 16)
        if check_limits:
            saturated |= np.abs(tau) > effort
            tau = np.clip(tau, -effort, effort)
        qdd = plant.forward_dynamics(q, qd, tau)  # the true robot (eqn 2)
        if row < len(kept) and kept[row] == k:
            log_q[row], log_qd[row], log_qdd[row], log_tau[row] = q, qd, qdd, tau
            row += 1
        q = q + h * qd + 0.5 * h * h * qdd
        qd = qd + h * qdd
        if check_limits:
            outside |= (q < plant.lower) | (q > plant.upper)
    log_q[-1], log_qd[-1] = q, qd
    log_qdd[-1], log_tau[-1] = log_qdd[-2], log_tau[-2]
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
