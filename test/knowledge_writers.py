"""The writer processes of test_knowledge_shared, in a module of their own: a spawned writer
imports only this, numpy and the store (0.7 s of imports), not the test modules and their
fixtures (1.9 s), three writers at a time."""

from paramlearn_ros.core.knowledge.postgres import open_store


def write(name, database, tasks, query, ready, go, errors, timeout):
    """A worker process: open the store (all at once: ``ready``, then ``go``, each waited
    ``timeout`` [s]), then add ``tasks`` ten at a time, one by one and in batches by turns,
    with a query ``(robot, structure, q0, qd0)`` at the first goal of every ten in between;
    any error is put on ``errors`` after ``name``."""
    try:
        ready.wait(timeout)
        go.wait(timeout)
        store = open_store(database)
        for start in range(0, len(tasks), 10):
            chunk = tasks[start:start + 10]
            if start % 20:
                store.add_many(chunk)
            else:
                for task in chunk:
                    store.add(task)
            store.query(*query, chunk[0].goal)
        store.close()
    except BaseException as error:  # reported to the test, which fails
        errors.put(f'{name}: {type(error).__name__}: {error}')
