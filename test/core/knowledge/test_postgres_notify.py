"""The PostgreSQL store follows other stores' writes through the server's notifications:
its queries make no round trip to the server while nothing was written, a write of another
store is in its answers within VISIBLE_WITHIN_S, and so it is after its listening connection
was dropped (pg_terminate_backend), whether a query came before it was back or not.

PostgreSQL runs in a throwaway cluster (knowledge_fixtures); without the server binaries
these tests fail, they never skip."""

import time

import numpy as np
import psycopg

import knowledge_fixtures  # first: it puts test_knowledge on the path
from test_knowledge import MONOMIAL3, Q0, QD0, make_task
from paramlearn_ros.core.knowledge.postgres import PostgresKnowledgeStore

cluster = knowledge_fixtures.cluster  # fixture

VISIBLE_WITHIN_S = 2.0  # [s] a write of another store is answered within this (measured:
# about a millisecond; the margin is for a loaded machine)
RELISTEN_WITHIN_S = 10.0  # [s] a dropped listening connection is back within this (its
# first attempt is at once, the next after 1 and 2 s)
QUERIES = 50  # queries that must make no round trip


def nearest(store, goal):
    return store.query('planar4', MONOMIAL3, Q0, QD0, goal, weighting='nearest')


def answer_ids(store, goal):
    """The ids of the answer at ``goal`` ([] when the store knows nothing)."""
    found = nearest(store, goal)
    return [] if found is None else found.task_ids


def requests(store):
    """Connections the store has taken from its pool so far (each round trip takes one)."""
    return store._pool.get_stats().get('requests_num', 0)


def answered_within(store, task, timeout=VISIBLE_WITHIN_S):
    """Seconds until ``store``'s queries answer ``task`` at its goal (AssertionError after
    ``timeout``)."""
    began = time.monotonic()
    while answer_ids(store, task.goal) != [task.task_id]:
        assert time.monotonic() - began < timeout, f'task {task.task_id} not answered'
        time.sleep(0.001)
    return time.monotonic() - began


def wait_until(condition, timeout, what):
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.01)


def drop_listener(cluster, store):
    """Terminate the server process of ``store``'s listening connection."""
    pid = store._listener.backend_pid
    with psycopg.connect(cluster.url, autocommit=True) as connection:
        assert connection.execute('SELECT pg_terminate_backend(%s)', (pid,)).fetchone()[0]


def test_queries_make_no_round_trip_and_answer_another_stores_write_once_notified(cluster):
    url = knowledge_fixtures.new_database(cluster, 'notify')
    reader, writer = PostgresKnowledgeStore(url), PostgresKnowledgeStore(url)
    try:
        first = make_task([1.0, 1.0], np.full(12, 1.0))
        writer.add(first)
        answered_within(reader, first)
        assert reader.listening and reader.listen_error == ''
        before = requests(reader)
        for k in range(QUERIES):
            assert nearest(reader, [1.0 + 0.01 * k, 1.0]).task_ids == [first.task_id]
        assert requests(reader) == before  # answered from the index alone
        lags = []
        for k in range(5):  # new goals and a newer task of the first goal
            task = make_task([1.5 + 0.1 * k, 0.5], np.full(12, 2.0 + k))
            writer.add(task)
            lags.append(answered_within(reader, task))
        newer = make_task([1.0, 1.0], np.full(12, 9.0))  # replaces the first, same id
        writer.add(newer)
        wait_until(lambda: (nearest(reader, [1.0, 1.0]).theta == newer.theta).all(),
                   VISIBLE_WITHIN_S, 'the newer task of a goal not answered')
        assert reader.count() == 6
        own = make_task([0.5, 1.5], np.full(12, 3.0))  # its own write: in its answers at once
        reader.add(own)
        assert nearest(reader, own.goal).task_ids == [own.task_id]
        print(f'answered after {1e3 * max(lags):.2f} ms at most')
    finally:
        reader.close()
        writer.close()


def test_no_write_is_missed_when_the_listening_connection_is_dropped(cluster):
    url = knowledge_fixtures.new_database(cluster, 'relisten')
    reader, writer = PostgresKnowledgeStore(url), PostgresKnowledgeStore(url)
    try:
        assert reader.listening
        epoch = reader._listener.epoch
        drop_listener(cluster, reader)
        while_dropped = make_task([1.0, 1.0], np.full(12, 1.0))
        writer.add(while_dropped)  # its notification may never reach the reader
        answered_within(reader, while_dropped)  # polled, or read with the new listener
        wait_until(lambda: reader._listener.epoch > epoch and reader.listening,
                   RELISTEN_WITHIN_S, 'the listening connection did not come back')
        after = make_task([1.5, 0.5], np.full(12, 2.0))
        writer.add(after)
        answered_within(reader, after)
        before = requests(reader)
        for _ in range(QUERIES):
            nearest(reader, [1.2, 0.8])
        assert requests(reader) == before  # listening again: no round trips
        # dropped and back before any query: the write in between read when the new
        # connection is first seen
        epoch = reader._listener.epoch
        drop_listener(cluster, reader)
        unseen = make_task([0.5, 1.5], np.full(12, 3.0))
        writer.add(unseen)
        wait_until(lambda: reader._listener.epoch > epoch and reader.listening,
                   RELISTEN_WITHIN_S, 'the listening connection did not come back')
        assert nearest(reader, unseen.goal).task_ids == [unseen.task_id]
        assert reader.count() == 3 and reader.reachable
    finally:
        reader.close()
        writer.close()
