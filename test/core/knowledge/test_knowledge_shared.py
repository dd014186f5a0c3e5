"""The knowledge store's suite shared by both backends (SQLite file, PostgreSQL): the same
semantics (queries as the estimate, one task per goal, the newest, the summary's totals),
several stores on one database that see each other's writes (SQLite's at once, PostgreSQL's
once the server's notification arrived: within VISIBLE_WITHIN_S) and start at once safely,
and concurrent writers of one goal that leave one task, the newest.

PostgreSQL runs in a throwaway cluster (initdb into a temporary directory, a unix socket
only) that this module starts and stops; without the server binaries these tests fail,
they never skip."""

import json
import multiprocessing
import sqlite3
import time

import numpy as np
import psycopg
import pytest

import knowledge_fixtures  # first: it puts test_knowledge on the path
import knowledge_writers
from test_knowledge import (GOALS, MONOMIAL3, NEW_GOAL, Q0, QD0, THETAS, NaiveStore,
                            assert_like_the_reference, make_task, naive_idw, random_class,
                            version1_file)
from paramlearn_ros.bench.pgcluster import ThrowawayCluster
from paramlearn_ros.core.knowledge import postgres
from paramlearn_ros.core.knowledge import store as store_module
from paramlearn_ros.core.knowledge.postgres import PostgresKnowledgeStore, open_store
from paramlearn_ros.core.knowledge.store import KnowledgeStore
from paramlearn_ros.core.knowledge.tasks import KnowledgeError
from paramlearn_ros.core.structure.basis import Structure, transform

cluster, database = knowledge_fixtures.cluster, knowledge_fixtures.database  # fixtures

GOAL_POOL = np.random.default_rng(21).uniform(0.5, 2.0, size=(24, 2))  # goals writers share
WRITERS = 3
TASKS_PER_WRITER = 80
START_TIMEOUT = 60.0  # [s] a worker process waits this long for the others to be ready
JOIN_TIMEOUT = 120.0  # [s] for every worker to finish
VISIBLE_WITHIN_S = 2.0  # [s] a store answers another's write within this (PostgreSQL: its
# notification's lag, about a millisecond measured; the margin for a loaded machine)
MISSING_DATABASE_TIMEOUT_S = 1.0  # [s] the store's connect timeout where the server, up,
# refuses a database that does not exist (any wait fails the same way)


def eventually(check, *arguments):
    """``check(*arguments)`` until it passes (no AssertionError), for VISIBLE_WITHIN_S."""
    deadline = time.monotonic() + VISIBLE_WITHIN_S
    while True:
        try:
            return check(*arguments)
        except AssertionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.002)


def counts(store, expected):
    assert store.count() == expected


def writer_tasks(seed):
    """The tasks writer ``seed`` stores: goals from the shared pool (so writers collide),
    distinct random ``created`` stamps (the newest of a goal must win whoever writes last)."""
    rng = np.random.default_rng(1000 + seed)
    tasks = []
    for _ in range(TASKS_PER_WRITER):
        task = make_task(GOAL_POOL[rng.integers(len(GOAL_POOL))].copy(), rng.normal(size=12),
                         cost=float(rng.uniform(0, 5)))
        task.trials = int(rng.integers(1, 30))
        task.created = 1.8e9 + float(rng.uniform(0, 1000))
        tasks.append(task)
    return tasks


def newest_per_goal(tasks):
    newest = {}
    for task in tasks:
        key = tuple(task.goal)
        if key not in newest or task.created >= newest[key].created:
            newest[key] = task
    return newest


def goal_rows(database):
    """(rows, distinct goals) of the tasks table, read directly."""
    if postgres.is_postgres_url(database):
        with psycopg.connect(database) as connection:
            return connection.execute('SELECT COUNT(*), COUNT(DISTINCT (group_id, goal_key)) '
                                      'FROM tasks').fetchone()
    connection = sqlite3.connect(database)
    try:
        return connection.execute('SELECT COUNT(*), COUNT(DISTINCT (group_id || goal)) '
                                  'FROM tasks').fetchone()
    finally:
        connection.close()


def run_writers(database, count=WRITERS, delay=0.0):
    """Run ``count`` writer processes that open ``database`` at the same moment; returns
    their error messages (empty when all succeeded). Each adds its ``writer_tasks``
    (knowledge_writers.write)."""
    context = multiprocessing.get_context('spawn')
    ready, go, errors = context.Barrier(count + 1), context.Event(), context.Queue()
    query = ('planar4', MONOMIAL3, Q0, QD0)
    workers = [context.Process(target=knowledge_writers.write, args=(
        f'writer {seed}', database, writer_tasks(seed), query, ready, go, errors,
        START_TIMEOUT)) for seed in range(count)]
    for worker in workers:
        worker.start()
    ready.wait(START_TIMEOUT)
    time.sleep(delay)
    go.set()
    deadline = time.monotonic() + JOIN_TIMEOUT
    for worker in workers:
        worker.join(max(0.0, deadline - time.monotonic()))
    alive = [w for w in workers if w.is_alive()]
    for worker in alive:
        worker.kill()
    found = []
    while not errors.empty():
        found.append(errors.get())
    assert not alive, f'{len(alive)} writers still running after {JOIN_TIMEOUT} s'
    assert all(w.exitcode == 0 for w in workers)
    return found


def assert_holds_the_newest(store, newest):
    """One task per goal, the newest written, in the store's records and its answers."""
    stored = store.tasks()
    assert len(stored) == len(newest) == store.count()
    by_goal = {tuple(t.goal): t for t in stored}
    assert len(by_goal) == len(stored)  # one task per goal
    for goal, task in newest.items():
        assert by_goal[goal].created == task.created
        np.testing.assert_array_equal(by_goal[goal].theta, task.theta)
        answer = store.query('planar4', MONOMIAL3, Q0, QD0, np.array(goal), weighting='nearest')
        assert answer.task_ids == [by_goal[goal].task_id]
        np.testing.assert_array_equal(answer.theta, task.theta)


def naive_summary(store):
    """The summary by a scan of every stored task's record."""
    groups = {}
    for task in store.tasks():
        groups.setdefault((task.robot, json.dumps(task.structure.as_dict())), []).append(task)
    return [{'robot': robot, 'family': json.loads(structure)['family'],
             'size': json.loads(structure)['size'], 'tasks': len(tasks),
             'mean_cost': float(np.mean([t.cost for t in tasks])),
             'mean_trials': float(np.mean([t.trials for t in tasks]))}
            for (robot, structure), tasks in sorted(groups.items())]


def assert_summary_is_the_scan(store):
    expected, summary = naive_summary(store), store.summary()
    assert [(e['robot'], e['family'], e['size'], e['tasks']) for e in summary] == \
        [(e['robot'], e['family'], e['size'], e['tasks']) for e in expected]
    for entry, scanned in zip(summary, expected):
        assert entry['mean_cost'] == pytest.approx(scanned['mean_cost'], rel=1e-12)
        assert entry['mean_trials'] == pytest.approx(scanned['mean_trials'], rel=1e-12)


# ---------------------------------------------------------------- one store's semantics
def test_queries_are_the_estimate_and_classes_stay_apart(database):
    store = open_store(database)
    for goal, theta in zip(GOALS, THETAS):
        store.add(make_task(goal, theta))
    store.add(make_task(NEW_GOAL, np.full(12, 100.0), robot='other'))
    store.add(make_task(NEW_GOAL, np.full(12, 200.0), q0=Q0 + 0.1))
    answer = store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, neighbours=0)
    np.testing.assert_allclose(answer.theta, naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-12)
    assert len(answer.task_ids) == 7 and answer.residual == 0.0
    target = Structure('legendre', 3, 1.0, 4)
    nested = store.query('planar4', target, Q0, QD0, NEW_GOAL, neighbours=0)
    np.testing.assert_allclose(nested.theta, transform(MONOMIAL3, target)[0]
                               @ naive_idw(NEW_GOAL, GOALS, THETAS), atol=1e-10)
    np.testing.assert_array_equal(store.query('other', MONOMIAL3, Q0, QD0, NEW_GOAL).theta,
                                  np.full(12, 100.0))
    assert store.query('nobody', MONOMIAL3, Q0, QD0, NEW_GOAL) is None
    assert store.count() == 9 and store.count('other') == 1
    assert_summary_is_the_scan(store)
    store.close()
    reopened = open_store(database)  # every add was committed
    assert reopened.count() == 9
    np.testing.assert_allclose(reopened.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL,
                                              neighbours=0).theta,
                               naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-12)
    reopened.close()


def test_revisits_keep_the_newest_task_of_each_goal_like_the_reference(database, monkeypatch):
    """Tasks in and outside the grids revisited one by one and in batches (a goal twice in
    a batch, -0.0 and 0.0), some older than the stored task: the newest of each goal under
    its first id, in records, answers and the summary, before and after reopening."""
    monkeypatch.setattr(store_module, 'RECENT_BOUND', 40)
    rng = np.random.default_rng(11)
    quadratic = Structure('monomial', 2, 1.0, 4)
    reference, store = NaiveStore(), open_store(database)
    first = random_class(rng, {MONOMIAL3: 120, quadratic: 40})
    first.append(make_task([0.0, 1.2], np.ones(12)))
    store.add_many(first)
    for task in first:
        reference.add(task)
    for round_ in range(2):
        for task in [first[i] for i in rng.choice(len(first), 20, replace=False)]:
            again = make_task(task.goal.copy(), rng.normal(size=task.structure.dim),
                              structure=task.structure, cost=float(rng.uniform(1, 5)))
            if round_:
                again.created = task.created - 1.0  # older than what is stored: it stays
            store.add(again)
            reference.add(again)
        batch = [make_task(first[i].goal.copy(), rng.normal(size=first[i].structure.dim),
                           structure=first[i].structure) for i in rng.choice(len(first), 25)]
        batch += random_class(rng, {MONOMIAL3: 15})
        batch.append(make_task([-0.0, 1.2], np.full(12, float(round_))))
        store.add_many(batch)
        for task in batch:
            reference.add(task)
        assert_like_the_reference(store, reference, rng)
        assert_summary_is_the_scan(store)
    store.close()
    reopened = open_store(database)
    assert_like_the_reference(reopened, reference, rng)
    reopened.close()
    assert goal_rows(database) == (len(reference.kept), len(reference.kept))


def test_an_older_task_arriving_after_a_newer_one_leaves_the_newer(database):
    """A task learned earlier but added later (an outbox's late retry) is given the stored
    newer task's id and ``newer_stored`` and changes nothing, alone or in a bulk write; one
    learned later still replaces, and a store opened afterwards holds the newest."""
    store = open_store(database)
    newer = make_task(GOAL_POOL[0].copy(), np.full(12, 2.0))
    newer.created, newer.trials = 1.9e9, 4
    store.add(newer)
    assert newer.newer_stored is None
    late = make_task(GOAL_POOL[0].copy(), np.full(12, 3.0))
    late.created = newer.created - 30.0  # learned 30 s before, sent after an outage
    assert store.add(late) == newer.task_id and late.newer_stored == newer.created
    bulk = make_task(GOAL_POOL[0].copy(), np.full(12, 4.0))
    bulk.created = newer.created - 1.0
    store.add_many([bulk, make_task(GOAL_POOL[1].copy(), np.full(12, 5.0))])
    assert bulk.task_id == newer.task_id and bulk.newer_stored == newer.created
    reopened = open_store(database)
    for each in (store, reopened):
        (kept,) = [t for t in each.tasks() if tuple(t.goal) == tuple(GOAL_POOL[0])]
        assert (kept.task_id, kept.created, kept.trials) == (newer.task_id, newer.created, 4)
        np.testing.assert_array_equal(kept.theta, newer.theta)
        np.testing.assert_array_equal(
            each.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0], weighting='nearest').theta,
            newer.theta)
    latest = make_task(GOAL_POOL[0].copy(), np.full(12, 6.0))
    latest.created = newer.created + 1.0
    assert reopened.add(latest) == newer.task_id and latest.newer_stored is None
    np.testing.assert_array_equal(
        store.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0], weighting='nearest').theta,
        latest.theta)
    assert goal_rows(database) == (2, 2)
    assert_summary_is_the_scan(store)
    store.close()
    reopened.close()


def execute(database, statement, arguments=()):
    """Run one statement on ``database`` directly (committed)."""
    if postgres.is_postgres_url(database):
        with psycopg.connect(database, autocommit=True) as connection:
            connection.execute(statement.replace('?', '%s'), arguments)
        return
    connection = sqlite3.connect(database)
    try:
        with connection:
            connection.execute(statement, arguments)
    finally:
        connection.close()


@pytest.mark.parametrize('damage', ['short', 'nan'])
def test_a_damaged_vector_is_refused_when_the_index_loads(database, monkeypatch, damage):
    """A stored vector of the wrong length or not finite, in the second of several load
    chunks, is named by its task id when a store opens."""
    monkeypatch.setattr(postgres, 'INDEX_CHUNK', 3)
    monkeypatch.setattr(store_module, 'LOAD_CHUNK', 3)
    store = open_store(database)
    tasks = [make_task(goal, np.full(12, float(k))) for k, goal in enumerate(GOAL_POOL[:8])]
    store.add_many(tasks)
    store.close()
    bad = tasks[4].task_id
    vector = np.full(14, np.nan).tobytes() if damage == 'nan' else b'\0' * 8
    execute(database, 'UPDATE tasks SET vector = ? WHERE id = ?', (vector, bad))
    with pytest.raises(KnowledgeError, match=f'stored task {bad} '):
        open_store(database)


def test_save_to_and_load_from_an_sqlite_snapshot(database, tmp_path):
    store = open_store(database)
    for goal, theta in zip(GOALS, THETAS):
        store.add(make_task(goal, theta))
    snapshot = tmp_path / 'snapshot.db'
    assert store.save(snapshot) == 7
    from_file = KnowledgeStore(snapshot)
    contents = sorted((tuple(t.goal), t.theta.tolist()) for t in from_file.tasks())
    assert contents == sorted((tuple(t.goal), t.theta.tolist()) for t in store.tasks())
    from_file.add(make_task(NEW_GOAL, np.full(12, 5.0)))
    from_file.close()
    other = open_store(database)
    assert store.load(snapshot) == 8
    eventually(counts, other, 8)  # the other store follows the replacement
    np.testing.assert_array_equal(
        other.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, weighting='nearest').theta,
        np.full(12, 5.0))
    assert_summary_is_the_scan(other)
    assert store.save(database) == 8 and store.load(database) == 8  # the database itself
    with pytest.raises(KnowledgeError):
        store.load(tmp_path / 'missing.db')
    store.close()
    other.close()


# ------------------------------------------------------------ two stores, one database
def test_two_stores_on_one_database_see_each_others_writes(database, tmp_path):
    first, second = open_store(database), open_store(database)
    a = make_task(GOAL_POOL[0], np.full(12, 1.0))
    first.add(a)
    eventually(counts, second, 1)
    np.testing.assert_array_equal(
        second.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, a.theta)
    newer = make_task(GOAL_POOL[0].copy(), np.full(12, 2.0))  # created later: replaces a
    assert second.add(newer) == a.task_id
    eventually(lambda: np.testing.assert_array_equal(
        first.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, newer.theta))
    older = make_task(GOAL_POOL[0].copy(), np.full(12, 3.0))
    older.created = a.created - 10  # an older task of the goal leaves the newer stored
    assert first.add(older) == a.task_id
    for store in (first, second):
        np.testing.assert_array_equal(
            store.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, newer.theta)
    for k in range(1, 6):  # interleaved writes of new goals, both stores answer all
        (first if k % 2 else second).add(make_task(GOAL_POOL[k], np.full(12, 10.0 + k)))
    for store in (first, second):
        eventually(counts, store, 6)
        answer = store.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[3], weighting='nearest')
        np.testing.assert_array_equal(answer.theta, np.full(12, 13.0))
    assert second.load(database) == 6  # its own database: the index read anew, the same
    snapshot = tmp_path / 'snapshot.db'
    KnowledgeStore(snapshot).add(make_task(GOAL_POOL[9], np.full(12, 9.0)))
    first.load(snapshot)  # replaces everything: the other store follows
    eventually(counts, second, 1)
    assert [t.theta[0] for t in second.tasks()] == [9.0]
    np.testing.assert_array_equal(
        second.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, np.full(12, 9.0))
    assert_summary_is_the_scan(second)
    first.close()
    second.close()


def test_another_stores_first_writes_after_the_load_grow_no_arrays(database, monkeypatch):
    """A loaded group has room for RECENT_BOUND more tasks: another store's writes up to that
    many are taken into the same arrays (no copy of the whole index at 1M tasks)."""
    monkeypatch.setattr(store_module, 'RECENT_BOUND', 30)
    rng = np.random.default_rng(5)
    writer = open_store(database)
    writer.add_many(random_class(rng, {MONOMIAL3: 200}))
    reader = open_store(database)
    group, = reader._groups.values()
    arrays = (group.goals, group.thetas, group.ids)
    writer.add_many(random_class(rng, {MONOMIAL3: 30}))
    eventually(counts, reader, 230)
    reader.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL)
    assert group.count == 230
    assert all(now is before for now, before in zip((group.goals, group.thetas, group.ids),
                                                    arrays))
    writer.add(make_task(NEW_GOAL, np.full(12, 4.0)))  # one more than the room: they grow
    eventually(counts, reader, 231)
    np.testing.assert_array_equal(
        reader.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, weighting='nearest').theta,
        np.full(12, 4.0))
    assert group.goals is not arrays[0]
    writer.close()
    reader.close()


@pytest.mark.slow
def test_concurrent_writers_leave_the_newest_task_of_each_goal(database):
    open_store(database).close()
    watcher = open_store(database)  # opened before: follows the writers
    assert run_writers(database) == []
    newest = newest_per_goal([t for seed in range(WRITERS) for t in writer_tasks(seed)])
    for store in (watcher, open_store(database)):
        eventually(assert_holds_the_newest, store, newest)
        assert_summary_is_the_scan(store)
        store.close()
    assert goal_rows(database) == (len(newest), len(newest))


@pytest.mark.slow
def test_stores_opening_a_new_database_at_once_create_it_once(database):
    assert run_writers(database) == []  # all open the new database at the same moment
    store = open_store(database)
    assert_holds_the_newest(store, newest_per_goal(
        [t for seed in range(WRITERS) for t in writer_tasks(seed)]))
    assert_summary_is_the_scan(store)
    store.close()


@pytest.mark.slow
def test_stores_opening_an_older_sqlite_file_at_once_migrate_it_once(tmp_path):
    older, first = tmp_path / 'v1.db', [make_task(g, np.full(12, -1.0)) for g in GOAL_POOL]
    version1_file(older, first)
    assert run_writers(str(older)) == []
    every = first + [t for seed in range(WRITERS) for t in writer_tasks(seed)]
    store = KnowledgeStore(older)
    assert_holds_the_newest(store, newest_per_goal(every))
    assert_summary_is_the_scan(store)
    store.close()


# ------------------------------------------------------------ PostgreSQL's own
def test_postgresql_index_loads_alike_on_every_pool_size(cluster, monkeypatch):
    """The index loaded by chunks over one connection (a pool of one) or two sharing one
    snapshot: the same ids in order and the same thetas, every group whole."""
    monkeypatch.setattr(postgres, 'INDEX_CHUNK', 7)
    url = knowledge_fixtures.new_database(cluster, 'pool')
    store = PostgresKnowledgeStore(url)
    rng = np.random.default_rng(5)
    store.add_many(random_class(rng, {MONOMIAL3: 60, Structure('monomial', 2, 1.0, 4): 25}))
    loaded = []
    for size in (1, 2, 4):
        opened = PostgresKnowledgeStore(url, pool_size=size)
        loaded.append({key: (g.ids[:g.count].tolist(), g.thetas[:g.count].copy())
                       for key, g in opened._groups.items()})
        opened.close()
    for key, group in store._groups.items():
        assert group.ids[:group.count].tolist() == sorted(group.ids[:group.count].tolist())
        for each in loaded:
            assert each[key][0] == group.ids[:group.count].tolist()
            np.testing.assert_array_equal(each[key][1], group.thetas[:group.count])
    assert sum(len(ids) for ids, _ in loaded[0].values()) == 85
    store.close()


def test_postgresql_migrations_are_versioned_and_a_foreign_database_is_refused(
        cluster, monkeypatch):
    url = cluster.url.rpartition('/')[0] + '/'
    with psycopg.connect(cluster.url, autocommit=True) as connection:
        for name in ('pg_versioned', 'pg_foreign', 'pg_newer'):
            connection.execute(f'CREATE DATABASE {name}')
    store = PostgresKnowledgeStore(url + 'pg_versioned')
    assert store.schema_version() == postgres.PG_SCHEMA_VERSION
    store.close()
    with psycopg.connect(url + 'pg_versioned') as connection:
        assert connection.execute('SELECT version FROM schema_migrations').fetchall() == \
            [(v,) for v, _ in postgres.MIGRATIONS]  # applied once, though opened twice below
        indexes = dict(connection.execute(
            "SELECT indexname, indexdef FROM pg_indexes WHERE tablename = 'tasks'").fetchall())
        # the upsert's arbiter and a goal's look-up: the unique index on (group, goal)
        assert 'UNIQUE INDEX tasks_goals ON public.tasks USING btree (group_id, goal_key)' in \
            indexes['tasks_goals']
    PostgresKnowledgeStore(url + 'pg_versioned').close()
    with psycopg.connect(url + 'pg_foreign', autocommit=True) as connection:
        connection.execute('CREATE TABLE accounts (name TEXT, balance REAL)')
    with pytest.raises(KnowledgeError, match='not a paramlearn knowledge store'):
        PostgresKnowledgeStore(url + 'pg_foreign')
    PostgresKnowledgeStore(url + 'pg_newer').close()
    with psycopg.connect(url + 'pg_newer', autocommit=True) as connection:
        connection.execute('INSERT INTO schema_migrations VALUES (99, 0, 4)')
    with pytest.raises(KnowledgeError, match='schema version 99'):
        PostgresKnowledgeStore(url + 'pg_newer')
    # the server refuses the connection at once; the pool tries again until
    # CONNECT_TIMEOUT_S (10 s), which a server that is up does not need
    monkeypatch.setattr(postgres, 'CONNECT_TIMEOUT_S', MISSING_DATABASE_TIMEOUT_S)
    with pytest.raises(KnowledgeError):
        PostgresKnowledgeStore(url + 'no_such_database')


def test_a_store_whose_server_stops_answers_from_its_index_and_refuses_writes(tmp_path):
    with ThrowawayCluster(durable=False) as cluster:
        store = PostgresKnowledgeStore(cluster.url)
        store.add(make_task(GOAL_POOL[0], np.full(12, 1.0)))
        cluster.stop(remove=False)
        answer = store.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[1])
        np.testing.assert_array_equal(answer.theta, np.full(12, 1.0))
        assert not store.reachable
        with pytest.raises(KnowledgeError):
            store.add(make_task(GOAL_POOL[1], np.full(12, 2.0)))
        cluster.start()
        deadline = time.monotonic() + 30.0
        while True:  # the pool replaces its broken connections
            try:
                store.add(make_task(GOAL_POOL[1], np.full(12, 2.0)))
                break
            except KnowledgeError:
                assert time.monotonic() < deadline
                time.sleep(0.2)
        assert store.count() == 2 and store.reachable
        store.close()
