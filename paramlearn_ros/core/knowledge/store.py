"""The knowledge store: learned tasks kept per task class and structure, with an in-memory
index (numpy arrays and a grid) per group for fast queries (Lunde & Balchen 1989, §3.2).

:class:`KnowledgeStore` keeps them in an SQLite file (:mod:`.persistence`), each committed in
its own transaction when added; a query transforms the neighbours' thetas to the asked
structure (P_AB) and estimates the first theta (:mod:`.idw`). Pure Python, numpy and
sqlite3: no ROS here."""

import json
import sqlite3
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..structure.basis import Structure, transform
from ..files import replace_atomically
from .idw import WEIGHTINGS, estimate
from .tasks import KnowledgeError, task_class
from .persistence import (BULK_CACHE_KIB, LOAD_CHUNK, SCHEMA_VERSION, _CHANGED, _GROUP, _INSERT,
                          _NEXT_REVISION, _REMOVED, _REVISION, _UNREADABLE, _UPDATE,
                          StorageError, _Database, _goal_texts, storage_errors, storage_fault)


RECENT_BOUND = 4096  # tasks outside a group's grid (brute force) before it is rebuilt
CELL_TASKS = 8  # mean tasks per cell of a group's grid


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
    Rows are kept in ascending id order where appends allow (``ascending``; restored when
    the grid is rebuilt), so that the rows of given ids are found by bisection: a catch-up
    with another store's few writes costs O(k log n), not a pass over every row.
    """

    def __init__(self, structure, goal_dim, capacity=64):
        self.structure = structure
        self.goals = np.empty((capacity, goal_dim))
        self.thetas = np.empty((capacity, structure.dim))
        self.ids = np.empty(capacity, dtype=np.int64)
        self.count = 0
        self.indexed = 0
        self.ascending = True  # ids[:count] ascend
        self._grid = None

    def append(self, ids, goals, thetas):
        """Add rows of (ids, goals, thetas) (sorted by id first), growing the arrays by at
        least an eighth when full; the grid keeps the goals it was built on until it is
        rebuilt."""
        ids = np.asarray(ids, dtype=np.int64)
        if len(ids) > 1 and not (ids[1:] > ids[:-1]).all():
            order = np.argsort(ids, kind='stable')
            ids, goals, thetas = ids[order], np.asarray(goals)[order], np.asarray(thetas)[order]
        if len(ids) and self.count and ids[0] <= self.ids[self.count - 1]:
            self.ascending = False  # an id below the last one (writers committed out of order)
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
        """Rebuild the grid once more than RECENT_BOUND tasks are outside it (the rows put
        in ascending id order first, when they are not)."""
        if self.count - self.indexed > RECENT_BOUND:
            if not self.ascending:
                order = np.argsort(self.ids[:self.count], kind='stable')
                for array in (self.goals, self.thetas, self.ids):
                    array[:self.count] = array[:self.count][order]
                self.ascending = True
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
        ids = np.asarray(ids, dtype=np.int64)
        held = self.ids[:self.count]
        if self.ascending:  # bisection
            positions = np.searchsorted(held, ids)
            hit = positions < self.count
            hit[hit] = held[positions[hit]] == ids[hit]
            rows, found = positions[hit], np.flatnonzero(hit)
        else:
            order = np.argsort(ids)
            rows = np.flatnonzero(np.isin(held, ids))
            found = order[np.searchsorted(ids, held[rows], sorter=order)]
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
        """Bytes of the rows in use (the arrays' room beyond them is never written, so
        the system gives it no memory)."""
        rows = slice(0, self.count)
        return self.goals[rows].nbytes + self.thetas[rows].nbytes + self.ids[rows].nbytes


class KnowledgeStore(_Database):
    """Learned tasks in SQLite (``':memory:'`` allowed), indexed in memory per class.

    Every :meth:`add` is one committed transaction (WAL journal, synchronous FULL), so an
    acknowledged task survives a crash. A group (class, structure) holds one task per goal:
    the newer task of a goal (by ``created``, when it was learned; a tie goes to the later
    write) replaces the stored one under its id, an older one leaves it. A file that is not
    ours is never written; our files of schema versions 1 to 3 are migrated to version 4 in
    one transaction when opened.

    Stores sharing a file see each other's writes: before an answer from the index (query,
    count) the store checks SQLite's ``data_version`` (changed when another connection
    committed) and, when it changed, reads the tasks written and removed since the
    revision its index holds (:meth:`_catch_up`); a write catches up under the write lock
    first, so the index never misses a revision.
    """

    def __init__(self, path=':memory:', max_structure_size=None):
        """``max_structure_size``: stored tasks on larger structures (basis functions per
        joint) stay in the file but are not indexed, so queries never transform them;
        ``unindexed`` counts them."""
        self.path = str(path)
        self.max_structure_size = max_structure_size
        self.unindexed = 0
        self.read_only = ''  # why the database is open read only ('' when writable)
        try:
            self._connection = self._open_writable()
        except StorageError as error:  # a read-only file or file system: queries go on
            self._connection = self._open_read_only(error)
            self.read_only = str(error)
        self._groups = {}
        self._group_keys = {}  # task_groups id -> group key (None: not indexed), kept
        self._transforms = {}  # (stored, asked structure) -> (P_AB, residual), kept
        self._revision = 0  # the store_revision the index holds
        self._data_version = None
        try:
            self._reload_index()
        except sqlite3.Error as error:
            self._connection.close()
            raise storage_fault(self.path, error) from error
        except KnowledgeError:
            self._connection.close()
            raise

    def close(self):
        self._connection.close()

    def _open_writable(self):
        """Our database opened to write; StorageError when it cannot be written (SQLite
        opens a file it cannot write read only: a write that changes nothing, rolled back,
        tells)."""
        connection = self._open(self.path, own=True)
        if self.path == ':memory:':
            return connection
        try:
            connection.execute('BEGIN IMMEDIATE')
            try:
                connection.execute('UPDATE store_revision SET value = value')
            finally:
                connection.execute('ROLLBACK')
        except sqlite3.Error as error:
            connection.close()
            raise storage_fault(self.path, error, f'{self.path}: cannot write') from error
        return connection

    def _open_read_only(self, error):
        """Our database at ``path`` opened read only after ``error`` (a StorageError) when
        it could not be opened to write: ``mode=ro``, or on a read-only file system where
        SQLite cannot keep its WAL index, ``immutable=1`` provided no WAL holds commits the
        file lacks. Raises ``error`` when that is not possible (no file, an older schema:
        not migrated read only)."""
        path = Path(self.path)
        if self.path == ':memory:' or not path.is_file() or not path.stat().st_size:
            raise error
        wal = Path(f'{self.path}-wal')
        try:
            connection = self._open(self.path, query='mode=ro')
        except StorageError:
            if wal.exists() and wal.stat().st_size:
                raise error from None
            connection = self._open(self.path, query='mode=ro&immutable=1')
        if connection.execute('PRAGMA user_version').fetchone()[0] != SCHEMA_VERSION:
            connection.close()
            raise error
        return connection

    def _writable(self):
        """Make a store opened read only writable when its file is now (a fresh read-write
        connection takes over); StorageError, nothing written, while it is not."""
        if not self.read_only:
            return
        try:
            connection = self._open_writable()
        except StorageError as error:
            raise StorageError(f'{self.path} is read only: {error}') from error
        self._connection.close()
        self._connection, self.read_only, self._data_version = connection, '', None

    def _reload_index(self):
        """The index read anew, in one read transaction (a snapshot: other stores may write
        meanwhile), with the revision it holds."""
        self._data_version = self._connection.execute('PRAGMA data_version').fetchone()[0]
        self._connection.execute('BEGIN')
        try:
            revision, = self._connection.execute(_REVISION).fetchone()
            self._groups, self.unindexed = self._read_index(self._connection,
                                                            self.max_structure_size)
        finally:
            self._connection.execute('COMMIT')
        self._revision = revision

    # ------------------------------------------------- others' writes
    def _sync(self):
        """Catch up with other connections' commits when SQLite's data_version says there
        were any (a cheap check: no read of the tables)."""
        data_version, = self._connection.execute('PRAGMA data_version').fetchone()
        if data_version != self._data_version:
            self._data_version = data_version
            self._catch_up()

    def _catch_up(self):
        """Apply to the index the tasks written and removed after the revision it holds.

        The counter is read first: every revision up to it is committed (a revision is taken
        under the write lock), so the rows of revisions up to it that the next statements
        read are complete; a row rewritten meanwhile has a later revision and is read by the
        next catch-up. Idempotent: rows are applied as replacements or additions by id.
        """
        revision, = self._connection.execute(_REVISION).fetchone()
        if revision == self._revision:
            return
        window = (self._revision, revision)
        try:
            removed = [row[0] for row in self._connection.execute(_REMOVED, window)]
            changed = self._connection.execute(_CHANGED, window).fetchall()
        except _UNREADABLE as error:
            raise storage_fault(self.path, error) from error
        self._apply_changes(removed, changed)
        self._revision = revision

    def _apply_changes(self, removed, changed):
        """Index ``removed`` (ids deleted) and ``changed`` (rows of id, group id, vector)."""
        written = {}
        for task_id, group_id, vector in changed:
            key = self._group_key(group_id)
            if key is None:
                continue
            width = 8 * (key[2] + key[1].dim)
            if not isinstance(vector, bytes) or len(vector) != width:
                raise KnowledgeError(f'stored task {task_id} has a malformed vector')
            written.setdefault(key, ({}, {}, set()))[1][task_id] = vector
        if removed:
            for key in self._groups:
                written.setdefault(key, ({}, {}, set()))[2].update(removed)
        for group in self._index(written):
            group.refresh()
        self.unindexed = self._count_unindexed()

    def _group_key(self, group_id):
        """The group key (class key, structure, goal dimension) of a task_groups id; None
        for a group on a structure beyond max_structure_size (not indexed)."""
        if group_id not in self._group_keys:
            row = self._connection.execute(_GROUP, (group_id,)).fetchone()
            if row is None:
                raise KnowledgeError(f'stored tasks of group {group_id}, which does not exist')
            class_key, structure_text, goal_dim = row
            try:
                structure = Structure.from_dict(json.loads(structure_text))
            except (ValueError, KeyError, TypeError) as error:
                raise KnowledgeError(f'stored task group {group_id} is malformed: '
                                     f'{error}') from error
            too_big = self.max_structure_size is not None and \
                structure.size > self.max_structure_size
            key = (class_key, structure, int(goal_dim))
            self._group_keys[group_id] = None if too_big else key
        return self._group_keys[group_id]

    def _count_unindexed(self):
        """Stored tasks on structures beyond max_structure_size, from the groups' totals."""
        if self.max_structure_size is None:
            return 0
        total = 0
        for structure_text, tasks in self._connection.execute(
                'SELECT structure, tasks FROM task_groups WHERE tasks > 0'):
            if json.loads(structure_text)['size'] > self.max_structure_size:
                total += tasks
        return total

    @classmethod
    def _read_index(cls, connection, max_structure_size=None):
        """The in-memory index of every stored task and the count of those unindexed (on
        structures beyond ``max_structure_size``): per group, its vectors fetched in chunks
        straight into arrays preallocated to the group's size and RECENT_BOUND rows more (the
        first writes of other stores sharing the file copy no arrays: 0.1-0.3 s at 1M tasks),
        then its grid built."""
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
                group = _Group(structure, goal_dim, capacity=count + RECENT_BOUND)
                cls._fill(connection, group, group_id, count)
                group.refresh()
                indexed[(class_key, structure, goal_dim)] = group
        except _UNREADABLE as error:
            raise storage_fault('the database', error) from error
        return indexed, unindexed

    @staticmethod
    def _fill(connection, group, group_id, count):
        """Read the group's ``count`` ids and vectors (goal, theta) into ``group``, chunk by
        chunk."""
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
        if group.count != count:
            raise KnowledgeError(f'task group {group_id} changed while it was read')

    def _index(self, written):
        """Bring the in-memory index up to date with the rows ``_insert`` wrote ({group key:
        (rows inserted, rows replaced, ids deleted)}, rows as {id: vector}); returns the
        groups written."""
        groups = []
        for key, (inserted, replaced, deleted) in written.items():
            _, structure, goal_dim = key
            group = self._groups.get(key)
            if group is None:
                if not (inserted or replaced):
                    continue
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
    @storage_errors
    def add(self, task):
        """Store ``task`` in its own committed transaction (replacing a stored task of its
        class, structure and goal unless that one was created later, see :meth:`_insert`;
        then ``task.newer_stored`` is that one's ``created``); returns its id."""
        for group in self._index(self._insert([task])):
            group.refresh()
        return task.task_id

    @storage_errors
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
        replaces it unless a stored one is newer (a later ``created``; the stored one then
        stays and the task takes its id): the stored row keeps its id and takes the newer
        task's record (theta, cost, trials, compute_s, created, q0 and qd0 as given), and
        further rows of that goal (duplicates older versions stored) are deleted. The
        transaction takes the next revision of the change counter for every row it writes.
        """
        written = {}
        self._writable()
        with self._transaction():
            self._catch_up()  # under the write lock: the index misses no revision
            revision, = self._connection.execute(_NEXT_REVISION).fetchone()
            if replace:
                self._connection.execute('DELETE FROM tasks')
            groups = {}  # rolled back with the transaction
            for task in tasks:
                class_key = task.class_key
                group_id = self._group_id(self._connection, task, class_key, groups)
                record, vector = self._record(task), self._vector(task)
                checksum = self._checksum(record, vector)
                inserted, replaced, deleted = written.setdefault(
                    (class_key, task.structure, len(task.goal)), ({}, {}, set()))
                texts = _goal_texts(task.goal, record[4])
                stored = self._connection.execute(
                    f'SELECT id, created FROM tasks WHERE group_id = ? AND goal IN '
                    f'({", ".join("?" * len(texts))}) ORDER BY id', (group_id, *texts)).fetchall()
                same = [row[0] for row in stored]
                newest = max((row[1] for row in stored), default=None)
                task.newer_stored = None
                if same and newest > task.created:
                    task.task_id = same[0]  # a newer task of this goal is stored: it stays
                    task.newer_stored = newest
                elif same:
                    task.task_id = same[0]
                    self._connection.execute(_UPDATE, (*record, vector, checksum, revision,
                                                       task.task_id))
                    self._connection.executemany('DELETE FROM tasks WHERE id = ?',
                                                 [(i,) for i in same[1:]])
                    deleted.update(same[1:])
                    (inserted if task.task_id in inserted else replaced)[task.task_id] = vector
                else:
                    task.task_id = self._connection.execute(
                        _INSERT, (class_key, group_id, *record, vector, checksum,
                                  revision)).lastrowid
                    inserted[task.task_id] = vector
        self._revision = revision
        return written

    def _transaction(self):
        """A write transaction (BEGIN IMMEDIATE .. COMMIT) that is rolled back whenever its
        body or its COMMIT fails; an SQLite error (a full disk, a read-only file, an I/O
        error: SQLite may have rolled back already) is raised as a StorageError, anything
        else as it was. The index is only updated by the caller after the commit."""
        connection, path = self._connection, self.path

        class _Transaction:
            def __enter__(self):
                try:
                    connection.execute('BEGIN IMMEDIATE')
                except sqlite3.Error as error:
                    raise storage_fault(path, error, f'{path}: cannot write') from error

            def __exit__(self, kind, value, traceback):
                if kind is None:
                    try:
                        connection.execute('COMMIT')
                        return False
                    except sqlite3.Error as error:
                        value = error
                if connection.in_transaction:
                    try:
                        connection.execute('ROLLBACK')
                    except sqlite3.Error:
                        pass  # SQLite ended it itself
                if isinstance(value, sqlite3.Error):
                    raise storage_fault(path, value, f'{path}: not written') from value
                return False
        return _Transaction()

    @storage_errors
    def save(self, path):
        """Write a consistent snapshot to ``path`` atomically (temp file + rename); the live
        database file itself is checkpointed (its WAL folded in) instead."""
        target = Path(path)
        if target.exists() and str(target.resolve()) == self._resolved_path():
            busy, _, _ = self._connection.execute('PRAGMA wal_checkpoint(TRUNCATE)').fetchone()
            if busy:
                raise StorageError(f'{path}: checkpoint blocked by another connection')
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

    @storage_errors
    def load(self, path):
        """Replace the contents with the tasks of the database at ``path`` (schema 1 to 4,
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
    @storage_errors
    def count(self, robot=None):
        """Stored tasks, of ``robot`` (a knowledge key) only when given."""
        self._sync()
        return sum(g.count for (class_key, _, _), g in self._groups.items()
                   if robot is None or class_key.startswith(f'{robot}|T='))

    @storage_errors
    def tasks(self, robot=None, limit=None):
        """Stored tasks read back from their records (of ``robot`` only when given);
        KnowledgeError when a record is damaged."""
        return self._read_tasks(self._connection, robot, limit)

    @storage_errors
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

    @storage_errors
    def index_bytes(self):
        """Memory held by the in-memory index's rows [bytes] (the grids aside)."""
        self._sync()
        return sum(g.nbytes() for g in self._groups.values())

    @storage_errors
    def query(self, robot, structure, q0, qd0, goal, weighting='idw', neighbours=8):
        """Estimate theta on ``structure`` for ``goal``; None when nothing is transferable.

        Learned tasks of the same class on other structures are transformed with P_AB (only
        the neighbours used). The k nearest are the k nearest of the k found in each
        structure's group (its grid and its recent tasks).
        """
        if weighting not in WEIGHTINGS:
            raise ValueError(f'weighting must be one of {WEIGHTINGS}, got {weighting!r}')
        self._sync()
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
