"""Storage faults of the store: a full database and a read-only one refuse the write with a
StorageError (nothing written, the index as it was, queries answered) and the next write
succeeds once the fault is gone. SQLite's ``max_page_count`` makes the file "full" (what a
full disk does: SQLITE_FULL), ``query_only`` makes it read-only (SQLITE_READONLY), ``chattr
+i`` an immutable file (root only); PostgreSQL's ``default_transaction_read_only`` a
database that refuses writes."""

import sqlite3
import subprocess

import numpy as np
import psycopg
import pytest

import knowledge_fixtures
from paramlearn_ros.core.knowledge.persistence import StorageError
from paramlearn_ros.core.knowledge.postgres import PostgresKnowledgeStore
from paramlearn_ros.core.knowledge.store import KnowledgeStore
from paramlearn_ros.core.knowledge.tasks import KnowledgeError, LearnedTask
from paramlearn_ros.core.structure.basis import Structure

cluster = knowledge_fixtures.cluster  # a fixture: a throwaway PostgreSQL cluster
MONOMIAL3 = Structure('monomial', 3, 1.0, 4)
Q0 = np.array([0.45, -0.9, 0.9, -0.9]) * np.pi
QD0 = np.zeros(4)
RNG = np.random.default_rng(18)


def make_task(k):
    return LearnedTask('planar4', MONOMIAL3, Q0, QD0, [1.0 + 1e-3 * k, 1.0],
                       RNG.normal(size=MONOMIAL3.dim), 1.0, trials=1, compute_s=0.01)


def rows(path):
    with sqlite3.connect(f'file:{path}?mode=ro', uri=True) as connection:
        return connection.execute('SELECT COUNT(*) FROM tasks').fetchone()[0]


@pytest.fixture
def store(tmp_path):
    store = KnowledgeStore(tmp_path / 'knowledge.db')
    for k in range(3):
        store.add(make_task(k))
    yield store
    store.close()


def _fill(store, first=100, most=10_000):
    """Add tasks until the store refuses one; (tasks added, the error)."""
    for k in range(first, first + most):
        try:
            store.add(make_task(k))
        except StorageError as error:
            return k - first, error
    raise AssertionError(f'{most} tasks stored in a full database')


def test_a_full_database_refuses_the_write_and_takes_the_next_once_space_is_freed(store):
    pages, = store._connection.execute('PRAGMA page_count').fetchone()
    store._connection.execute(f'PRAGMA max_page_count = {pages}')
    _, error = _fill(store)
    assert isinstance(error, KnowledgeError) and 'full' in str(error)
    assert str(store.path) in str(error)
    count = store.count()
    assert rows(store.path) == count  # the refused task left nothing, the index agrees
    assert store.query('planar4', MONOMIAL3, Q0, QD0, [1.0, 1.0]) is not None
    assert store.summary()[0]['tasks'] == count
    store._connection.execute('PRAGMA max_page_count = 1073741823')  # space freed
    task = make_task(50_000)
    assert store.add(task) == task.task_id
    assert store.count() == rows(store.path) == count + 1


def test_a_read_only_database_refuses_the_write_and_takes_the_next_once_writable(store):
    store._connection.execute('PRAGMA query_only = 1')
    with pytest.raises(StorageError, match='readonly'):
        store.add(make_task(10))
    with pytest.raises(StorageError, match='readonly'):
        store.add_many([make_task(11), make_task(12)])
    assert store.count() == rows(store.path) == 3
    store._connection.execute('PRAGMA query_only = 0')
    store.add(make_task(13))
    assert store.count() == rows(store.path) == 4


def test_save_and_load_on_a_failing_database_raise_a_storage_error(store, tmp_path):
    snapshot = tmp_path / 'snapshot.db'
    store.save(snapshot)
    store._connection.execute('PRAGMA query_only = 1')
    with pytest.raises(StorageError, match='readonly'):
        store.load(snapshot)  # replaces the contents: a write
    assert store.count() == 3
    store._connection.execute('PRAGMA query_only = 0')
    assert store.load(snapshot) == 3


def test_a_wrong_path_or_a_foreign_file_is_no_storage_error(tmp_path):
    """What restarting the store cannot cure (the configuration's fault) is a KnowledgeError
    that is not a StorageError."""
    with pytest.raises(KnowledgeError, match='no directory') as raised:
        KnowledgeStore(tmp_path / 'missing' / 'knowledge.db')
    assert not isinstance(raised.value, StorageError)
    garbage = tmp_path / 'garbage.db'
    garbage.write_bytes(b'not a database\n' * 64)
    with pytest.raises(KnowledgeError, match='not a usable SQLite database') as raised:
        KnowledgeStore(garbage)
    assert not isinstance(raised.value, StorageError)


def _chattr(flag, *paths):
    subprocess.run(['chattr', flag, *map(str, paths)], check=True, capture_output=True)


@pytest.fixture
def immutable(store):
    """``chattr +i`` of the store's closed database (root only: it binds root too)."""
    store.close()
    path = store.path
    try:
        _chattr('+i', path)
    except (OSError, subprocess.CalledProcessError) as error:
        pytest.skip(f'chattr +i: {error}')
    try:
        yield path
    finally:
        _chattr('-i', path)


def test_a_read_only_database_file_opens_read_only_and_becomes_writable_again(immutable):
    """Opened while it cannot be written: queries answered, writes refused (the store is
    never a crash loop); once writable, the next write reopens it read-write."""
    store = KnowledgeStore(immutable)
    assert 'cannot be opened' in store.read_only or 'readonly' in store.read_only
    assert store.count() == 3
    assert store.query('planar4', MONOMIAL3, Q0, QD0, [1.0, 1.0]) is not None
    with pytest.raises(StorageError, match='read only'):
        store.add(make_task(20))
    _chattr('-i', immutable)
    store.add(make_task(21))
    assert store.read_only == '' and store.count() == rows(immutable) == 4
    store.close()


@pytest.mark.slow  # initdb and a server start: about 3 s
def test_a_read_only_postgresql_database_is_served_and_refuses_writes(cluster):
    """PostgreSQL refusing writes (default_transaction_read_only, as a standby does): the
    store opens on it (nothing is written when its schema is up to date), answers queries,
    and refuses a write with a StorageError; a store on it once writable stores again (the
    setting applies to new sessions)."""
    url = knowledge_fixtures.new_database(cluster, 'read_only')
    name = url.rpartition('/')[2]
    store = PostgresKnowledgeStore(url)
    store.add(make_task(0))
    store.close()
    with psycopg.connect(cluster.url, autocommit=True) as connection:
        connection.execute(f'ALTER DATABASE {name} SET default_transaction_read_only = on')
    store = PostgresKnowledgeStore(url)
    try:
        assert store.count() == 1
        assert store.query('planar4', MONOMIAL3, Q0, QD0, [1.0, 1.0]) is not None
        with pytest.raises(StorageError, match='read-only transaction'):
            store.add(make_task(1))
        assert store.count() == 1
    finally:
        store.close()
    with psycopg.connect(cluster.url, autocommit=True) as connection:
        connection.execute(f'ALTER DATABASE {name} RESET default_transaction_read_only')
    store = PostgresKnowledgeStore(url)
    try:
        store.add(make_task(2))
        assert store.count() == 2
    finally:
        store.close()
