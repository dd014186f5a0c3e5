"""The knowledge store's SQLite file: its schema (version 3; versions 1 and 2 migrated),
the records of tasks with their checksums, and opening a file that is ours. Pure Python,
numpy and sqlite3."""

import itertools
import json
import sqlite3
import zlib
from pathlib import Path

import numpy as np

from ..structure.basis import Structure
from .tasks import KnowledgeError, LearnedTask


APPLICATION_ID = 0x504C524E  # 'PLRN': marks our database files
SCHEMA_VERSION = 3
LOAD_CHUNK = 8192  # rows fetched at a time when the index is loaded
BULK_CACHE_KIB = 65536  # SQLite's page cache during add_many (its goal look-ups) [KiB]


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


class _Database:
    """The SQLite side of the store: opening, creating and migrating our file,
    and tasks to and from its rows."""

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
        _Database._add_columns(connection, 'tasks',
                               ('group_id INTEGER', 'vector BLOB', 'checksum INTEGER'))
        for statement in _SCHEMA_2.split(';')[:-1]:
            connection.execute(statement)
        _Database._add_columns(connection, 'task_groups', _GROUP_TOTALS)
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
