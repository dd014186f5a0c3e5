"""Learned tasks and what a store verifies of one before it keeps it.

:class:`TaskChecks` / :func:`check_task` — structure size, plausible values, theta
reaching its goal on the model, and the cost J_c of theta recomputed. Pure numpy."""

import time
from dataclasses import dataclass, field

import numpy as np

from ..structure.basis import Structure
from ..model.problem import PointToPoint, make_criterion


MAX_GOAL_DISTANCE = 1e3  # [m] a learned task's goal farther from the base is absurd


class KnowledgeError(RuntimeError):
    """A database that cannot be used: corrupt, foreign or of another schema."""


@dataclass
class LearnedTask:
    """A learned task: its class (robot, structure, q0, qd0), goal and solution.

    ``created``: when it was learned [s, system clock]; of two tasks of one goal, class and
    structure a store keeps the one created later, whatever order they are added in.
    ``newer_stored``: set by a store's add when a task of this goal created later was
    stored and stays (its ``created``; this task then takes that one's id), else None.
    """

    robot: str
    structure: Structure
    q0: np.ndarray
    qd0: np.ndarray
    goal: np.ndarray
    theta: np.ndarray
    cost: float
    trials: int
    compute_s: float = 0.0
    created: float = field(default_factory=time.time)
    task_id: int = None
    newer_stored: float = field(default=None, compare=False)

    def __post_init__(self):
        for name in ('q0', 'qd0', 'goal', 'theta'):
            value = np.asarray(getattr(self, name), dtype=float)
            if value.ndim != 1 or not np.all(np.isfinite(value)):
                raise ValueError(f'{name} must be a finite vector')
            setattr(self, name, value)
        if len(self.q0) != self.structure.n_joints or len(self.qd0) != len(self.q0):
            raise ValueError('q0 and qd0 must have one value per joint of the structure')
        if len(self.theta) != self.structure.dim:
            raise ValueError(f'theta must have {self.structure.dim} values')
        if not (np.isfinite(self.cost) and self.trials >= 0):
            raise ValueError('cost must be finite and trials >= 0')

    @property
    def class_key(self):
        return task_class(self.robot, self.structure, self.q0, self.qd0)

    def as_dict(self):
        return {'id': self.task_id, 'robot': self.robot, 'structure': self.structure.as_dict(),
                'q0': self.q0.tolist(), 'qd0': self.qd0.tolist(), 'goal': self.goal.tolist(),
                'theta': self.theta.tolist(), 'cost': self.cost, 'trials': self.trials,
                'compute_s': self.compute_s, 'created': self.created}


def task_class(robot, structure, q0, qd0):
    """Tasks that can share knowledge: same robot, T, joints and initial state."""
    state = ','.join(f'{v:.9g}' for v in np.concatenate([q0, qd0]))
    return f'{robot}|T={structure.T:.9g}|n={structure.n_joints}|{state}'


@dataclass(frozen=True)
class TaskChecks:
    """Bounds a learned task must meet before a store keeps it (see :func:`check_task`).

    ``max_structure_size`` basis functions per joint; ``goal_radius`` [m]: how far theta's
    endpoint on the model may lie from the goal (0: not checked — a true robot unlike its
    model needs another theta than the model, and its endpoint on the model can be metres off);
    ``cost_tolerance``: relative disagreement allowed between the stated J_c and J_c of
    theta recomputed; ``max_theta``: bound on every |theta_i| [rad/s^2 per basis unit];
    ``max_trials``: trials a task may claim.
    """

    max_structure_size: int = 16
    goal_radius: float = 0.25
    cost_tolerance: float = 1e-3
    max_theta: float = 1e4
    max_trials: int = 1_000_000

    def __post_init__(self):
        if not (self.max_structure_size >= 1 and self.goal_radius >= 0
                and self.cost_tolerance > 0 and self.max_theta > 0 and self.max_trials >= 1):
            raise ValueError('task checks need max_structure_size >= 1, max_trials >= 1, '
                             'goal_radius >= 0 and positive cost_tolerance and max_theta')


def check_task(task, robot, weights, checks=TaskChecks()):
    """Refuse ``task`` (ValueError with the reason) unless it is plausible on ``robot``.

    Checks, cheapest first: the structure is at most ``checks.max_structure_size`` per joint;
    goal and theta finite, |theta_i| <= ``max_theta``, cost >= 0, 0 <= trials <=
    ``max_trials``; the goal within MAX_GOAL_DISTANCE of the base; theta's endpoint on the
    model ``h(q_T(theta))`` (eqn 18) within ``goal_radius`` [m] of the goal (unless 0); the
    stated cost equals ``J_c(theta)`` (eqn 30, or the
    inertia weighting ``weights``) to ``cost_tolerance`` relative.
    """
    if task.structure.size > checks.max_structure_size:
        raise ValueError(f'structure {task.structure.key} has {task.structure.size} basis '
                         f'functions per joint, more than max_structure_size '
                         f'{checks.max_structure_size}')
    if task.structure.n_joints != robot.nq or len(task.goal) != len(robot.task_axes):
        raise ValueError(f'task has {task.structure.n_joints} joints and a {len(task.goal)}-D '
                         f'goal; the robot has {robot.nq} joints and {len(robot.task_axes)} '
                         'task axes')
    biggest = float(np.max(np.abs(task.theta)))
    if biggest > checks.max_theta:
        raise ValueError(f'|theta| reaches {biggest:.3g}, beyond max_theta {checks.max_theta:g}')
    if not (np.isfinite(task.cost) and task.cost >= 0):
        raise ValueError(f'cost {task.cost!r} is not a finite non-negative J_c')
    if not 0 <= task.trials <= checks.max_trials:
        raise ValueError(f'{task.trials} trials is outside [0, {checks.max_trials}]')
    if not np.linalg.norm(task.goal) <= MAX_GOAL_DISTANCE:
        raise ValueError(f'goal {task.goal.tolist()} is more than {MAX_GOAL_DISTANCE:g} m away')
    problem = PointToPoint(robot, task.structure, task.q0, task.qd0, task.goal)
    if checks.goal_radius > 0:
        reached = problem.endpoint(task.theta)
        miss = float(np.linalg.norm(reached - task.goal))
        if not miss <= checks.goal_radius:  # also catches a non-finite miss
            raise ValueError(f'theta reaches {np.round(reached, 4).tolist()} on the model, '
                             f'{miss:.3g} m from its goal {task.goal.tolist()} (goal_radius '
                             f'{checks.goal_radius:g} m)')
    cost = make_criterion(problem, weights).value(task.theta)
    if abs(cost - task.cost) > checks.cost_tolerance * cost + 1e-9:
        raise ValueError(f'stated cost {task.cost:.6g} disagrees with J_c of theta '
                         f'{cost:.6g} (cost_tolerance {checks.cost_tolerance:g})')
