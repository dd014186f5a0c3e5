"""The learner's durable outbox: learned tasks the knowledge store has not acknowledged yet.

:class:`Outbox` keeps each entry (any JSON-able dict: the store request and what the
learner reports once it is stored) in a local SQLite file, committed before the learner
reports ``stored: pending``; :class:`OutboxSender` sends what is due from a thread of its
own, retrying each entry with exponential backoff until the store acknowledges it, then
deletes it. An entry the store refuses for good (a malformed or implausible task) is
dropped. A store that committed but whose acknowledgement was lost gets the task again:
the store keeps one task per goal (the newer), so nothing is stored twice. Pure Python
and sqlite3: no ROS here."""

import json
import sqlite3
import threading
import time

BACKOFF_FIRST_S = 0.5  # [s] the first retry's delay; each next one doubles it
BACKOFF_MAX_S = 30.0  # [s] at most this between retries (a store back after an outage is
# found within this)
IDLE_S = 0.5  # [s] the sender looks for due entries at least this often
BUSY_TIMEOUT_S = 10.0  # [s] SQLite waits this long for another connection's write

# What a send attempt can tell.
ACKNOWLEDGED, REFUSED, UNANSWERED = 'acknowledged', 'refused', 'unanswered'
# A store's refusal that starts so is not the task's fault: the task is sent again.
STORAGE_UNAVAILABLE = 'storage unavailable: '
LATE = 'the request arrived after its deadline'

_SCHEMA = ('CREATE TABLE IF NOT EXISTS outbox (id INTEGER PRIMARY KEY AUTOINCREMENT, '
           'entry TEXT NOT NULL, queued REAL NOT NULL, attempts INTEGER NOT NULL DEFAULT 0, '
           'due REAL NOT NULL, last_error TEXT NOT NULL DEFAULT \'\')')


def backoff(attempts, first=BACKOFF_FIRST_S, cap=BACKOFF_MAX_S):
    """The delay [s] before the next attempt after ``attempts`` failed ones (>= 1):
    first * 2^(attempts - 1), at most ``cap``."""
    if attempts < 1:
        raise ValueError('backoff follows at least one failed attempt')
    return min(cap, first * 2.0 ** min(attempts - 1, 60))


class Outbox:
    """Entries not yet acknowledged, in the SQLite file ``path`` (one committed transaction
    per change, synchronous FULL: a queued entry survives a crash)."""

    def __init__(self, path, first=BACKOFF_FIRST_S, cap=BACKOFF_MAX_S):
        if not (0 < first <= cap):
            raise ValueError('backoff needs 0 < first <= cap')
        self.path, self.first, self.cap = str(path), first, cap
        self._lock = threading.Lock()
        try:
            self._connection = sqlite3.connect(self.path, isolation_level=None,
                                               check_same_thread=False,
                                               timeout=BUSY_TIMEOUT_S)
            self._connection.execute('PRAGMA journal_mode = WAL')
            self._connection.execute('PRAGMA synchronous = FULL')
            self._connection.execute(_SCHEMA)
            self._connection.execute('SELECT id, entry, queued, attempts, due, last_error '
                                     'FROM outbox LIMIT 1').fetchall()
        except sqlite3.DatabaseError as error:
            raise ValueError(f'{self.path} is not a usable outbox: {error}') from error

    def close(self):
        with self._lock:
            self._connection.close()

    def put(self, entry, delay=0.0, now=None):
        """Queue ``entry`` (a JSON-able dict), due after ``delay`` [s] (the time its first
        attempt, made by the caller, may take); returns its id (committed)."""
        text = json.dumps(entry)
        now = time.time() if now is None else now
        with self._lock:
            return self._connection.execute(
                'INSERT INTO outbox (entry, queued, due) VALUES (?, ?, ?)',
                (text, now, now + delay)).lastrowid

    def due(self, now=None, limit=100):
        """Entries due by ``now`` [s, time.time()], oldest first: [(id, entry, attempts)]."""
        now = time.time() if now is None else now
        with self._lock:
            rows = self._connection.execute(
                'SELECT id, entry, attempts FROM outbox WHERE due <= ? ORDER BY id LIMIT ?',
                (now, limit)).fetchall()
        return [(i, json.loads(text), attempts) for i, text, attempts in rows]

    def done(self, entry_id):
        """The entry was acknowledged (or refused for good): it goes."""
        with self._lock:
            self._connection.execute('DELETE FROM outbox WHERE id = ?', (entry_id,))

    def failed(self, entry_id, error='', now=None):
        """An attempt failed: the entry is due again after :func:`backoff` of its attempts;
        returns that delay [s]."""
        now = time.time() if now is None else now
        with self._lock:
            row = self._connection.execute('SELECT attempts FROM outbox WHERE id = ?',
                                           (entry_id,)).fetchone()
            if row is None:
                return None
            attempts = row[0] + 1
            delay = backoff(attempts, self.first, self.cap)
            self._connection.execute(
                'UPDATE outbox SET attempts = ?, due = ?, last_error = ? WHERE id = ?',
                (attempts, now + delay, str(error)[:500], entry_id))
            return delay

    def pending(self):
        """Entries not yet acknowledged."""
        with self._lock:
            return self._connection.execute('SELECT COUNT(*) FROM outbox').fetchone()[0]

    def next_due(self):
        """When the earliest entry is due [s, time.time()]; None when empty."""
        with self._lock:
            return self._connection.execute('SELECT MIN(due) FROM outbox').fetchone()[0]


class OutboxSender:
    """Sends the outbox's due entries from a thread of its own, oldest first.

    ``send(entry)`` -> (ACKNOWLEDGED | REFUSED | UNANSWERED, detail): acknowledged and
    refused entries go (``on_done(entry, outcome, detail)`` is told), unanswered ones are
    retried after their backoff. An exception in ``send`` counts as unanswered. An
    unanswered attempt pauses the sender for that entry's backoff (the store is away: the
    other entries would go unanswered too).
    """

    def __init__(self, outbox, send, on_done=None, idle=IDLE_S):
        self.outbox, self._send, self._on_done, self._idle = outbox, send, on_done, idle
        self._wake, self._stop = threading.Event(), threading.Event()
        self._thread = threading.Thread(target=self._run, name='outbox', daemon=True)
        self.errors = []  # the last few exceptions raised by send or on_done (for logs)
        self._resume = 0.0  # time.time() before which nothing is sent (after an unanswered)

    def start(self):
        self._thread.start()
        return self

    def wake(self):
        """Look for due entries now (a new one was queued)."""
        self._wake.set()

    def stop(self, timeout=5.0):
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive():
            self._thread.join(timeout)

    def flush_once(self, now=None):
        """Try every due entry once (stops at the first unanswered one); returns the
        number acknowledged or refused."""
        finished = 0
        for entry_id, entry, _ in self.outbox.due(now):
            if self._stop.is_set():
                break
            try:
                outcome, detail = self._send(entry)
            except Exception as error:  # a failing transport is an unanswered attempt
                self._remember(error)
                outcome, detail = UNANSWERED, f'{type(error).__name__}: {error}'
            if outcome == UNANSWERED:
                delay = self.outbox.failed(entry_id, detail)
                self._resume = time.time() + (delay or 0.0)
                break
            self.outbox.done(entry_id)
            finished += 1
            if self._on_done is not None:
                try:
                    self._on_done(entry, outcome, detail)
                except Exception as error:
                    self._remember(error)
        return finished

    def _run(self):
        while not self._stop.is_set():
            due = None
            try:
                if time.time() >= self._resume:
                    self.flush_once()
                due = max(self.outbox.next_due() or 0.0, self._resume) or None
            except (sqlite3.Error, ValueError) as error:
                self._remember(error)
            wait = self._idle if due is None else min(self._idle, max(0.0, due - time.time()))
            self._wake.wait(wait)
            self._wake.clear()

    def _remember(self, error):
        self.errors = (self.errors + [error])[-10:]
