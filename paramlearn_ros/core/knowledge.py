"""Stored motion knowledge and its transfer to new tasks (Lunde & Balchen 1989, §3.2).

- :func:`estimate` — the first theta of a new task from learned ones: the inverse-distance
  weighted mean of eqns (11)-(13) (``alpha_i = 1/d_i^2``), the unweighted mean, or the
  nearest neighbour, optionally over the k nearest only.
- :class:`KnowledgeStore` — learned tasks in an SQLite file, each committed in its own
  transaction when added, with an in-memory index (numpy arrays and a grid) per task
  class and structure for fast queries.
- :class:`TaskChecks` / :func:`check_task` — what a store verifies of a task before it
  keeps it: structure size, plausible values, theta reaching its goal on the model, and the
  cost J_c of theta recomputed.

Pure Python, numpy and sqlite3: no ROS here.
"""

import itertools
import json
import sqlite3
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .structure.basis import Structure, transform
from .files import replace_atomically
from .model.problem import PointToPoint, make_criterion

WEIGHTINGS = ('idw', 'mean', 'nearest')
APPLICATION_ID = 0x504C524E  # 'PLRN': marks our database files
SCHEMA_VERSION = 3
RECENT_BOUND = 4096  # tasks outside a group's grid (brute force) before it is rebuilt
LOAD_CHUNK = 8192  # rows fetched at a time when the index is loaded
CELL_TASKS = 8  # mean tasks per cell of a group's grid
EXACT_HIT = 1e-12
BULK_CACHE_KIB = 65536  # SQLite's page cache during add_many (its goal look-ups) [KiB]
MAX_GOAL_DISTANCE = 1e3  # [m] a learned task's goal farther from the base is absurd


class KnowledgeError(RuntimeError):
    """A database that cannot be used: corrupt, foreign or of another schema."""


def distance(theta_a, theta_b):
    """Definition 3: distance between two tasks of one structure, |theta_A - theta_B|."""
    return float(np.linalg.norm(np.asarray(theta_a) - np.asarray(theta_b)))


def estimate(goal, goals, thetas, weighting='idw', neighbours=0):
    """Estimate theta for ``goal`` from learned (goals, thetas) (eqns 11-13).

    ``neighbours`` > 0 keeps only that many nearest tasks. Returns (theta, indices used,
    distances d_i = |y*_N - y*_i| of those). A learned goal at distance 0 is returned as is.
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f'weighting must be one of {WEIGHTINGS}, got {weighting!r}')
    goals = np.atleast_2d(np.asarray(goals, dtype=float))
    thetas = np.atleast_2d(np.asarray(thetas, dtype=float))
    goal = np.asarray(goal, dtype=float)
    if len(goals) == 0 or len(goals) != len(thetas):
        raise ValueError('need at least one learned task, with one theta per goal')
    if goal.shape != goals.shape[1:]:
        raise ValueError(f'goal has shape {goal.shape}, learned goals {goals.shape[1:]}')
    d = np.linalg.norm(goals - goal, axis=1)  # eqn (13)
    if weighting == 'nearest':
        neighbours = 1
    if 0 < neighbours < len(d):
        index = np.argpartition(d, neighbours - 1)[:neighbours]
        index = index[np.argsort(d[index])]
    else:
        index = np.argsort(d)
    d = d[index]
    hits = d <= EXACT_HIT
    if np.any(hits):
        return thetas[index[hits]].mean(axis=0), index[hits], d[hits]
    alpha = 1.0 / d ** 2 if weighting == 'idw' else np.ones_like(d)  # eqn (11)
    return alpha @ thetas[index] / alpha.sum(), index, d  # eqn (12)


@dataclass
class LearnedTask:
    """A learned task: its class (robot, structure, q0, qd0), goal and solution."""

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


@dataclass
class Estimate:
    """The answer to a query: theta for the asked structure, and the knowledge used."""

    theta: np.ndarray
    task_ids: list
    goals: np.ndarray
    distances: np.ndarray
    thetas: np.ndarray  # the neighbours' thetas on the asked structure
    residual: float  # worst relative P_AB residual of the transforms used (0 = exact)


class _Grid:
    """Exact k nearest neighbours among low-dimensional points (a group's goals [m]).

    The rows are sorted by their cell in a grid of cubes over the points' bounding box
    (about CELL_TASKS points per cell); a query searches a box of cells around the goal,
    grown until no point outside it can be nearer than the k-th found. Axes spread less
    than a cell's side get one cell, so that the grid has at most 2^D times the cells
    wanted. 4 bytes per point and 8 per cell besides the points, which are not copied.
    """

    def __init__(self, points):
        self.points = points
        self.low = points.min(axis=0)
        span = points.max(axis=0) - self.low
        spread, self.side = span > 0, 1.0
        cells = max(1.0, len(points) / CELL_TASKS)
        while spread.any():
            self.side = float(np.prod(span[spread]) / cells) ** (1 / spread.sum())
            thin = spread & (span < self.side)
            if not thin.any():
                break
            spread &= ~thin
        self.shape = np.where(spread, np.minimum(np.floor(span / self.side), cells) + 1,
                              1).astype(np.int64)
        self._strides = np.append(np.cumprod(self.shape[:0:-1])[::-1], 1)  # C order
        keys = self._cells(points) @ self._strides
        self.order = np.argsort(keys, kind='stable').astype(
            np.int32 if len(points) < 2 ** 31 else np.int64)
        self.starts = np.searchsorted(keys[self.order], np.arange(np.prod(self.shape) + 1))

    def _cells(self, points):
        return np.clip(((points - self.low) / self.side).astype(np.int64), 0, self.shape - 1)

    def nearest(self, goal, k):
        """Rows of the ``k`` points nearest to ``goal`` (all when ``k`` >= their number)."""
        if k >= len(self.points):
            return np.arange(len(self.points))
        centre, radius = self._cells(goal), int(k > 1)
        while True:
            low, high = np.maximum(centre - radius, 0), np.minimum(centre + radius,
                                                                   self.shape - 1)
            rows = self._rows(low, high)
            if len(rows) < k:
                radius += 1
                continue
            d = np.linalg.norm(self.points[rows] - goal, axis=1)
            nearest = np.argpartition(d, k - 1)[:k]
            reach, margin = d[nearest].max(), self._margin(goal, low, high)
            if reach <= margin:
                return rows[nearest]
            radius += max(1, int(np.ceil((reach - margin) / self.side)))

    def _margin(self, goal, low, high):
        """A lower bound on the distance from ``goal`` to any point outside the box of
        cells ``low``..``high`` (inf when the box holds every point); rounding of the cell
        boundaries is allowed for."""
        below = np.where(low > 0, goal - (self.low + low * self.side), np.inf)
        above = np.where(high < self.shape - 1, self.low + (high + 1) * self.side - goal,
                         np.inf)
        return min(below.min(), above.min()) - 1e-9 * self.side

    def _rows(self, low, high):
        """Rows of the points in the cells ``low``..``high`` (inclusive, per axis): one run
        of the sorted rows per line of cells along the last axis."""
        first = low[-1:]
        for a, b, stride in zip(low[:-1], high[:-1], self._strides[:-1]):
            first = (first[:, None] + np.arange(a, b + 1)[None, :] * stride).ravel()
        ends = self.starts[first + high[-1] - low[-1] + 1]
        return np.concatenate([self.order[a:b] for a, b in zip(self.starts[first], ends)])


class _Group:
    """Learned tasks of one class, structure and goal dimension, for fast queries.

    Goals [m], thetas and ids live in preallocated arrays (rows ``[0, count)``, one copy);
    a :class:`_Grid` covers the first ``indexed`` rows and the recent rest is searched by
    brute force, until more than RECENT_BOUND tasks were added and the grid is rebuilt.
    """

    def __init__(self, structure, goal_dim, capacity=64):
        self.structure = structure
        self.goals = np.empty((capacity, goal_dim))
        self.thetas = np.empty((capacity, structure.dim))
        self.ids = np.empty(capacity, dtype=np.int64)
        self.count = 0
        self.indexed = 0
        self._grid = None

    def append(self, ids, goals, thetas):
        """Add rows of (ids, goals, thetas), growing the arrays by at least an eighth when
        full; the grid keeps the goals it was built on until it is rebuilt."""
        end = self.count + len(ids)
        if end > len(self.ids):
            capacity = max(end, len(self.ids) + len(self.ids) // 8 + RECENT_BOUND)
            for name in ('goals', 'thetas', 'ids'):
                old = getattr(self, name)
                grown = np.empty((capacity,) + old.shape[1:], dtype=old.dtype)
                grown[:self.count] = old[:self.count]
                setattr(self, name, grown)
        self.ids[self.count:end] = ids
        self.goals[self.count:end] = goals
        self.thetas[self.count:end] = thetas
        self.count = end

    def refresh(self):
        """Rebuild the grid once more than RECENT_BOUND tasks are outside it."""
        if self.count - self.indexed > RECENT_BOUND:
            self._grid = _Grid(self.goals[:self.count])
            self.indexed = self.count

    def nearest(self, goal, k):
        """Rows of the ``k`` tasks nearest to ``goal`` (all rows when ``k`` is 0 or at least
        ``count``) and their distances |goal - goal_i| (eqn 13)."""
        if 0 < k < self.count:
            self.refresh()
            rows = np.arange(self.indexed, self.count)
            if self.indexed:
                found = self._grid.nearest(goal, k)
                rows = np.concatenate([found, rows])
        else:
            rows = np.arange(self.count)
        return rows, np.linalg.norm(self.goals[rows] - goal, axis=1)

    def update(self, ids, goals, thetas):
        """Write (``goals``, ``thetas``) over the rows of ``ids``; returns a mask of the ids
        not held here (rows another store wrote to a shared file). The grid stays valid: a
        replaced task keeps its goal."""
        order = np.argsort(ids)
        rows = np.flatnonzero(np.isin(self.ids[:self.count], ids))
        found = order[np.searchsorted(ids, self.ids[rows], sorter=order)]
        self.goals[rows], self.thetas[rows] = goals[found], thetas[found]
        missing = np.ones(len(ids), dtype=bool)
        missing[found] = False
        return missing

    def remove(self, ids):
        """Drop the rows of ``ids`` (the rest keep their order); the grid is rebuilt when
        next needed."""
        keep = ~np.isin(self.ids[:self.count], np.asarray(ids, dtype=np.int64))
        if keep.all():
            return
        count = int(keep.sum())
        for array in (self.goals, self.thetas, self.ids):
            array[:count] = array[:self.count][keep]
        self.count, self.indexed, self._grid = count, 0, None

    def nbytes(self):
        return self.goals.nbytes + self.thetas.nbytes + self.ids.nbytes


# Schema 2 adds task_groups (one row per class, structure and goal dimension), each task's
# group_id, its ``vector``: goal then theta as little-endian float64, what the index loads
# without parsing text (the JSON columns stay the readable record), and a CRC-32
# ``checksum`` of record and vector, verified whenever a record is read. The index
# tasks_vectors covers what the in-memory index loads (a compact copy, kept by SQLite);
# tasks_goals finds the stored task a new one of its goal replaces; schema 1's index on
# class_key (unused) is dropped. Schema 3 adds to task_groups each group's count of tasks
# and sums of their costs and trials, kept by triggers in every write's transaction (what
# summary() answers from).
_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    robot TEXT NOT NULL, class_key TEXT NOT NULL, structure TEXT NOT NULL,
    q0 TEXT NOT NULL, qd0 TEXT NOT NULL, goal TEXT NOT NULL, theta TEXT NOT NULL,
    cost REAL NOT NULL, trials INTEGER NOT NULL, compute_s REAL NOT NULL, created REAL NOT NULL
);
"""
_SCHEMA_2 = """
CREATE TABLE IF NOT EXISTS task_groups (
    id INTEGER PRIMARY KEY, class_key TEXT NOT NULL, structure TEXT NOT NULL,
    goal_dim INTEGER NOT NULL, UNIQUE (class_key, structure, goal_dim)
);
DROP INDEX IF EXISTS tasks_class;
DROP INDEX IF EXISTS tasks_group;
CREATE INDEX IF NOT EXISTS tasks_vectors ON tasks (group_id, id, vector);
CREATE INDEX IF NOT EXISTS tasks_goals ON tasks (group_id, goal);
"""
_GROUP_TOTALS = ('tasks INTEGER NOT NULL DEFAULT 0', 'cost_sum REAL NOT NULL DEFAULT 0',
                 'trials_sum INTEGER NOT NULL DEFAULT 0')
_ADD_TO_GROUP = ('UPDATE task_groups SET tasks = tasks + 1, cost_sum = cost_sum + NEW.cost, '
                 'trials_sum = trials_sum + NEW.trials WHERE id = NEW.group_id;')
_TAKE_FROM_GROUP = ('UPDATE task_groups SET tasks = tasks - 1, cost_sum = cost_sum - OLD.cost, '
                    'trials_sum = trials_sum - OLD.trials WHERE id = OLD.group_id;')
_TRIGGERS = (
    f'CREATE TRIGGER IF NOT EXISTS tasks_added AFTER INSERT ON tasks BEGIN {_ADD_TO_GROUP} END',
    'CREATE TRIGGER IF NOT EXISTS tasks_deleted AFTER DELETE ON tasks BEGIN '
    f'{_TAKE_FROM_GROUP} END',
    'CREATE TRIGGER IF NOT EXISTS tasks_updated AFTER UPDATE OF group_id, cost, trials ON tasks '
    f'BEGIN {_TAKE_FROM_GROUP} {_ADD_TO_GROUP} END')
_RECOUNT = ('UPDATE task_groups SET (tasks, cost_sum, trials_sum) = (SELECT COUNT(*), '
            'TOTAL(cost), COALESCE(SUM(trials), 0) FROM tasks WHERE group_id = task_groups.id)')
_RECORD = 'robot, structure, q0, qd0, goal, theta, cost, trials, compute_s, created'
_INSERT = (f'INSERT INTO tasks (class_key, group_id, {_RECORD}, vector, checksum) VALUES '
           f'({", ".join("?" * 14)})')
_UPDATE = (f'UPDATE tasks SET {" = ?, ".join(_RECORD.split(", "))} = ?, vector = ?, '
           'checksum = ? WHERE id = ?')


def _goal_texts(goal, text):
    """The goal columns' JSON of every vector equal to ``goal``: its ``text``, and with
    each zero coordinate of either sign (-0.0 == 0.0)."""
    zeros = np.flatnonzero(goal == 0)
    if not len(zeros):
        return [text]
    texts = []
    for signs in itertools.product((0.0, -0.0), repeat=len(zeros)):
        equal = goal.copy()
        equal[zeros] = signs
        texts.append(json.dumps(equal.tolist()))
    return texts


class KnowledgeStore:
    """Learned tasks in SQLite (``':memory:'`` allowed), indexed in memory per class.

    Every :meth:`add` is one committed transaction (WAL journal, synchronous FULL), so an
    acknowledged task survives a crash. A group (class, structure) holds one task per goal:
    the newer task of a goal replaces the stored one under its id. A file that is not ours
    is never written; our files of schema versions 1 and 2 are migrated to version 3 in one
    transaction when opened.
    """

    def __init__(self, path=':memory:', max_structure_size=None):
        """``max_structure_size``: stored tasks on larger structures (basis functions per
        joint) stay in the file but are not indexed, so queries never transform them;
        ``unindexed`` counts them."""
        self.path = str(path)
        self.max_structure_size = max_structure_size
        self.unindexed = 0
        self._connection = self._open(self.path, own=True)
        self._groups = {}
        self._transforms = {}  # (stored, asked structure) -> (P_AB, residual), kept
        try:
            self._reload_index()
        except KnowledgeError:
            self._connection.close()
            raise

    # ------------------------------------------------------------- files
    @classmethod
    def _open(cls, path, own=False):
        """Open our database at ``path`` (created when missing).

        ``own``: the store's live database, whose older file is migrated; its pages are
        checked as they are read (the index load reads the whole index, records are
        checked against their checksums when read) instead of a whole-file quick_check,
        which other files (load's source, save's target; older files) get. An older file
        that is not ``own`` is only read: its tasks' columns are the same.
        """
        existing = path != ':memory:' and Path(path).exists() and Path(path).stat().st_size > 0
        try:
            connection = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            version = SCHEMA_VERSION
            if existing:
                app_id = connection.execute('PRAGMA application_id').fetchone()[0]
                if app_id != APPLICATION_ID:
                    connection.close()
                    raise KnowledgeError(f'{path} is not a paramlearn knowledge database '
                                         f'(application_id {app_id:#x}); refusing to use it')
                version = connection.execute('PRAGMA user_version').fetchone()[0]
                if version not in range(1, SCHEMA_VERSION + 1):
                    connection.close()
                    raise KnowledgeError(f'{path} has schema version {version}, '
                                         f'expected 1 to {SCHEMA_VERSION}')
                connection.execute('PRAGMA cell_size_check = ON')
                check = 'ok' if own and version == SCHEMA_VERSION else \
                    connection.execute('PRAGMA quick_check').fetchone()[0]
                if check != 'ok':
                    connection.close()
                    raise KnowledgeError(f'{path} is corrupt: {check[:200]}')
                if version < SCHEMA_VERSION and own:
                    cls._migrate(connection, path, version)
                    version = SCHEMA_VERSION
            else:
                connection.execute(f'PRAGMA application_id = {APPLICATION_ID}')
                connection.execute(f'PRAGMA user_version = {SCHEMA_VERSION}')
            if path != ':memory:':
                connection.execute('PRAGMA journal_mode = WAL')
            connection.execute('PRAGMA synchronous = FULL')
            if version == SCHEMA_VERSION:
                cls._create_schema(connection)
            return connection
        except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
            raise KnowledgeError(f'{path} is not a usable SQLite database: {error}') from error

    @staticmethod
    def _create_schema(connection):
        """The tables, indexes and triggers of schema 3, added to what exists (statement by
        statement: executescript would commit a migration's transaction)."""
        for statement in _SCHEMA.split(';')[:-1]:
            connection.execute(statement)
        KnowledgeStore._add_columns(connection, 'tasks',
                                    ('group_id INTEGER', 'vector BLOB', 'checksum INTEGER'))
        for statement in _SCHEMA_2.split(';')[:-1]:
            connection.execute(statement)
        KnowledgeStore._add_columns(connection, 'task_groups', _GROUP_TOTALS)
        for statement in _TRIGGERS:
            connection.execute(statement)

    @staticmethod
    def _add_columns(connection, table, columns):
        """ALTER ``table`` to have ``columns`` (their definitions) where it lacks them."""
        present = {row[1] for row in connection.execute(f'PRAGMA table_info({table})')}
        for column in columns:
            if column.split()[0] not in present:
                connection.execute(f'ALTER TABLE {table} ADD COLUMN {column}')

    @classmethod
    def _migrate(cls, connection, path, version):
        """Schema ``version`` -> 3 in one transaction (before the WAL journal, so that a
        refusal rolls the file back to its exact bytes): from version 1, group ids and
        vectors from the JSON columns (KnowledgeError when a stored task is malformed); then
        every group's totals counted."""
        connection.execute('BEGIN IMMEDIATE')
        try:
            cls._create_schema(connection)
            if version == 1:
                cls._migrate_records(connection)
            connection.execute(_RECOUNT)
            connection.execute(f'PRAGMA user_version = {SCHEMA_VERSION}')
        except BaseException as error:
            connection.execute('ROLLBACK')
            connection.close()
            if isinstance(error, KnowledgeError):
                raise KnowledgeError(f'{path} cannot be migrated to schema version '
                                     f'{SCHEMA_VERSION}: {error}') from error
            raise
        connection.execute('COMMIT')

    @classmethod
    def _migrate_records(cls, connection):
        """Schema 1 -> 2: each task's group id, vector and checksum from its JSON columns."""
        groups = {}
        cursor = connection.execute(f'SELECT id, {_RECORD} FROM tasks ORDER BY id')
        while True:
            rows = cursor.fetchmany(LOAD_CHUNK)
            if not rows:
                break
            updates = []
            for row in rows:
                task = cls._row_to_task(row)
                vector = cls._vector(task)
                group_id = cls._group_id(connection, task, task.class_key, groups)
                updates.append((group_id, vector, cls._checksum(row[1:], vector),
                                task.task_id))
            connection.executemany('UPDATE tasks SET group_id = ?, vector = ?, checksum = ? '
                                   'WHERE id = ?', updates)

    def close(self):
        self._connection.close()

    def _reload_index(self):
        self._groups, self.unindexed = self._read_index(self._connection,
                                                        self.max_structure_size)

    @classmethod
    def _read_index(cls, connection, max_structure_size=None):
        """The in-memory index of every stored task and the count of those unindexed (on
        structures beyond ``max_structure_size``): per group, its vectors fetched in chunks
        straight into arrays preallocated to the group's size, then its grid built."""
        indexed, unindexed = {}, 0
        try:
            groups = connection.execute(
                'SELECT t.group_id, COUNT(*), g.class_key, g.structure, g.goal_dim FROM tasks t '
                'LEFT JOIN task_groups g ON g.id = t.group_id GROUP BY t.group_id').fetchall()
            for group_id, count, class_key, structure_text, goal_dim in groups:
                if class_key is None:
                    orphan, = connection.execute(
                        'SELECT id FROM tasks WHERE group_id IS ? LIMIT 1', (group_id,)).fetchone()
                    raise KnowledgeError(f'stored task {orphan} belongs to no task group')
                try:
                    structure = Structure.from_dict(json.loads(structure_text))
                    if int(goal_dim) != goal_dim or goal_dim < 1:
                        raise ValueError(f'goal dimension {goal_dim!r}')
                except (ValueError, KeyError, TypeError) as error:
                    raise KnowledgeError(f'stored task group {group_id} is malformed: '
                                         f'{error}') from error
                if max_structure_size is not None and structure.size > max_structure_size:
                    unindexed += count
                    continue
                group = _Group(structure, goal_dim, capacity=count)
                cls._fill(connection, group, group_id)
                group.refresh()
                indexed[(class_key, structure, goal_dim)] = group
        except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
            raise KnowledgeError(f'cannot read the stored tasks: {error}') from error
        return indexed, unindexed

    @staticmethod
    def _fill(connection, group, group_id):
        """Read the group's ids and vectors (goal, theta) into ``group``, chunk by chunk."""
        goal_dim = group.goals.shape[1]
        width = goal_dim + group.structure.dim
        cursor = connection.execute(
            'SELECT id, vector FROM tasks WHERE group_id = ? ORDER BY id', (group_id,))
        while True:
            rows = cursor.fetchmany(LOAD_CHUNK)
            if not rows:
                break
            ids, vectors = zip(*rows)
            try:
                if set(map(len, vectors)) != {8 * width}:
                    raise TypeError
            except TypeError:  # a missing or foreign vector
                bad = next(i for i, v in zip(ids, vectors)
                           if not isinstance(v, bytes) or len(v) != 8 * width)
                raise KnowledgeError(f'stored task {bad} has a malformed vector') from None
            values = np.frombuffer(b''.join(vectors), dtype='<f8').reshape(len(rows), width)
            if not np.isfinite(values).all():
                finite = np.isfinite(values).all(axis=1)
                raise KnowledgeError(f'stored task {ids[int(np.argmin(finite))]} is not '
                                     'finite')
            group.append(ids, values[:, :goal_dim], values[:, goal_dim:])
        if group.count != len(group.ids):
            raise KnowledgeError(f'task group {group_id} changed while it was read')

    @classmethod
    def _read_tasks(cls, connection, robot=None, limit=None):
        """Stored tasks (of ``robot`` only when given), each record validated (in schema 2
        against its checksum and vector); KnowledgeError when one cannot be read."""
        query, arguments = f'SELECT id, {_RECORD}', ()
        try:
            if connection.execute('PRAGMA user_version').fetchone()[0] >= 2:
                query += ', vector, checksum'
            query += ' FROM tasks'
            if robot is not None:
                query += ' WHERE robot = ?'
                arguments = (robot,)
            query += ' ORDER BY id'
            if limit is not None:
                query += f' LIMIT {int(limit)}'
            return [cls._row_to_task(row) for row in connection.execute(query, arguments)]
        except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
            raise KnowledgeError(f'cannot read the stored tasks: {error}') from error

    @classmethod
    def _row_to_task(cls, row):
        """The task of a row (id, record[, vector, checksum])."""
        task_id, record = row[0], row[1:11]
        if len(row) > 11 and row[12] != cls._checksum(record, row[11]):
            raise KnowledgeError(f'stored task {task_id} fails its checksum: damaged')
        robot, structure, q0, qd0, goal, theta, cost, trials, compute_s, created = record
        try:
            task = LearnedTask(robot, Structure.from_dict(json.loads(structure)),
                               json.loads(q0), json.loads(qd0), json.loads(goal),
                               json.loads(theta), cost, trials, compute_s, created, task_id)
        except (ValueError, KeyError, TypeError) as error:
            raise KnowledgeError(f'stored task {task_id} is malformed: {error}') from error
        if len(row) > 11 and row[11] != cls._vector(task):
            raise KnowledgeError(f'stored task {task_id}: its vector disagrees with its record')
        return task

    def _index(self, written):
        """Bring the in-memory index up to date with the rows ``_insert`` wrote ({group key:
        (rows inserted, rows replaced, ids deleted)}, rows as {id: vector}); returns the
        groups written."""
        groups = []
        for key, (inserted, replaced, deleted) in written.items():
            _, structure, goal_dim = key
            group = self._groups.get(key)
            if group is None:
                group = self._groups[key] = _Group(structure, goal_dim)
            if deleted:
                group.remove(list(deleted))
            ids, goals, thetas = self._arrays(replaced, goal_dim, structure.dim)
            missing = group.update(ids, goals, thetas) if replaced else np.zeros(0, bool)
            new_ids, new_goals, new_thetas = self._arrays(inserted, goal_dim, structure.dim)
            group.append(np.concatenate([ids[missing], new_ids]),
                         np.concatenate([goals[missing], new_goals]),
                         np.concatenate([thetas[missing], new_thetas]))
            groups.append(group)
        return groups

    @staticmethod
    def _arrays(rows, goal_dim, theta_dim):
        """(ids, goals, thetas) of rows {id: vector}."""
        ids = np.fromiter(rows, dtype=np.int64, count=len(rows))
        values = np.frombuffer(b''.join(rows.values()), dtype='<f8').reshape(
            len(ids), goal_dim + theta_dim)
        return ids, values[:, :goal_dim], values[:, goal_dim:]

    # ------------------------------------------------------------- writes
    def add(self, task):
        """Store ``task`` in its own committed transaction (replacing a stored task of its
        class, structure and goal, see :meth:`_insert`); returns its id."""
        group, = self._index(self._insert([task]))
        group.refresh()
        return task.task_id

    def add_many(self, tasks):
        """Store many tasks (any iterable, consumed one at a time) in one transaction (bulk
        loading; a later task of a goal replaces an earlier one as in :meth:`add`), with a
        page cache of BULK_CACHE_KIB meanwhile."""
        default, = self._connection.execute('PRAGMA cache_size').fetchone()
        self._connection.execute(f'PRAGMA cache_size = {-BULK_CACHE_KIB}')
        try:
            self._index(self._insert(tasks))
        finally:
            self._connection.execute(f'PRAGMA cache_size = {default}')

    def _insert(self, tasks, replace=False):
        """Write ``tasks`` in one transaction (after deleting every stored task when
        ``replace``), setting their ids; returns per group key the rows inserted and
        replaced ({id: vector}) and the ids deleted.

        A task of the same class, structure and goal (an equal goal vector) as a stored one
        replaces it: the stored row keeps its id and takes the newer task's record (theta,
        cost, trials, compute_s, created, q0 and qd0 as given), and further rows of that goal
        (duplicates older versions stored) are deleted.
        """
        written = {}
        with self._transaction():
            if replace:
                self._connection.execute('DELETE FROM tasks')
                self._connection.execute('DELETE FROM task_groups')
            groups = {}  # rolled back with the transaction
            for task in tasks:
                class_key = task.class_key
                group_id = self._group_id(self._connection, task, class_key, groups)
                record, vector = self._record(task), self._vector(task)
                checksum = self._checksum(record, vector)
                inserted, replaced, deleted = written.setdefault(
                    (class_key, task.structure, len(task.goal)), ({}, {}, set()))
                texts = _goal_texts(task.goal, record[4])
                same = [row[0] for row in self._connection.execute(
                    f'SELECT id FROM tasks WHERE group_id = ? AND goal IN '
                    f'({", ".join("?" * len(texts))}) ORDER BY id', (group_id, *texts))]
                if same:
                    task.task_id = same[0]
                    self._connection.execute(_UPDATE, (*record, vector, checksum, task.task_id))
                    self._connection.executemany('DELETE FROM tasks WHERE id = ?',
                                                 [(i,) for i in same[1:]])
                    deleted.update(same[1:])
                    (inserted if task.task_id in inserted else replaced)[task.task_id] = vector
                else:
                    task.task_id = self._connection.execute(
                        _INSERT, (class_key, group_id, *record, vector, checksum)).lastrowid
                    inserted[task.task_id] = vector
        return written

    @staticmethod
    def _group_id(connection, task, class_key, known):
        """The task_groups id of ``task``'s group (``class_key``: its class), created when
        new; ``known`` caches them."""
        key = (class_key, json.dumps(task.structure.as_dict()), len(task.goal))
        if key not in known:
            connection.execute('INSERT OR IGNORE INTO task_groups (class_key, structure, '
                               'goal_dim) VALUES (?, ?, ?)', key)
            known[key] = connection.execute(
                'SELECT id FROM task_groups WHERE class_key = ? AND structure = ? AND '
                'goal_dim = ?', key).fetchone()[0]
        return known[key]

    @staticmethod
    def _vector(task):
        return np.concatenate([task.goal, task.theta]).astype('<f8').tobytes()

    @staticmethod
    def _checksum(record, vector):
        """CRC-32 of a task's record (the _RECORD columns' values) and vector."""
        return zlib.crc32(repr((tuple(record), vector)).encode())

    @staticmethod
    def _record(task):
        """The values of the _RECORD columns of ``task``."""
        return (task.robot, json.dumps(task.structure.as_dict()),
                json.dumps(task.q0.tolist()), json.dumps(task.qd0.tolist()),
                json.dumps(task.goal.tolist()), json.dumps(task.theta.tolist()),
                float(task.cost), int(task.trials), float(task.compute_s), float(task.created))

    def _transaction(self):
        connection = self._connection

        class _Transaction:
            def __enter__(self):
                connection.execute('BEGIN IMMEDIATE')

            def __exit__(self, kind, value, traceback):
                connection.execute('COMMIT' if kind is None else 'ROLLBACK')
                return False
        return _Transaction()

    def save(self, path):
        """Write a consistent snapshot to ``path`` atomically (temp file + rename); the live
        database file itself is checkpointed (its WAL folded in) instead."""
        target = Path(path)
        if target.exists() and str(target.resolve()) == self._resolved_path():
            busy, _, _ = self._connection.execute('PRAGMA wal_checkpoint(TRUNCATE)').fetchone()
            if busy:
                raise KnowledgeError(f'{path}: checkpoint blocked by another connection')
            return self.count()
        if target.exists():
            KnowledgeStore._open(str(target)).close()  # refuse to replace a foreign file

        def write(temporary):
            snapshot = sqlite3.connect(temporary)
            with snapshot:
                self._connection.backup(snapshot)
            snapshot.execute('PRAGMA journal_mode = DELETE')
            snapshot.close()

        replace_atomically(target, write)
        return self.count()

    def load(self, path):
        """Replace the contents with the tasks of the database at ``path`` (schema 1 or 2,
        left as it is)."""
        if str(Path(path).resolve()) == self._resolved_path():
            self._reload_index()
            return self.count()
        if not Path(path).is_file():
            raise KnowledgeError(f'no knowledge database at {path}')
        source = KnowledgeStore._open(str(path))
        try:  # all validated before anything is replaced
            if source.execute('PRAGMA user_version').fetchone()[0] >= 2:
                self._read_index(source)
            tasks = self._read_tasks(source)
        finally:
            source.close()
        self._insert(tasks, replace=True)
        self._reload_index()
        return self.count()

    def _resolved_path(self):
        return None if self.path == ':memory:' else str(Path(self.path).resolve())

    # ------------------------------------------------------------- reads
    def count(self, robot=None):
        """Stored tasks, of ``robot`` (a knowledge key) only when given."""
        return sum(g.count for (class_key, _, _), g in self._groups.items()
                   if robot is None or class_key.startswith(f'{robot}|T='))

    def tasks(self, robot=None, limit=None):
        """Stored tasks read back from their records (of ``robot`` only when given);
        KnowledgeError when a record is damaged."""
        return self._read_tasks(self._connection, robot, limit)

    def summary(self, robot=None):
        """Counts, mean cost and mean trials per robot and structure (of ``robot`` only when
        given), for people: from the totals task_groups keeps per group (no scan of the
        tasks), including tasks the index leaves out."""
        totals = {}
        for class_key, structure, tasks, cost_sum, trials_sum in self._connection.execute(
                'SELECT class_key, structure, tasks, cost_sum, trials_sum FROM task_groups '
                'WHERE tasks > 0'):
            owner = class_key.rpartition('|T=')[0]  # class keys start '<robot>|T='
            if robot is None or owner == robot:
                total = totals.setdefault((owner, structure), np.zeros(3))
                total += (tasks, cost_sum, trials_sum)
        summary = []
        for (owner, structure), (tasks, cost_sum, trials_sum) in sorted(totals.items()):
            shape = json.loads(structure)
            summary.append({'robot': owner, 'family': shape['family'], 'size': shape['size'],
                            'tasks': int(tasks), 'mean_cost': float(cost_sum / tasks),
                            'mean_trials': float(trials_sum / tasks)})
        return summary

    def index_bytes(self):
        """Memory held by the arrays of the in-memory index [bytes] (the grids aside)."""
        return sum(g.nbytes() for g in self._groups.values())

    def query(self, robot, structure, q0, qd0, goal, weighting='idw', neighbours=8):
        """Estimate theta on ``structure`` for ``goal``; None when nothing is transferable.

        Learned tasks of the same class on other structures are transformed with P_AB (only
        the neighbours used). The k nearest are the k nearest of the k found in each
        structure's group (its grid and its recent tasks).
        """
        if weighting not in WEIGHTINGS:
            raise ValueError(f'weighting must be one of {WEIGHTINGS}, got {weighting!r}')
        key = task_class(robot, structure, np.asarray(q0, float), np.asarray(qd0, float))
        goal = np.asarray(goal, dtype=float)
        if goal.ndim != 1 or not np.all(np.isfinite(goal)):
            raise ValueError(f'goal must be a finite vector, got {goal.tolist()}')
        groups = [group for (class_key, _, goal_dim), group in self._groups.items()
                  if class_key == key and goal_dim == len(goal) and group.count]
        if not groups:
            return None
        total = sum(group.count for group in groups)
        k = 1 if weighting == 'nearest' else neighbours if 0 < neighbours < total else 0
        found = [(group, *group.nearest(goal, k)) for group in groups]
        d = np.concatenate([distances for _, _, distances in found])
        if 0 < k < len(d):
            keep = np.zeros(len(d), dtype=bool)
            keep[np.argpartition(d, k - 1)[:k]] = True
            ends = np.cumsum([len(rows) for _, rows, _ in found])
            found = [(group, rows[keep[end - len(rows):end]], None)
                     for (group, rows, _), end in zip(found, ends)]
        goals, thetas, ids, residuals = [], [], [], []
        for group, rows, _ in found:
            group_thetas, residual = group.thetas[rows], 0.0
            if group.structure != structure:
                P, residual = self._transform(group.structure, structure)
                group_thetas = group_thetas @ P.T
            goals.append(group.goals[rows])
            thetas.append(group_thetas)
            ids.append(group.ids[rows])
            residuals.append(np.full(len(rows), residual))
        goals, thetas, ids, residuals = (np.concatenate(a) for a in (goals, thetas, ids,
                                                                     residuals))
        theta, used, d = estimate(goal, goals, thetas, weighting)
        return Estimate(theta, ids[used].tolist(), goals[used], d, thetas[used],
                        float(residuals[used].max()))

    def _transform(self, stored, structure):
        """P_AB from ``stored`` to ``structure`` and its residual, computed once per pair."""
        pair = (stored, structure)
        if pair not in self._transforms:
            self._transforms[pair] = transform(stored, structure)
        return self._transforms[pair]
