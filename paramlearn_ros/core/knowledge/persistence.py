"""The knowledge store's SQLite file: its schema (version 4; versions 1 to 3 migrated),
the records of tasks with their checksums, and opening a file that is ours (created or
migrated in one IMMEDIATE transaction, so that stores starting at once on one file are
safe). Pure Python, numpy and sqlite3."""

import functools
import itertools
import json
import sqlite3
import time
import zlib
from pathlib import Path

import numpy as np

from ..structure.basis import Structure
from .tasks import KnowledgeError, LearnedTask


APPLICATION_ID = 0x504C524E  # 'PLRN': marks our database files
SCHEMA_VERSION = 4
BUSY_TIMEOUT_S = 30.0  # [s] a connection waits this long for another's write transaction
# (a bulk load of 1M tasks holds the write lock for about 10 s on this machine)
# What SQLite raises on a damaged file: a damaged record header can claim a size that it
# reports as out of memory (SQLITE_NOMEM, Python's MemoryError).
_UNREADABLE = (sqlite3.DatabaseError, UnicodeDecodeError, MemoryError)
LOAD_CHUNK = 8192  # rows fetched at a time when the index is loaded
BULK_CACHE_KIB = 65536  # SQLite's page cache during add_many (its goal look-ups) [KiB]


class StorageError(KnowledgeError):
    """The database could not do what was asked though nothing is wrong with the request
    or the file's contents: a full disk, a read-only file or file system, an I/O error, a
    lock held longer than BUSY_TIMEOUT_S. Nothing was written; the same request may succeed
    once the fault is gone."""


def storage_fault(path, error, what='cannot read the stored tasks'):
    """The KnowledgeError of an SQLite ``error`` on ``path``: a StorageError for an
    operational one (SQLITE_FULL, SQLITE_IOERR, SQLITE_READONLY, SQLITE_BUSY, SQLITE_CANTOPEN:
    the environment's fault), else a KnowledgeError saying ``what`` (a damaged file)."""
    if isinstance(error, sqlite3.OperationalError):
        return StorageError(f'{path}: {error}')
    return KnowledgeError(f'{what}: {error}')


def storage_errors(method):
    """``method`` of a store with every sqlite3.Error it lets through raised as the
    :func:`storage_fault` of the store's path (callers handle KnowledgeError only)."""
    @functools.wraps(method)
    def guarded(self, *arguments, **keywords):
        try:
            return method(self, *arguments, **keywords)
        except sqlite3.Error as error:
            raise storage_fault(self.path, error, f'{self.path}') from error
    return guarded


# Schema 2 adds task_groups (one row per class, structure and goal dimension), each task's
# group_id, its ``vector``: goal then theta as little-endian float64, what the index loads
# without parsing text (the JSON columns stay the readable record), and a CRC-32
# ``checksum`` of record and vector, verified whenever a record is read. The index
# tasks_vectors covers what the in-memory index loads (a compact copy, kept by SQLite);
# tasks_goals finds the stored task a new one of its goal replaces; schema 1's index on
# class_key (unused) is dropped. Schema 3 adds to task_groups each group's count of tasks
# and sums of their costs and trials, kept by triggers in every write's transaction (what
# summary() answers from). Schema 4 adds what lets stores sharing the file see each
# other's writes: a change counter (store_revision, one row, incremented once by every write
# transaction, under the write lock: revisions are in commit order), each task's
# ``revision`` (of the transaction that last wrote it) and removed_tasks (ids deleted, with
# their revision), filled by a trigger.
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
_SCHEMA_4 = (
    'CREATE TABLE IF NOT EXISTS store_revision (value INTEGER NOT NULL)',
    'INSERT INTO store_revision (value) SELECT 0 WHERE NOT EXISTS '
    '(SELECT 1 FROM store_revision)',
    'CREATE TABLE IF NOT EXISTS removed_tasks (task_id INTEGER NOT NULL, '
    'revision INTEGER NOT NULL)',
    'CREATE INDEX IF NOT EXISTS removed_tasks_revision ON removed_tasks (revision)',
    'UPDATE tasks SET revision = 0 WHERE revision IS NULL',
    'CREATE INDEX IF NOT EXISTS tasks_revision ON tasks (revision)',
    'CREATE TRIGGER IF NOT EXISTS tasks_removed AFTER DELETE ON tasks BEGIN '
    'INSERT INTO removed_tasks (task_id, revision) SELECT OLD.id, value FROM store_revision; '
    'END')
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
_INSERT = (f'INSERT INTO tasks (class_key, group_id, {_RECORD}, vector, checksum, revision) '
           f'VALUES ({", ".join("?" * 15)})')
_UPDATE = (f'UPDATE tasks SET {" = ?, ".join(_RECORD.split(", "))} = ?, vector = ?, '
           'checksum = ?, revision = ? WHERE id = ?')
_NEXT_REVISION = 'UPDATE store_revision SET value = value + 1 RETURNING value'
_REVISION = 'SELECT value FROM store_revision'
_CHANGED = 'SELECT id, group_id, vector FROM tasks WHERE revision > ? AND revision <= ?'
_REMOVED = 'SELECT task_id FROM removed_tasks WHERE revision > ? AND revision <= ?'
_GROUP = 'SELECT class_key, structure, goal_dim FROM task_groups WHERE id = ?'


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


class _Database:
    """The SQLite side of the store: opening, creating and migrating our file,
    and tasks to and from its rows."""

    # ------------------------------------------------------------- files
    @classmethod
    def _open(cls, path, own=False, query=None):
        """Open our database at ``path`` (created when missing); ``query``: SQLite URI
        parameters to open it with (e.g. ``mode=ro``: read only).

        ``own``: the store's live database, whose older file is migrated; its pages are
        checked as they are read (the index load reads the whole index, records are
        checked against their checksums when read) instead of a whole-file quick_check,
        which other files (load's source, save's target; older files) get. An older file
        that is not ``own`` is only read: its tasks' columns are the same.

        The live database is checked, created or migrated in one IMMEDIATE transaction
        (other connections wait up to BUSY_TIMEOUT_S for it), so that stores opening one
        new or older file at once find it created or migrated exactly once; its WAL journal
        is switched on after that transaction (a refused migration leaves the file's exact
        bytes).
        """
        existing = path != ':memory:' and Path(path).exists() and Path(path).stat().st_size > 0
        if path != ':memory:' and not Path(path).parent.is_dir():  # a wrong path, not a fault
            raise KnowledgeError(f'{path}: no directory {Path(path).parent}')
        uri = query is not None and path != ':memory:'
        try:
            connection = sqlite3.connect(
                f'{Path(path).resolve().as_uri()}?{query}' if uri else path, uri=uri,
                isolation_level=None, check_same_thread=False, timeout=BUSY_TIMEOUT_S)
        except sqlite3.OperationalError as error:
            raise StorageError(f'{path} cannot be opened: {error}') from error
        except sqlite3.DatabaseError as error:
            raise KnowledgeError(f'{path} is not a usable SQLite database: {error}') from error
        try:
            writable = own or not existing
            if writable:
                connection.execute('BEGIN IMMEDIATE')
            try:
                cls._check_or_create(connection, path, own)
            except BaseException:
                if connection.in_transaction:
                    connection.execute('ROLLBACK')
                raise
            if connection.in_transaction:
                connection.execute('COMMIT')
            if path != ':memory:' and writable:
                cls._use_wal(connection, path)
            connection.execute('PRAGMA synchronous = FULL')
            return connection
        except _UNREADABLE as error:
            connection.close()
            raise storage_fault(path, error, f'{path} is not a usable SQLite database') \
                from error
        except BaseException:
            connection.close()
            raise

    @classmethod
    def _check_or_create(cls, connection, path, own):
        """In the open transaction: a new (empty) database gets our schema; ours is checked
        and, when ``own`` and older, migrated; anything else is refused (KnowledgeError)."""
        app_id = connection.execute('PRAGMA application_id').fetchone()[0]
        version = connection.execute('PRAGMA user_version').fetchone()[0]
        empty = not connection.execute('SELECT COUNT(*) FROM sqlite_master').fetchone()[0]
        if app_id == 0 and version == 0 and empty:
            connection.execute(f'PRAGMA application_id = {APPLICATION_ID}')
            connection.execute(f'PRAGMA user_version = {SCHEMA_VERSION}')
            cls._create_schema(connection)
            return
        if app_id != APPLICATION_ID:
            raise KnowledgeError(f'{path} is not a paramlearn knowledge database '
                                 f'(application_id {app_id:#x}); refusing to use it')
        if version not in range(1, SCHEMA_VERSION + 1):
            raise KnowledgeError(f'{path} has schema version {version}, '
                                 f'expected 1 to {SCHEMA_VERSION}')
        connection.execute('PRAGMA cell_size_check = ON')
        check = 'ok' if own and version == SCHEMA_VERSION else \
            connection.execute('PRAGMA quick_check').fetchone()[0]
        if check != 'ok':
            raise KnowledgeError(f'{path} is corrupt: {check[:200]}')
        if version < SCHEMA_VERSION and own:
            cls._migrate(connection, path, version)

    @staticmethod
    def _use_wal(connection, path):
        """Switch to the WAL journal (a no-op when it is on); another connection's
        transaction can keep the switch busy, so it is retried for BUSY_TIMEOUT_S."""
        deadline = time.monotonic() + BUSY_TIMEOUT_S
        while True:
            try:
                mode = connection.execute('PRAGMA journal_mode = WAL').fetchone()[0]
            except sqlite3.OperationalError as error:
                if 'locked' not in str(error) or time.monotonic() > deadline:
                    raise
                mode = None
            if mode == 'wal':
                return
            if time.monotonic() > deadline:
                raise KnowledgeError(f'{path}: the WAL journal cannot be switched on '
                                     f'(journal mode {mode})')
            time.sleep(0.01)

    @staticmethod
    def _create_schema(connection):
        """The tables, indexes and triggers of schema 4, added to what exists (statement by
        statement: executescript would commit a migration's transaction)."""
        for statement in _SCHEMA.split(';')[:-1]:
            connection.execute(statement)
        _Database._add_columns(connection, 'tasks',
                               ('group_id INTEGER', 'vector BLOB', 'checksum INTEGER',
                                'revision INTEGER'))
        for statement in _SCHEMA_2.split(';')[:-1]:
            connection.execute(statement)
        _Database._add_columns(connection, 'task_groups', _GROUP_TOTALS)
        for statement in _TRIGGERS + _SCHEMA_4:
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
        """Schema ``version`` -> 4 in the open transaction (rolled back by the caller on a
        refusal): every step's tables, columns, indexes and triggers added; from version 1,
        group ids and vectors from the JSON columns (KnowledgeError when a stored task is
        malformed); from versions 1 and 2 every group's totals counted; from versions 1 to 3
        the revision 0 for every stored task."""
        try:
            cls._create_schema(connection)
            if version == 1:
                cls._migrate_records(connection)
            if version <= 2:
                connection.execute(_RECOUNT)
            connection.execute(f'PRAGMA user_version = {SCHEMA_VERSION}')
        except KnowledgeError as error:
            raise KnowledgeError(f'{path} cannot be migrated to schema version '
                                 f'{SCHEMA_VERSION}: {error}') from error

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
        except _UNREADABLE as error:
            raise storage_fault('the database', error) from error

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
