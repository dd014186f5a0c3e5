"""The learner's durable outbox: entries kept across reopening, backoff, and the sender
that retries until the store acknowledges (against a scripted store)."""

import threading
import time

import pytest

from paramlearn_ros.core.knowledge.outbox import (ACKNOWLEDGED, REFUSED, UNANSWERED, Outbox,
                                                  OutboxSender, backoff)

WAIT_S = 10.0  # [s] the sender's thread is given this long for what it must do


def wait_for(predicate, timeout=WAIT_S):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def test_backoff_doubles_up_to_its_cap():
    assert [backoff(n, 0.5, 4.0) for n in range(1, 7)] == [0.5, 1.0, 2.0, 4.0, 4.0, 4.0]
    assert backoff(10_000, 0.5, 30.0) == 30.0
    with pytest.raises(ValueError):
        backoff(0)


def test_entries_survive_reopening_in_order_and_wait_their_backoff(tmp_path):
    path = tmp_path / 'outbox.db'
    box = Outbox(path, first=2.0, cap=8.0)
    ids = [box.put({'goal': [k, 0.5]}, now=100.0) for k in range(3)]
    later = box.put({'goal': [9, 9]}, delay=5.0, now=100.0)
    assert [e['goal'] for _, e, _ in box.due(now=100.0)] == [[0, 0.5], [1, 0.5], [2, 0.5]]
    assert box.failed(ids[0], 'away', now=100.0) == 2.0
    assert box.failed(ids[0], 'away', now=102.0) == 4.0
    box.done(ids[1])
    box.close()
    reopened = Outbox(path, first=2.0, cap=8.0)  # a learner restarted
    assert reopened.pending() == 3
    assert [i for i, _, _ in reopened.due(now=105.0)] == [ids[2], later]
    due = [(i, n) for i, _, n in reopened.due(now=106.0)]
    assert due == [(ids[0], 2), (ids[2], 0), (later, 0)]
    assert reopened.next_due() == 100.0
    assert reopened.failed(12345) is None  # gone already
    reopened.close()


def test_a_file_that_is_not_an_outbox_is_refused(tmp_path):
    path = tmp_path / 'notes.db'
    path.write_bytes(b'not a database at all\n' * 100)
    with pytest.raises(ValueError, match='not a usable outbox'):
        Outbox(path)


class ScriptedStore:
    """Answers each send with the next outcome of its script (then acknowledges), keeping
    what it acknowledged."""

    def __init__(self, script):
        self.script, self.stored, self.calls = list(script), [], 0
        self.lock = threading.Lock()

    def send(self, entry):
        with self.lock:
            self.calls += 1
            outcome = self.script.pop(0) if self.script else ACKNOWLEDGED
        if outcome == 'raise':
            raise ConnectionError('no route')
        if outcome == ACKNOWLEDGED:
            self.stored.append(entry['goal'])
        return outcome, 'detail'


def test_the_sender_retries_until_acknowledged_and_drops_refusals(tmp_path):
    box = Outbox(tmp_path / 'outbox.db', first=0.05, cap=0.2)
    store = ScriptedStore([UNANSWERED, 'raise', UNANSWERED, ACKNOWLEDGED, REFUSED])
    done = []
    for k in range(4):
        box.put({'goal': k})
    sender = OutboxSender(box, store.send, lambda e, o, d: done.append((e['goal'], o)),
                          idle=0.05).start()
    try:
        assert wait_for(lambda: box.pending() == 0)
    finally:
        sender.stop()
    assert done == [(0, ACKNOWLEDGED), (1, REFUSED), (2, ACKNOWLEDGED), (3, ACKNOWLEDGED)]
    assert store.stored == [0, 2, 3]  # each once, in order
    assert store.calls == 7
    assert isinstance(sender.errors[0], ConnectionError)
    box.close()


def test_an_unanswered_attempt_pauses_the_sender_for_its_backoff(tmp_path):
    box = Outbox(tmp_path / 'outbox.db', first=0.6, cap=0.6)
    for k in range(5):
        box.put({'goal': k})
    store = ScriptedStore([UNANSWERED])
    sender = OutboxSender(box, store.send, idle=0.02)
    assert sender.flush_once() == 0  # the first is unanswered: nothing else is tried
    assert store.calls == 1 and box.pending() == 5
    sender.start()
    try:
        time.sleep(0.3)
        assert store.calls == 1  # paused
        assert wait_for(lambda: box.pending() == 0)
    finally:
        sender.stop()
    assert store.stored == [0, 1, 2, 3, 4]  # oldest first once the pause is over
    box.close()


def test_a_crash_between_queueing_and_sending_leaves_the_entry_to_the_sender(tmp_path):
    path = tmp_path / 'outbox.db'
    box = Outbox(path)
    box.put({'goal': 7}, delay=0.2)  # the first attempt was to be the caller's
    box.close()  # ... which crashed before it
    reopened = Outbox(path)
    store = ScriptedStore([])
    sender = OutboxSender(reopened, store.send, idle=0.05).start()
    try:
        assert wait_for(lambda: reopened.pending() == 0)
    finally:
        sender.stop()
    assert store.stored == [7]
    reopened.close()
