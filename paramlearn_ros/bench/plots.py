"""PNG figures of learning results, after Lunde & Balchen (1989) Figs. 3 and 4.

- :func:`plot_learning_curve` — J_f (log scale) and J_c against the trial number (Fig. 4).
- :func:`plot_configurations` — final arm configurations per goal, drawn from the model's
  joint placements (Fig. 3).
- :func:`plot_accelerations` — the feedforward u(t) [rad/s^2] of several tasks.

matplotlib's object API with the Agg canvas (no pyplot, no display). No ROS here.
"""

from pathlib import Path

import numpy as np
import pinocchio as pin
from matplotlib.figure import Figure

from ..core.model.robot import AXES


def chain_points(robot, q):
    """Positions [m] along the task axes of every joint origin and then the tip, (n + 1, m).

    Taken from the Pinocchio joint and frame placements, so link lengths come from the URDF.
    """
    q = robot.check_q(q)
    pin.framesForwardKinematics(robot.model, robot.data, q)
    rows = [AXES[a] for a in robot.task_axes]
    joints = [robot.data.oMi[j].translation[rows] for j in range(1, robot.model.njoints)]
    return np.array(joints + [robot.fk(q)])


def _save(figure, path):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    return path


def plot_learning_curve(curve, path, title, tolerance=None):
    """J_f and J_c against trial (Fig. 4); ``curve`` rows have trial, phase, J_f, J_c.

    A dashed line marks the J_f ``tolerance`` [m^2] and a dotted one the first trial of
    each later phase.
    """
    if not curve:
        raise ValueError('the learning curve is empty')
    trials = np.array([row['trial'] for row in curve])
    figure = Figure(figsize=(7, 6))
    axis_f, axis_c = figure.subplots(2, 1, sharex=True)
    axis_f.semilogy(trials, np.maximum([row['J_f'] for row in curve], 1e-30), 'o-', ms=3)
    axis_f.set_ylabel('J_f = |p_T - p*|^2 [m^2]')
    if tolerance is not None:
        axis_f.axhline(tolerance, color='grey', ls='--', lw=1, label=f'J_f = {tolerance:g}')
        axis_f.legend(loc='upper right')
    axis_c.plot(trials, [row['J_c'] for row in curve], 'o-', ms=3, color='tab:red')
    axis_c.set_ylabel('J_c')
    axis_c.set_xlabel('trial')
    for previous, row in zip(curve, curve[1:]):
        if row['phase'] != previous['phase']:
            for axis in (axis_f, axis_c):
                axis.axvline(row['trial'], color='grey', ls=':', lw=1)
            axis_c.annotate(row['phase'], (row['trial'], 1.0), xycoords=('data', 'axes fraction'),
                            xytext=(3, -12), textcoords='offset points', fontsize=8)
    for axis in (axis_f, axis_c):
        axis.grid(True, alpha=0.3)
    axis_f.set_title(title)
    figure.tight_layout()
    return _save(figure, path)


def plot_configurations(robot, q0, panels, path):
    """Final arm configurations (Fig. 3), one panel per goal.

    ``panels`` is a list of (title, goal, [(label, q_final), ...]), the same labels in every
    panel; the start ``q0`` [rad] is drawn dashed in every panel and the goal as a cross.
    """
    if not panels:
        raise ValueError('nothing to plot')
    figure = Figure(figsize=(3.6 * len(panels), 4.2))
    axes = np.atleast_1d(figure.subplots(1, len(panels), sharex=True, sharey=True))
    start = chain_points(robot, q0)
    for axis, (title, goal, solutions) in zip(axes, panels):
        axis.plot(start[:, 0], start[:, 1], '--o', color='grey', ms=3, lw=1, label='q0')
        for k, (label, q_final) in enumerate(solutions):
            points = chain_points(robot, q_final)
            axis.plot(points[:, 0], points[:, 1], '-o', color=f'C{k % 10}', ms=4, lw=2,
                      label=label)
        axis.plot(goal[0], goal[1], 'x', color='black', ms=10, mew=2)
        axis.plot(0.0, 0.0, 's', color='black', ms=6)
        axis.set_aspect('equal')
        axis.grid(True, alpha=0.3)
        axis.set_title(title, fontsize=9)
        axis.set_xlabel(f'{robot.task_axes[0]} [m]')
    axes[0].set_ylabel(f'{robot.task_axes[1]} [m]')
    axes[0].legend(loc='upper left', fontsize=8)
    figure.tight_layout()
    return _save(figure, path)


def plot_accelerations(t, series, joint_names, path, title='u(t)'):
    """One panel per task of the joint accelerations u(t) [rad/s^2] against t [s].

    ``series`` is a list of (label, qdd) with qdd of shape (len(t), len(joint_names)).
    """
    t = np.asarray(t, dtype=float)
    if not series:
        raise ValueError('nothing to plot')
    figure = Figure(figsize=(3.2 * len(series), 3.4))
    axes = np.atleast_1d(figure.subplots(1, len(series), sharey=True))
    for axis, (label, qdd) in zip(axes, series):
        qdd = np.asarray(qdd, dtype=float)
        if qdd.shape != (len(t), len(joint_names)):
            raise ValueError(f'{label}: qdd has shape {qdd.shape}, '
                             f'expected ({len(t)}, {len(joint_names)})')
        for j, name in enumerate(joint_names):
            axis.plot(t, qdd[:, j], label=name)
        axis.set_title(label, fontsize=9)
        axis.set_xlabel('t [s]')
        axis.grid(True, alpha=0.3)
    axes[0].set_ylabel('u [rad/s^2]')
    axes[-1].legend(fontsize=8)
    figure.suptitle(title)
    figure.tight_layout()
    return _save(figure, path)
