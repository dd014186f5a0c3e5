"""The knowledge store on PostgreSQL: the shared store of robots on several machines.

:class:`PostgresKnowledgeStore` keeps the schema and semantics of the SQLite store
(:mod:`.persistence`): one task per class, structure and goal, the newest (by ``created``)
wins, each write one transaction with the groups' totals kept by a trigger in it, a change
counter taken under a row lock (revisions in commit order). Every store on the database
follows the others' writes through the server's notifications: a trigger on the counter
NOTIFYs each new revision when its transaction commits, a connection of the store's own
LISTENs (:class:`_Listener`), and a query catches up only when a revision it lacks was
notified; without that connection (lost, or refused) a query reads the counter first, as
before it. Concurrent writers of one goal leave one row: an upsert on the unique index
(group, goal) with a "newer wins" condition. Migrations are versioned (schema_migrations)
and applied under an advisory lock. Connections come from a pool (psycopg 3,
psycopg_pool), which replaces broken ones: after a server restart the first use of an old
connection fails, later ones succeed. Pure Python, numpy and psycopg: no ROS here."""

import contextlib
import json
import os
import select
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import numpy as np
import psycopg
import psycopg.sql
from psycopg import pq
from psycopg_pool import ConnectionPool, PoolTimeout

from .persistence import (_CHANGED, _NEXT_REVISION, _REMOVED, _REVISION, SCHEMA_VERSION,
                          StorageError, _Database, storage_errors)
from . import store as store_module
from .store import KnowledgeStore, _Group
from .tasks import KnowledgeError
from ..files import replace_atomically

POOL_SIZE = 4  # connections a store keeps at most (one is used at a time; spares for reconnects)
CONNECT_TIMEOUT_S = 10.0  # [s] to connect when the store opens
WRITE_TIMEOUT_S = 2.0  # [s] a write waits this long for a connection (server down: refused)
SYNC_TIMEOUT_S = 0.2  # [s] a query waits this long for one to catch up (else: the index as is)
RETRY_S = 1.0  # [s] while the server is away, a query tries to catch up at most this often
RECONNECT_TIMEOUT_S = 365 * 86400.0  # [s] the pool keeps trying to reconnect (no give-up)
UPSERT_BATCH = 2000  # tasks per pipelined executemany of a bulk write
INDEX_CHUNK = 100_000  # ids (so tasks at most) fetched per round trip when the index is
# loaded: 11 MB of planar4 vectors, far below PostgreSQL's 1 GB limit on one value
LOAD_CONNECTIONS = 2  # connections loading the index at once (this machine's 2 cores; at
# most the pool's size - 1: the session's connection holds the snapshot they share; a pool
# of one: that connection alone)
LOCK_KEY = 0x504C524E  # 'PLRN': the advisory lock migrations are applied under
CHANNEL = 'paramlearn_revision'  # the notifications of new revisions (payload: the revision)
LISTEN_CONNECT_TIMEOUT_S = 5.0  # [s] a lost listening connection's reconnect waits this long
LISTEN_RETRY_MAX_S = 5.0  # [s] at most this between its attempts (1, 2, 4, 5, 5 .. s): a
# server back after an outage is listened to again within this (queries poll meanwhile)
CLOSE_JOIN_S = LISTEN_CONNECT_TIMEOUT_S + 1.0  # [s] close() waits this long for the thread
# A server that vanishes without closing the connection (a cut cable, a host powered off)
# is noticed by TCP keepalives after about 5 + 3 x 2 = 11 s of silence, or when 10 s of
# unacknowledged data time out; Unix sockets ignore these (a closed one reads as EOF at once)
LISTEN_KEEPALIVE = {'keepalives': 1, 'keepalives_idle': 5, 'keepalives_interval': 2,
                    'keepalives_count': 3, 'tcp_user_timeout': 10_000}
_BAD = (psycopg.Error, PoolTimeout)

# Version 1: the SQLite schema 4 with PostgreSQL's types. ``goal_key``: the goal as
# little-endian float64 with -0.0 made 0.0 (equal goals, equal keys), unique per group.
# The trigger keeps the groups' totals row by row, except in a bulk write (the setting
# paramlearn.bulk_write on for its transaction), which recounts the groups it wrote before
# it commits: thousands of updates of one group's row in one transaction would each have
# to walk that row's versions. tasks_group covers what the index load reads (index-only
# scans once autovacuum has marked the pages all-visible: 200k tasks 0.5 s instead of 1.2 s).
MIGRATIONS = (
    (1, (
        'CREATE TABLE task_groups (id BIGSERIAL PRIMARY KEY, class_key TEXT NOT NULL, '
        'structure TEXT NOT NULL, goal_dim INTEGER NOT NULL, tasks BIGINT NOT NULL DEFAULT 0, '
        'cost_sum DOUBLE PRECISION NOT NULL DEFAULT 0, trials_sum BIGINT NOT NULL DEFAULT 0, '
        'UNIQUE (class_key, structure, goal_dim))',
        'CREATE TABLE tasks (id BIGSERIAL PRIMARY KEY, robot TEXT NOT NULL, '
        'class_key TEXT NOT NULL, group_id BIGINT NOT NULL REFERENCES task_groups (id), '
        'structure TEXT NOT NULL, q0 TEXT NOT NULL, qd0 TEXT NOT NULL, goal TEXT NOT NULL, '
        'theta TEXT NOT NULL, cost DOUBLE PRECISION NOT NULL, trials BIGINT NOT NULL, '
        'compute_s DOUBLE PRECISION NOT NULL, created DOUBLE PRECISION NOT NULL, '
        'vector BYTEA NOT NULL, checksum BIGINT NOT NULL, revision BIGINT NOT NULL, '
        'goal_key BYTEA NOT NULL)',
        'CREATE UNIQUE INDEX tasks_goals ON tasks (group_id, goal_key)',
        'CREATE INDEX tasks_group ON tasks (group_id, id) INCLUDE (vector)',  # index-only
        'CREATE INDEX tasks_revision ON tasks (revision)',
        'CREATE TABLE store_revision (value BIGINT NOT NULL)',
        'INSERT INTO store_revision (value) VALUES (0)',
        'CREATE TABLE removed_tasks (task_id BIGINT NOT NULL, revision BIGINT NOT NULL)',
        'CREATE INDEX removed_tasks_revision ON removed_tasks (revision)',
        """CREATE FUNCTION paramlearn_tasks_changed() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
            IF COALESCE(current_setting('paramlearn.bulk_write', true), '') <> 'on' THEN
                IF TG_OP IN ('DELETE', 'UPDATE') THEN
                    UPDATE task_groups SET tasks = tasks - 1, cost_sum = cost_sum - OLD.cost,
                        trials_sum = trials_sum - OLD.trials WHERE id = OLD.group_id;
                END IF;
                IF TG_OP IN ('INSERT', 'UPDATE') THEN
                    UPDATE task_groups SET tasks = tasks + 1, cost_sum = cost_sum + NEW.cost,
                        trials_sum = trials_sum + NEW.trials WHERE id = NEW.group_id;
                END IF;
            END IF;
            IF TG_OP = 'DELETE' THEN
                INSERT INTO removed_tasks (task_id, revision)
                    SELECT OLD.id, value FROM store_revision;
            END IF;
            RETURN NULL;
        END $$""",
        'CREATE TRIGGER tasks_changed AFTER INSERT OR UPDATE OR DELETE ON tasks '
        'FOR EACH ROW EXECUTE FUNCTION paramlearn_tasks_changed()',
    )),
    # Version 2: each new revision NOTIFYs CHANNEL (delivered when its transaction commits,
    # never when it rolls back), whichever code wrote it
    (2, (
        f"""CREATE FUNCTION paramlearn_revision_notify() RETURNS trigger LANGUAGE plpgsql AS $$
        BEGIN
            PERFORM pg_notify('{CHANNEL}', NEW.value::text);
            RETURN NULL;
        END $$""",
        'CREATE TRIGGER revision_notify AFTER UPDATE ON store_revision FOR EACH ROW '
        'EXECUTE FUNCTION paramlearn_revision_notify()',
    )),
)
PG_SCHEMA_VERSION = MIGRATIONS[-1][0]

_COLUMNS = ('class_key, group_id, robot, structure, q0, qd0, goal, theta, cost, trials, '
            'compute_s, created, vector, checksum, revision, goal_key')
_UPSERT = (f'INSERT INTO tasks ({_COLUMNS}) VALUES ({", ".join(["%s"] * 16)}) '
           'ON CONFLICT (group_id, goal_key) DO UPDATE SET robot = EXCLUDED.robot, '
           'structure = EXCLUDED.structure, q0 = EXCLUDED.q0, qd0 = EXCLUDED.qd0, '
           'goal = EXCLUDED.goal, theta = EXCLUDED.theta, cost = EXCLUDED.cost, '
           'trials = EXCLUDED.trials, compute_s = EXCLUDED.compute_s, '
           'created = EXCLUDED.created, vector = EXCLUDED.vector, '
           'checksum = EXCLUDED.checksum, revision = EXCLUDED.revision '
           'WHERE tasks.created <= EXCLUDED.created RETURNING id')


# The tasks removed (no group) and written in a window of revisions, in one statement
_CHANGES = (f'{_REMOVED.replace("task_id", "task_id, NULL::BIGINT, NULL::BYTEA", 1)} '
            f'UNION ALL {_CHANGED}').replace('?', '%s')


def is_postgres_url(database):
    return str(database).startswith(('postgresql://', 'postgres://'))


def shown_url(url):
    """``url`` without its password (for logs)."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname + (f':{parts.port}' if parts.port else '')
    netloc = f'{parts.username}:***@{host}' if parts.username else host
    return urlunsplit(parts._replace(netloc=netloc))


def goal_key(goal):
    """The goal's bytes with -0.0 as 0.0 (equal goals, equal keys)."""
    return (np.asarray(goal, dtype=float) + 0.0).astype('<f8').tobytes()


class _Connection:
    """A psycopg connection that takes the SQLite store's statements (``?`` placeholders)."""

    def __init__(self, raw):
        self.raw = raw

    def execute(self, statement, arguments=()):
        return self.raw.execute(statement.replace('?', '%s'), arguments)


class _Listener:
    """A connection of its own that LISTENs to CHANNEL: the highest revision notified
    (``notified``), and ``epoch``, one more for each new listening connection (the writes
    committed before its LISTEN were not notified to it: the store reads the counter once
    when the epoch changed), or for a notification that names no revision.

    A thread keeps the connection's socket drained (the server never holds notifications
    back for a store that is not queried), notices its loss at once (a closed socket reads
    as EOF; a silent one by LISTEN_KEEPALIVE) and connects again, retried after 1, 2, 4 s ..
    at most LISTEN_RETRY_MAX_S apart; :meth:`check` drains it too, under the same lock, so a
    query never waits for that thread. Only the thread closes the connection."""

    def __init__(self, url):
        self.url = url
        self.notified = 0
        self.epoch = 0
        self.error = ''  # why there is no listening connection ('' while there is one)
        self._connection = None
        self._broken = False  # the connection failed; the thread closes it
        self._lock = threading.Lock()
        self._closing = threading.Event()
        self._wake_read, self._wake_write = os.pipe()
        os.set_blocking(self._wake_write, False)
        try:
            self._connect(CONNECT_TIMEOUT_S)
        except psycopg.Error as error:  # the store polls until the thread gets one
            self.error = f'{shown_url(url)}: {error}'
        self._thread = threading.Thread(target=self._run, name='paramlearn_listener',
                                        daemon=True)
        self._thread.start()

    @property
    def listening(self):
        return self._connection is not None and not self._broken

    @property
    def backend_pid(self):
        """The server process of the listening connection (None without one)."""
        connection = self._connection
        return None if connection is None else connection.pgconn.backend_pid

    def check(self):
        """(listening, highest revision notified, epoch), with what the socket holds read."""
        with self._lock:
            if self.listening:
                self._drain()
            return self.listening, self.notified, self.epoch

    def close(self):
        self._closing.set()
        self._wake()
        self._thread.join(CLOSE_JOIN_S)
        with self._lock:
            if self._connection is not None:
                self._connection.close()
                self._connection = None
        if not self._thread.is_alive():
            os.close(self._wake_read)
            os.close(self._wake_write)

    def _connect(self, timeout):
        connection = psycopg.connect(self.url, autocommit=True,
                                     connect_timeout=max(2, round(timeout)), **LISTEN_KEEPALIVE)
        try:
            connection.execute(f'LISTEN {CHANNEL}')
        except BaseException:
            connection.close()
            raise
        with self._lock:
            if self._closing.is_set():  # closed meanwhile: the store is gone
                connection.close()
                return
            self._connection, self._broken, self.error = connection, False, ''
            self.epoch += 1

    def _drain(self):
        """Read what the socket holds (never blocks; under the lock): the notifications'
        revisions; a failed connection marked broken and the thread woken to close it."""
        try:
            pgconn = self._connection.pgconn
            pgconn.consume_input()
            while (notify := pgconn.notifies()) is not None:
                try:
                    self.notified = max(self.notified, int(notify.extra))
                except ValueError:  # not one of ours: read the counter to be sure
                    self.epoch += 1
            if pgconn.status != pq.ConnStatus.OK:
                raise psycopg.OperationalError('the listening connection is closed')
        except (psycopg.Error, OSError) as error:
            self._broken, self.error = True, f'{shown_url(self.url)}: {error}'
            self._wake()

    def _wake(self):
        try:
            os.write(self._wake_write, b'\0')
        except (BlockingIOError, OSError):  # a wake-up is pending already, or closed
            pass

    def _run(self):
        delay = 0.0  # [s] before the next attempt to connect
        while not self._closing.is_set():
            if self._connection is None:
                if select.select([self._wake_read], [], [], delay)[0]:
                    os.read(self._wake_read, 4096)
                    continue
                try:
                    self._connect(LISTEN_CONNECT_TIMEOUT_S)
                    delay = 0.0
                except psycopg.Error as error:
                    self.error = f'{shown_url(self.url)}: {error}'
                    delay = min(max(2 * delay, RETRY_S), LISTEN_RETRY_MAX_S)
                continue
            try:
                ready = select.select([self._connection.fileno(), self._wake_read], [], [])[0]
            except (psycopg.Error, OSError, ValueError) as error:  # no socket any more
                ready, self._broken, self.error = [], True, f'{shown_url(self.url)}: {error}'
            if self._wake_read in ready:
                os.read(self._wake_read, 4096)
            with self._lock:
                if not self._broken:
                    self._drain()
                if self._broken:
                    connection, self._connection = self._connection, None
                    connection.close()


class PostgresKnowledgeStore(KnowledgeStore):
    """Learned tasks in a PostgreSQL database (``postgresql://user@host:port/db``), indexed
    in memory per class as :class:`KnowledgeStore`.

    Queries answer from the index without a round trip to the server while the store
    listens (``listening``) and no revision beyond the index's was notified; when one was,
    the query first catches up with what other stores wrote. So a query may miss another
    store's write for as long as its notification takes to arrive (usually before the
    writer's acknowledgement; bench fleet's ``notify_lag_ms``, the catch-up included, is
    about a millisecond here, tens on a loaded machine); a write of this store is in its
    own answers at once. Without the listening connection every query reads the change
    counter first (one round trip), and once the connection is back the counter is read
    again: no write is missed. When the server cannot be reached the index answers as it
    is (queries go on), and writes raise KnowledgeError.
    """

    def __init__(self, url, max_structure_size=None, pool_size=POOL_SIZE):
        self.path = str(url)
        self.max_structure_size = max_structure_size
        self.unindexed = 0
        self.reachable = True  # the last round trip to the server succeeded
        self.read_only = ''  # as KnowledgeStore's: never, the server refuses writes instead
        self._connection = None  # the session's connection while one is open
        self._groups, self._group_keys, self._transforms = {}, {}, {}
        self._revision = 0
        self._listener = None
        self._epoch = 0  # the listener's epoch the index is caught up with
        self._pool = ConnectionPool(self.path, min_size=1, max_size=pool_size, open=False,
                                    kwargs={'autocommit': True},
                                    timeout=WRITE_TIMEOUT_S,
                                    reconnect_timeout=RECONNECT_TIMEOUT_S,
                                    name='paramlearn_knowledge')
        self._away_since = None  # time.monotonic() of the last failed catch-up
        try:
            self._pool.open(wait=True, timeout=CONNECT_TIMEOUT_S)
            self._listener = _Listener(self.path)  # first: every later commit is notified
            with self._session(CONNECT_TIMEOUT_S):
                self._migrate_database()
                self._reload_index()
        except _BAD as error:  # the server away or refusing: it may be back later
            self.close()
            raise StorageError(f'{shown_url(self.path)}: {error}') from error
        except BaseException:
            self.close()
            raise

    def close(self):
        listener, self._listener = self._listener, None
        if listener is not None:
            listener.close()
        self._pool.close()

    @property
    def listening(self):
        """Other stores' writes reach this store as notifications (no round trip per
        query); False: its queries read the change counter (see :class:`_Listener`)."""
        return self._listener is not None and self._listener.listening

    @property
    def listen_error(self):
        """Why the store does not listen ('' when it does)."""
        return '' if self._listener is None else self._listener.error

    @contextlib.contextmanager
    def _session(self, timeout=None):
        """A pooled connection (waited for ``timeout`` [s], default WRITE_TIMEOUT_S) bound to
        ``self._connection`` (re-entrant); psycopg and pool errors (the server away, a full
        disk, a read-only server, a timeout) become StorageError: the transaction they
        interrupted is rolled back by the server, nothing of it was written."""
        if self._connection is not None:
            yield self._connection
            return
        try:
            with self._pool.connection(timeout=timeout) as raw:
                self._connection = _Connection(raw)
                try:
                    yield self._connection
                finally:
                    self._connection = None
        except _BAD as error:
            raise StorageError(f'{shown_url(self.path)}: {error}') from error

    # ------------------------------------------------------------- schema
    def _migrate_database(self):
        """Apply the migrations not yet applied, in one transaction under an advisory lock
        (stores starting at once apply each exactly once); KnowledgeError when the
        database holds something else or a newer schema."""
        raw = self._connection.raw
        with raw.transaction():
            raw.execute('SELECT pg_advisory_xact_lock(%s)', (LOCK_KEY,))
            tables = {row[0] for row in raw.execute(
                "SELECT tablename FROM pg_tables WHERE schemaname = current_schema()")}
            if tables and 'schema_migrations' not in tables:
                raise KnowledgeError(f'{shown_url(self.path)} holds tables that are not a '
                                     'paramlearn knowledge store; refusing to use it')
            # nothing is written when the schema is up to date: a read-only database (a
            # standby) is served, its writes refused with StorageError
            if 'schema_migrations' not in tables:
                raw.execute('CREATE TABLE schema_migrations (version INTEGER PRIMARY KEY, '
                            'applied DOUBLE PRECISION NOT NULL, sqlite_schema INTEGER NOT '
                            'NULL)')
            applied = {row[0] for row in raw.execute('SELECT version FROM schema_migrations')}
            if applied and max(applied) > PG_SCHEMA_VERSION:
                raise KnowledgeError(f'{shown_url(self.path)} has schema version '
                                     f'{max(applied)}, expected 1 to {PG_SCHEMA_VERSION}')
            for version, statements in MIGRATIONS:
                if version in applied:
                    continue
                for statement in statements:
                    raw.execute(statement)
                raw.execute('INSERT INTO schema_migrations VALUES (%s, %s, %s)',
                            (version, time.time(), SCHEMA_VERSION))

    def schema_version(self):
        with self._session() as connection:
            return connection.execute('SELECT MAX(version) FROM schema_migrations').fetchone()[0]

    # ------------------------------------------------------------- the index
    def _reload_index(self):
        """The index read anew in one REPEATABLE READ snapshot: the groups and their sizes
        from task_groups' totals (kept in every write's transaction, so consistent with the
        tasks in the snapshot; no scan of the tasks), then every group's ids and vectors by
        chunks (:meth:`_chunks`), fetched by LOAD_CONNECTIONS connections at once that
        share the snapshot (pg_export_snapshot): the server's share of the load runs on as
        many backends."""
        epoch = self._listener.epoch  # before the snapshot: later writes are notified
        with self._session() as connection:
            raw = connection.raw
            with raw.transaction():
                raw.execute('SET TRANSACTION ISOLATION LEVEL REPEATABLE READ READ ONLY')
                revision, = connection.execute(_REVISION).fetchone()
                snapshot, = raw.execute('SELECT pg_export_snapshot()').fetchone()
                groups, unindexed, chunks = {}, 0, []
                for group_id, count in raw.execute(
                        'SELECT id, tasks FROM task_groups WHERE tasks > 0 ORDER BY id'
                ).fetchall():
                    key = self._group_key(group_id)
                    if key is None:
                        unindexed += count
                        continue
                    groups[key] = self._new_group(key, count)
                    chunks += self._chunks(raw, group_id, key)
                workers = min(LOAD_CONNECTIONS, self._pool.max_size - 1)
                if workers < 1:  # a pool of one connection: this one reads it all
                    cursor, workers = raw.cursor(binary=True), 1
                    fetched = [[self._fetch_chunk(raw, cursor, *chunk) for chunk in chunks]]
                else:
                    parts = [chunks[k::workers] for k in range(workers)]
                    with ThreadPoolExecutor(workers) as pool:
                        fetched = list(pool.map(self._fetch_chunks, [snapshot] * workers,
                                                parts))
                for k in range(len(chunks)):  # in order: ascending ids per group
                    key, ids, values = fetched[k % workers][k // workers]
                    groups[key].append(ids, values[:, :key[2]], values[:, key[2]:])
                    fetched[k % workers][k // workers] = None  # freed
                for group in groups.values():
                    group.refresh()
            self._groups, self.unindexed, self._revision = groups, unindexed, revision
            self._epoch = epoch

    @staticmethod
    def _new_group(key, count):
        """A group for ``count`` tasks and RECENT_BOUND more (the first writes of other
        stores after the load copy no arrays: 0.1-0.3 s at 1M tasks)."""
        return _Group(key[1], key[2], capacity=count + store_module.RECENT_BOUND)

    @staticmethod
    def _chunks(raw, group_id, key):
        """The group's chunks to load: (group id, key, first id exclusive, last inclusive),
        ranges of INDEX_CHUNK ids (so at most that many tasks each)."""
        low, high = raw.execute('SELECT MIN(id), MAX(id) FROM tasks WHERE group_id = %s',
                                (group_id,)).fetchone()
        if low is None:
            return []
        return [(group_id, key, first, first + INDEX_CHUNK)
                for first in range(low - 1, high, INDEX_CHUNK)]

    def _fetch_chunks(self, snapshot, chunks):
        """[(key, ids, vectors)] of ``chunks`` (see :meth:`_fetch_chunk`), read on a pooled
        connection of its own in the exported ``snapshot``."""
        if not chunks:
            return []
        with self._pool.connection(timeout=CONNECT_TIMEOUT_S) as raw:
            with raw.transaction():
                raw.execute('SET TRANSACTION ISOLATION LEVEL REPEATABLE READ READ ONLY')
                raw.execute(psycopg.sql.SQL('SET TRANSACTION SNAPSHOT {}').format(
                    psycopg.sql.Literal(snapshot)))
                cursor = raw.cursor(binary=True)  # bytea as bytes, not hex text
                return [self._fetch_chunk(raw, cursor, *chunk) for chunk in chunks]

    @staticmethod
    def _fetch_chunk(raw, cursor, group_id, key, first, last):
        """(key, ids, vectors as rows of goal then theta) of the group's tasks with ids in
        (``first``, ``last``]: two byte strings from one aggregation (ids big-endian int8,
        vectors concatenated, in the same row order; no ORDER BY, so no sort whatever plan
        the server picks, even on a table it has no statistics of yet), sorted by id here
        when the plan did not give them in order (an index-only scan of tasks_group does);
        KnowledgeError naming a task whose vector is malformed or not finite."""
        width = 8 * (key[2] + key[1].dim)
        ids, vectors, count, lengths_ok = cursor.execute(
            "SELECT string_agg(int8send(id), ''::bytea), string_agg(vector, ''::bytea), "
            'COUNT(*), bool_and(length(vector) = %s) FROM tasks WHERE group_id = %s AND '
            'id > %s AND id <= %s', (width, group_id, first, last)).fetchone()
        if not count:
            return key, np.zeros(0, np.int64), np.zeros((0, width // 8))
        if not lengths_ok:
            bad, = raw.execute('SELECT MIN(id) FROM tasks WHERE group_id = %s AND id > %s '
                               'AND id <= %s AND length(vector) != %s',
                               (group_id, first, last, width)).fetchone()
            raise KnowledgeError(f'stored task {bad} has a malformed vector')
        ids = np.frombuffer(ids, dtype='>i8').astype(np.int64)
        values = np.frombuffer(vectors, dtype='<f8').reshape(count, width // 8)
        if not (ids[1:] > ids[:-1]).all():
            order = np.argsort(ids, kind='stable')
            ids, values = ids[order], values[order]
        if not np.isfinite(values).all():
            bad = ids[int(np.argmin(np.isfinite(values).all(axis=1)))]
            raise KnowledgeError(f'stored task {bad} is not finite')
        return key, ids, values

    def _sync(self):
        """Catch up with the others' writes when a revision the index lacks was notified,
        or the listening connection is new (the counter read once) or missing (the counter
        read at every query); an unreachable server leaves the index as it is
        (``reachable`` False, tried again after RETRY_S)."""
        listener = self._listener
        listening, notified, epoch = listener.check() if listener else (False, 0, 0)
        if listening and epoch == self._epoch and notified <= self._revision:
            return  # nothing written by others since the index's revision
        if self._away_since is not None and time.monotonic() - self._away_since < RETRY_S:
            return
        try:
            with self._session(SYNC_TIMEOUT_S):
                if listening and epoch == self._epoch:  # it and every revision before it
                    self._catch_up_to(notified)        # are committed: one round trip
                else:
                    self._catch_up()
            self.reachable, self._away_since = True, None
            if listening:
                self._epoch = epoch
        except KnowledgeError:
            self.reachable, self._away_since = False, time.monotonic()

    def _catch_up(self):
        with self._session():
            super()._catch_up()

    # ------------------------------------------------------------- writes
    def add(self, task):
        with self._session():
            return super().add(task)

    def add_many(self, tasks):
        with self._session():
            self._index(self._insert(tasks, bulk=True))
            self._vacuum()

    def _vacuum(self):
        """VACUUM (ANALYZE) the tasks after a bulk write (committed): its pages marked
        all-visible, so the next index load is an index-only scan of tasks_group (1M tasks
        written in one transaction are otherwise read from the heap until autovacuum comes
        by), and the planner's statistics fresh. A failure changes nothing written (the
        server's autovacuum does it later)."""
        try:
            self._connection.raw.execute('VACUUM (ANALYZE) tasks')
        except psycopg.Error:
            pass

    def _insert(self, tasks, replace=False, bulk=False):
        """Write ``tasks`` in one transaction: each an upsert on (group, goal_key) that
        replaces the stored task unless that is newer; returns the rows written per group
        key (all as replacements: ids the index lacks are appended). ``bulk`` (and
        ``replace``): the groups' totals recounted once at the end."""
        written, bulk = {}, bulk or replace
        with self._session() as connection:
            raw = connection.raw
            with raw.transaction():
                revision, = connection.execute(_NEXT_REVISION).fetchone()  # the write lock
                self._catch_up_to(revision - 1)
                if bulk:
                    raw.execute("SET LOCAL paramlearn.bulk_write = 'on'")
                if replace:
                    raw.execute('DELETE FROM tasks')
                groups, batch = {}, []
                for task in tasks:
                    class_key = task.class_key
                    group_id = self._pg_group_id(raw, task, class_key, groups)
                    record, vector = self._record(task), self._vector(task)
                    batch.append((task, vector, (class_key, group_id, *record, vector,
                                                 self._checksum(record, vector), revision,
                                                 goal_key(task.goal))))
                    if len(batch) == UPSERT_BATCH:
                        self._upsert(raw, batch, written)
                        batch = []
                self._upsert(raw, batch, written)
                if bulk:
                    raw.execute(
                        'UPDATE task_groups g SET (tasks, cost_sum, trials_sum) = (SELECT '
                        'COUNT(*), COALESCE(SUM(cost), 0), COALESCE(SUM(trials), 0) FROM tasks '
                        'WHERE group_id = g.id) WHERE %s OR g.id = ANY(%s)',
                        (replace, list(groups.values())))
                if replace:
                    removed = [r[0] for r in connection.execute(
                        _REMOVED, (revision - 1, revision))]
                    for group_key_ in self._groups:
                        written.setdefault(group_key_, ({}, {}, set()))[2].update(removed)
        self._revision = revision
        return written

    @staticmethod
    def _upsert(raw, batch, written):
        """Upsert the (task, vector, values) of ``batch`` in one pipeline (executemany),
        setting the tasks' ids and noting the rows written in ``written``."""
        if not batch:
            return
        cursor = raw.cursor()
        cursor.executemany(_UPSERT, [values for _, _, values in batch], returning=True)
        kept = []
        for task, vector, values in batch:
            row = cursor.fetchone()
            cursor.nextset()
            if row is None:  # a newer task of the goal is stored: it stays
                kept.append((task, values))
                continue
            task.task_id, task.newer_stored = row[0], None
            written.setdefault((task.class_key, task.structure, len(task.goal)),
                               ({}, {}, set()))[1][task.task_id] = vector
        for task, values in kept:
            task.task_id, task.newer_stored = raw.execute(
                'SELECT id, created FROM tasks WHERE group_id = %s AND goal_key = %s',
                (values[1], values[-1])).fetchone()

    def _catch_up_to(self, revision):
        """Catch up to ``revision``, committed with every revision before it (in a write
        transaction holding the counter's lock: the one before ours; or one notified):
        the tasks removed and written after the index's revision, read in one statement
        (one round trip)."""
        if revision <= self._revision:
            return
        removed, changed = [], []
        for task_id, group_id, vector in self._connection.raw.execute(
                _CHANGES, (self._revision, revision) * 2):
            if group_id is None:
                removed.append(task_id)
            else:
                changed.append((task_id, group_id, bytes(vector)))
        self._apply_changes(removed, changed)
        self._revision = revision

    @staticmethod
    def _pg_group_id(raw, task, class_key, known):
        """The task_groups id of ``task``'s group, created when new (``known`` caches)."""
        key = (class_key, json.dumps(task.structure.as_dict()), len(task.goal))
        if key not in known:
            raw.execute('INSERT INTO task_groups (class_key, structure, goal_dim) VALUES '
                        '(%s, %s, %s) ON CONFLICT DO NOTHING', key)
            known[key] = raw.execute('SELECT id FROM task_groups WHERE class_key = %s AND '
                                     'structure = %s AND goal_dim = %s', key).fetchone()[0]
        return known[key]

    # ------------------------------------------------------------- reads
    def tasks(self, robot=None, limit=None):
        with self._session() as connection:
            rows = connection.raw.execute(
                'SELECT id, robot, structure, q0, qd0, goal, theta, cost, trials, compute_s, '
                'created, vector, checksum FROM tasks WHERE %s::text IS NULL OR robot = %s '
                'ORDER BY id LIMIT %s', (robot, robot, limit)).fetchall()
        return [self._row_to_task((r[0], *r[1:11], bytes(r[11]), r[12])) for r in rows]

    def summary(self, robot=None):
        with self._session():
            return super().summary(robot)

    # ------------------------------------------------------------- snapshots
    @storage_errors
    def save(self, path):
        """Write every task to the SQLite file ``path`` (atomically); the database itself
        (``path`` our URL) is durable as it is: nothing to do."""
        if str(path) == self.path:
            return self.count()
        tasks = self.tasks()
        if _exists(path):
            _Database._open(str(path)).close()  # refuse to replace a foreign file

        def write(temporary):
            snapshot = KnowledgeStore(temporary)
            snapshot.add_many(tasks)
            snapshot.close()
        replace_atomically(path, write)
        return len(tasks)

    @storage_errors
    def load(self, path):
        """Replace the contents with the tasks of the SQLite file ``path`` (all validated
        first); our own URL: the index read anew."""
        if str(path) == self.path:
            with self._session():
                self._reload_index()
            return self.count()
        if not _exists(path):
            raise KnowledgeError(f'no knowledge database at {path}')
        source = KnowledgeStore._open(str(path))
        try:
            if source.execute('PRAGMA user_version').fetchone()[0] >= 2:
                KnowledgeStore._read_index(source)
            tasks = KnowledgeStore._read_tasks(source)
        finally:
            source.close()
        with self._session():
            self._insert(tasks, replace=True)
            self._vacuum()
            self._reload_index()
        return self.count()


def _exists(path):
    return Path(path).is_file()


def open_store(database, max_structure_size=None):
    """The knowledge store of ``database``: a PostgreSQL URL (postgresql://...) or an SQLite
    file (``':memory:'`` keeps nothing)."""
    if is_postgres_url(database):
        return PostgresKnowledgeStore(database, max_structure_size=max_structure_size)
    return KnowledgeStore(database, max_structure_size=max_structure_size)
