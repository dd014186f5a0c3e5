"""Stored motion knowledge and its transfer to new tasks (Lunde & Balchen 1989, §3.2).

- :func:`estimate` — the first theta of a new task from learned ones: the inverse-distance
  weighted mean of eqns (11)-(13) (``alpha_i = 1/d_i^2``), the unweighted mean, or the
  nearest neighbour, optionally over the k nearest only.
- :class:`KnowledgeStore` — learned tasks in an SQLite file, each committed in its own
  transaction when added, with an in-memory index per task class for fast queries.
- :class:`TaskChecks` / :func:`check_task` — what a store verifies of a task before it
  keeps it: structure size, plausible values, theta reaching its goal on the model, and the
  cost J_c of theta recomputed.

Pure Python, numpy and sqlite3: no ROS here.
"""

import json
import os
import sqlite3
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from scipy.spatial import cKDTree

from .basis import Structure, transform
from .problem import PointToPoint, make_criterion

WEIGHTINGS = ('idw', 'mean', 'nearest')
APPLICATION_ID = 0x504C524E  # 'PLRN': marks our database files
SCHEMA_VERSION = 1
EXACT_HIT = 1e-12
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


class _Group:
    """Learned tasks of one class and one structure, as arrays for fast queries."""

    def __init__(self, structure):
        self.structure = structure
        self.ids, self._goals, self._thetas = [], [], []
        self._cache = None

    def add(self, task):
        self.ids.append(task.task_id)
        self._goals.append(task.goal)
        self._thetas.append(task.theta)
        self._cache = None

    def extend(self, ids, goals, thetas):
        self.ids.extend(ids)
        self._goals.extend(goals)
        self._thetas.extend(thetas)
        self._cache = None

    def arrays(self):
        if self._cache is None:
            self._cache = (np.array(self._goals), np.array(self._thetas), np.array(self.ids))
        return self._cache


_SCHEMA = """
CREATE TABLE IF NOT EXISTS tasks (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    robot TEXT NOT NULL, class_key TEXT NOT NULL, structure TEXT NOT NULL,
    q0 TEXT NOT NULL, qd0 TEXT NOT NULL, goal TEXT NOT NULL, theta TEXT NOT NULL,
    cost REAL NOT NULL, trials INTEGER NOT NULL, compute_s REAL NOT NULL, created REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS tasks_class ON tasks (class_key);
"""


class KnowledgeStore:
    """Learned tasks in SQLite (``':memory:'`` allowed), indexed in memory per class.

    Every :meth:`add` is one committed transaction (WAL journal, synchronous FULL), so an
    acknowledged task survives a crash. A file that is not ours is never written.
    """

    def __init__(self, path=':memory:', max_structure_size=None):
        """``max_structure_size``: stored tasks on larger structures (basis functions per
        joint) stay in the file but are not indexed, so queries never transform them;
        ``unindexed`` counts them."""
        self.path = str(path)
        self.max_structure_size = max_structure_size
        self.unindexed = 0
        self._connection = self._open(self.path)
        self._groups = {}
        self._transforms = {}  # (stored, asked structure) -> (P_AB, residual), kept
        try:
            self._reload_index()
        except KnowledgeError:
            self._connection.close()
            raise

    # ------------------------------------------------------------- files
    @staticmethod
    def _open(path):
        existing = path != ':memory:' and Path(path).exists() and Path(path).stat().st_size > 0
        try:
            connection = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
            if existing:
                app_id = connection.execute('PRAGMA application_id').fetchone()[0]
                if app_id != APPLICATION_ID:
                    connection.close()
                    raise KnowledgeError(f'{path} is not a paramlearn knowledge database '
                                         f'(application_id {app_id:#x}); refusing to use it')
                version = connection.execute('PRAGMA user_version').fetchone()[0]
                if version != SCHEMA_VERSION:
                    connection.close()
                    raise KnowledgeError(f'{path} has schema version {version}, '
                                         f'expected {SCHEMA_VERSION}')
                check = connection.execute('PRAGMA quick_check').fetchone()[0]
                if check != 'ok':
                    connection.close()
                    raise KnowledgeError(f'{path} is corrupt: {check[:200]}')
            else:
                connection.execute(f'PRAGMA application_id = {APPLICATION_ID}')
                connection.execute(f'PRAGMA user_version = {SCHEMA_VERSION}')
            if path != ':memory:':
                connection.execute('PRAGMA journal_mode = WAL')
            connection.execute('PRAGMA synchronous = FULL')
            connection.executescript(_SCHEMA)
            return connection
        except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
            raise KnowledgeError(f'{path} is not a usable SQLite database: {error}') from error

    def close(self):
        self._connection.close()

    def _reload_index(self):
        """Index every stored task, parsing the rows of one class and structure in bulk."""
        self._groups = {}
        self._query_cache = {}
        self.unindexed = 0
        try:
            rows = self._connection.execute(
                'SELECT id, robot, structure, q0, qd0, goal, theta FROM tasks ORDER BY id'
            ).fetchall()
        except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
            raise KnowledgeError(f'cannot read the stored tasks: {error}') from error
        batches = {}
        for row in rows:
            batches.setdefault(row[1:5], []).append(row)
        for (robot, structure_text, q0_text, qd0_text), batch in batches.items():
            try:
                structure = Structure.from_dict(json.loads(structure_text))
                q0, qd0 = np.array(json.loads(q0_text)), np.array(json.loads(qd0_text))
                goals = np.array(json.loads('[' + ','.join(r[5] for r in batch) + ']'), float)
                thetas = np.array(json.loads('[' + ','.join(r[6] for r in batch) + ']'), float)
                valid = (q0.shape == qd0.shape == (structure.n_joints,) and goals.ndim == 2
                         and thetas.shape == (len(batch), structure.dim)
                         and np.all(np.isfinite(goals)) and np.all(np.isfinite(thetas)))
            except (ValueError, KeyError, TypeError):
                valid = False
            if not valid:
                self._read_tasks(self._connection)  # names the malformed task
                raise KnowledgeError(f'stored tasks of {robot} are malformed')
            if self.max_structure_size is not None and \
                    structure.size > self.max_structure_size:
                self.unindexed += len(batch)
                continue
            key = (task_class(robot, structure, q0, qd0), structure)
            self._groups.setdefault(key, _Group(structure)).extend([r[0] for r in batch],
                                                                   goals, thetas)

    @classmethod
    def _read_tasks(cls, connection):
        """Every stored task, validated; KnowledgeError when the file cannot be read."""
        try:
            rows = connection.execute(
                'SELECT id, robot, structure, q0, qd0, goal, theta, cost, trials, compute_s, '
                'created FROM tasks ORDER BY id').fetchall()
        except (sqlite3.DatabaseError, UnicodeDecodeError) as error:
            raise KnowledgeError(f'cannot read the stored tasks: {error}') from error
        return [cls._row_to_task(row) for row in rows]

    @staticmethod
    def _row_to_task(row):
        task_id, robot, structure, q0, qd0, goal, theta, cost, trials, compute_s, created = row
        try:
            return LearnedTask(robot, Structure.from_dict(json.loads(structure)),
                               json.loads(q0), json.loads(qd0), json.loads(goal),
                               json.loads(theta), cost, trials, compute_s, created, task_id)
        except (ValueError, KeyError, TypeError) as error:
            raise KnowledgeError(f'stored task {task_id} is malformed: {error}') from error

    def _index(self, task):
        """Add ``task`` to its group; only the query caches of its own class are dropped."""
        for stale in [k for k in self._query_cache if k[0] == task.class_key]:
            del self._query_cache[stale]
        key = (task.class_key, task.structure)
        group = self._groups.get(key)
        if group is None:
            group = self._groups[key] = _Group(task.structure)
        group.add(task)

    # ------------------------------------------------------------- writes
    def add(self, task):
        """Store ``task`` in its own committed transaction; returns its id."""
        with self._transaction():
            cursor = self._connection.execute(
                'INSERT INTO tasks (robot, class_key, structure, q0, qd0, goal, theta, cost, '
                'trials, compute_s, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)',
                self._task_row(task))
        task.task_id = cursor.lastrowid
        self._index(task)
        return task.task_id

    def add_many(self, tasks):
        """Store many tasks in one transaction (bulk loading)."""
        tasks = list(tasks)
        with self._transaction():
            for task in tasks:
                task.task_id = self._connection.execute(
                    'INSERT INTO tasks (robot, class_key, structure, q0, qd0, goal, theta, '
                    'cost, trials, compute_s, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)',
                    self._task_row(task)).lastrowid
        for task in tasks:
            self._index(task)

    @staticmethod
    def _task_row(task):
        return (task.robot, task.class_key, json.dumps(task.structure.as_dict()),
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
        target.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(dir=target.parent, prefix='.' + target.name)
        os.close(handle)
        try:
            snapshot = sqlite3.connect(temporary)
            with snapshot:
                self._connection.backup(snapshot)
            snapshot.execute('PRAGMA journal_mode = DELETE')
            snapshot.close()
            with open(temporary, 'rb') as stream:
                os.fsync(stream.fileno())
            os.replace(temporary, target)
        finally:
            if os.path.exists(temporary):
                os.remove(temporary)
        return self.count()

    def load(self, path):
        """Replace the contents with the tasks of the database at ``path``."""
        if str(Path(path).resolve()) == self._resolved_path():
            self._reload_index()
            return self.count()
        if not Path(path).is_file():
            raise KnowledgeError(f'no knowledge database at {path}')
        source = KnowledgeStore._open(str(path))
        try:
            tasks = self._read_tasks(source)  # all validated before anything is replaced
        finally:
            source.close()
        with self._transaction():
            self._connection.execute('DELETE FROM tasks')
            self._connection.executemany(
                'INSERT INTO tasks (robot, class_key, structure, q0, qd0, goal, theta, cost, '
                'trials, compute_s, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)',
                [self._task_row(task) for task in tasks])
        self._reload_index()
        return self.count()

    def _resolved_path(self):
        return None if self.path == ':memory:' else str(Path(self.path).resolve())

    # ------------------------------------------------------------- reads
    def count(self, robot=None):
        """Stored tasks, of ``robot`` (a knowledge key) only when given."""
        return sum(len(g.ids) for (class_key, _), g in self._groups.items()
                   if robot is None or class_key.startswith(f'{robot}|T='))

    def tasks(self, robot=None, limit=None):
        query = ('SELECT id, robot, structure, q0, qd0, goal, theta, cost, trials, compute_s, '
                 'created FROM tasks')
        arguments = ()
        if robot is not None:
            query += ' WHERE robot = ?'
            arguments = (robot,)
        query += ' ORDER BY id'
        if limit is not None:
            query += f' LIMIT {int(limit)}'
        return [self._row_to_task(row) for row in self._connection.execute(query, arguments)]

    def summary(self, robot=None):
        """Counts per robot and structure (of ``robot`` only when given), for people."""
        where, arguments = ('WHERE robot = ? ', (robot,)) if robot is not None else ('', ())
        rows = self._connection.execute(
            "SELECT robot, json_extract(structure, '$.family'), json_extract(structure, "
            f"'$.size'), COUNT(*), AVG(cost), AVG(trials) FROM tasks {where}"
            'GROUP BY robot, structure', arguments).fetchall()
        return [{'robot': r[0], 'family': r[1], 'size': r[2], 'tasks': r[3],
                 'mean_cost': r[4], 'mean_trials': r[5]} for r in rows]

    def index_bytes(self):
        """Memory held by the in-memory index [bytes]."""
        return sum(sum(a.nbytes for a in g.arrays()) for g in self._groups.values())

    def query(self, robot, structure, q0, qd0, goal, weighting='idw', neighbours=8):
        """Estimate theta on ``structure`` for ``goal``; None when nothing is transferable.

        Learned tasks of the same class on other structures are transformed with P_AB. The
        k nearest are found with a k-d tree over the class's goals, built once per change.
        """
        key = task_class(robot, structure, np.asarray(q0, float), np.asarray(qd0, float))
        goal = np.asarray(goal, dtype=float)
        if goal.ndim != 1 or not np.all(np.isfinite(goal)):
            raise ValueError(f'goal must be a finite vector, got {goal.tolist()}')
        candidates = self._candidates(key, structure, len(goal))
        if candidates is None:
            return None
        goals, thetas, ids, residuals, tree = candidates
        if 0 < neighbours < len(ids) and weighting != 'nearest':
            _, subset = tree.query(goal, k=neighbours)
            subset = np.atleast_1d(subset)
        elif weighting == 'nearest':
            subset = np.atleast_1d(tree.query(goal, k=1)[1])
        else:
            subset = np.arange(len(ids))
        theta, used, d = estimate(goal, goals[subset], thetas[subset], weighting)
        used = subset[used]
        return Estimate(theta, ids[used].tolist(), goals[used], d, thetas[used],
                        float(residuals[used].max()))

    def _candidates(self, key, structure, task_dim):
        """Goals, thetas on ``structure``, ids, P_AB residuals and a k-d tree of one class."""
        cached = self._query_cache.get((key, structure, task_dim))
        if cached is not None:
            return cached
        goals, thetas, ids, residuals = [], [], [], []
        for (class_key, stored), group in self._groups.items():
            group_goals, group_thetas, group_ids = group.arrays()
            if class_key != key or group_goals.shape[1] != task_dim:
                continue
            residual = 0.0
            if stored != structure:
                P, residual = self._transform(stored, structure)
                group_thetas = group_thetas @ P.T
            goals.append(group_goals)
            thetas.append(group_thetas)
            ids.append(group_ids)
            residuals.append(np.full(len(group_ids), residual))
        if not goals:
            return None
        goals = np.concatenate(goals)
        cached = (goals, np.concatenate(thetas), np.concatenate(ids),
                  np.concatenate(residuals), cKDTree(goals))
        self._query_cache[(key, structure, task_dim)] = cached
        return cached

    def _transform(self, stored, structure):
        """P_AB from ``stored`` to ``structure`` and its residual, computed once per pair."""
        pair = (stored, structure)
        if pair not in self._transforms:
            self._transforms[pair] = transform(stored, structure)
        return self._transforms[pair]
