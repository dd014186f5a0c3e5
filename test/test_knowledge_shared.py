"""Several knowledge stores on one database: they see each other's writes, start at once
safely, and concurrent writers of one goal leave one task, the newest."""

import multiprocessing
import sqlite3
import time

import numpy as np
import pytest

from test_knowledge import MONOMIAL3, Q0, QD0, make_task, naive_summary, version1_file
from paramlearn_ros.core.knowledge.store import KnowledgeStore

GOAL_POOL = np.random.default_rng(21).uniform(0.5, 2.0, size=(24, 2))  # goals writers share
WRITERS = 3
TASKS_PER_WRITER = 80
START_TIMEOUT = 60.0  # [s] a worker process waits this long for the others to be ready
JOIN_TIMEOUT = 120.0  # [s] for every worker to finish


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


def _write(database, seed, ready, go, errors):
    """A worker process: open the store (all at once), then add its tasks one by one and
    in batches, querying in between."""
    try:
        ready.wait(START_TIMEOUT)
        go.wait(START_TIMEOUT)
        store = KnowledgeStore(database)
        tasks = writer_tasks(seed)
        for start in range(0, len(tasks), 10):
            chunk = tasks[start:start + 10]
            if start % 20:
                store.add_many(chunk)
            else:
                for task in chunk:
                    store.add(task)
            store.query('planar4', MONOMIAL3, Q0, QD0, chunk[0].goal)
        store.close()
    except BaseException as error:  # reported to the test, which fails
        errors.put(f'writer {seed}: {type(error).__name__}: {error}')


def run_writers(database, count=WRITERS, delay=0.0):
    """Run ``count`` writer processes that open ``database`` at the same moment; returns
    their error messages (empty when all succeeded)."""
    context = multiprocessing.get_context('spawn')
    ready, go, errors = context.Barrier(count + 1), context.Event(), context.Queue()
    workers = [context.Process(target=_write, args=(database, seed, ready, go, errors))
               for seed in range(count)]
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


def assert_summary_is_the_scan(store, path):
    expected, summary = naive_summary(path), store.summary()
    assert [(e['robot'], e['tasks']) for e in summary] == \
        [(e['robot'], e['tasks']) for e in expected]
    for entry, scanned in zip(summary, expected):
        assert entry['mean_cost'] == pytest.approx(scanned['mean_cost'], rel=1e-12)
        assert entry['mean_trials'] == pytest.approx(scanned['mean_trials'], rel=1e-12)


# ---------------------------------------------------------------- two stores, one file
def test_two_stores_on_one_file_see_each_others_writes(tmp_path):
    path = tmp_path / 'shared.db'
    first, second = KnowledgeStore(path), KnowledgeStore(path)
    a = make_task(GOAL_POOL[0], np.full(12, 1.0))
    first.add(a)
    assert second.count() == 1
    np.testing.assert_array_equal(
        second.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, a.theta)
    newer = make_task(GOAL_POOL[0].copy(), np.full(12, 2.0))  # created later: replaces a
    assert second.add(newer) == a.task_id
    np.testing.assert_array_equal(
        first.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, newer.theta)
    older = make_task(GOAL_POOL[0].copy(), np.full(12, 3.0))
    older.created = a.created - 10  # an older task of the goal leaves the newer stored
    assert first.add(older) == a.task_id
    for store in (first, second):
        np.testing.assert_array_equal(
            store.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, newer.theta)
    for k in range(1, 6):  # interleaved writes of new goals, both stores answer all
        (first if k % 2 else second).add(make_task(GOAL_POOL[k], np.full(12, 10.0 + k)))
    for store in (first, second):
        assert store.count() == 6
        answer = store.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[3], weighting='nearest')
        np.testing.assert_array_equal(answer.theta, np.full(12, 13.0))
    second.load(path)  # its own file: reloaded, the same
    assert second.count() == 6
    snapshot = tmp_path / 'snapshot.db'
    KnowledgeStore(snapshot).add(make_task(GOAL_POOL[9], np.full(12, 9.0)))
    first.load(snapshot)  # replaces everything: the other store follows
    assert second.count() == 1 and [t.theta[0] for t in second.tasks()] == [9.0]
    np.testing.assert_array_equal(
        second.query('planar4', MONOMIAL3, Q0, QD0, GOAL_POOL[0]).theta, np.full(12, 9.0))
    assert_summary_is_the_scan(second, path)
    first.close()
    second.close()


@pytest.mark.slow
def test_concurrent_writers_leave_the_newest_task_of_each_goal(tmp_path):
    path = tmp_path / 'concurrent.db'
    watcher = KnowledgeStore(path)  # opened before: follows the writers
    assert run_writers(str(path)) == []
    newest = newest_per_goal([t for seed in range(WRITERS) for t in writer_tasks(seed)])
    for store in (watcher, KnowledgeStore(path)):
        assert_holds_the_newest(store, newest)
        assert_summary_is_the_scan(store, path)
        store.close()
    connection = sqlite3.connect(path)
    assert connection.execute('SELECT COUNT(*), COUNT(DISTINCT goal) FROM tasks').fetchone() \
        == (len(newest), len(newest))
    connection.close()


@pytest.mark.slow
def test_stores_opening_a_new_or_older_file_at_once_create_or_migrate_it_once(tmp_path):
    new = tmp_path / 'new.db'
    assert run_writers(str(new)) == []  # all open the missing file at the same moment
    older, first = tmp_path / 'v1.db', [make_task(g, np.full(12, -1.0)) for g in GOAL_POOL]
    version1_file(older, first)
    assert run_writers(str(older)) == []
    every = [t for seed in range(WRITERS) for t in writer_tasks(seed)]
    for path, tasks in ((new, every), (older, first + every)):
        store = KnowledgeStore(path)
        assert_holds_the_newest(store, newest_per_goal(tasks))
        assert_summary_is_the_scan(store, path)
        store.close()
