"""Which replies to a trial are the simulator's: the simulator signs what it published.

Jazzy's rclpy hands a subscription callback no publisher identity (its ``MessageInfo`` has
timestamps and sequence numbers only; ``publisher_gid`` arrived after Jazzy, ros2/rclpy#1466),
so the learner cannot tell a forged ``endpoint`` from the simulator's by its sender. Instead the
simulator's ``simulator/status`` of a trial carries ``replies`` (the SHA-256 digests of the
serialized ``trial_record``, ``trial_state`` and ``endpoint`` it published: it serializes each
once (:mod:`.cdr`, padding zeroed), publishes those bytes and digests the same bytes; the
learner takes the replies raw and digests what it received) and ``signature``, an HMAC-SHA256
over the trial id, the status text, its reason and those digests, keyed by a secret of the
system. The learner accepts a trial's replies only when a correctly signed status names their
digests. The key is the environment variable ``PARAMLEARN_TRIAL_KEY`` (hex, at least 16
bytes): ``paramlearn up`` makes one per system and gives it to its nodes. It is never a ROS
parameter, which any node on the domain could read.
"""

import hashlib
import hmac
import os

KEY_VARIABLE = 'PARAMLEARN_TRIAL_KEY'
REPLY_KINDS = ('record', 'state', 'endpoint')  # the order of the digests in ``replies``


def trial_key(environment=os.environ):
    """The system's key (bytes) from ``PARAMLEARN_TRIAL_KEY``; None when unset; ValueError
    when it is not hex of at least 16 bytes."""
    text = environment.get(KEY_VARIABLE, '')
    if not text:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise ValueError(f'{KEY_VARIABLE} must be hexadecimal') from None
    if len(key) < 16:
        raise ValueError(f'{KEY_VARIABLE} must hold at least 16 bytes (32 hex digits)')
    return key


def new_key():
    """A fresh key as hex, for ``PARAMLEARN_TRIAL_KEY``."""
    return os.urandom(32).hex()


def digest(data):
    """SHA-256 (hex) of a serialized message (bytes)."""
    return hashlib.sha256(data).hexdigest()


def signature(key, trial_id, text, reason, digests):
    """HMAC-SHA256 (hex) of what a status states about one trial."""
    payload = '\n'.join([trial_id, text, reason, *digests]).encode()
    return hmac.new(key, payload, hashlib.sha256).hexdigest()


def signed_values(key, trial_id, text, reason, replies=()):
    """Status entries ``replies`` and ``signature`` for a trial whose replies (serialized
    messages, in :data:`REPLY_KINDS` order) were ``replies`` (empty without a key)."""
    if key is None:
        return {}
    digests = [digest(data) for data in replies]
    return {'replies': ','.join(digests),
            'signature': signature(key, trial_id, text, reason, digests)}


def verified(key, trial_id, text, values):
    """The reply digests a status vouches for (list, empty for a rejection); None when its
    signature is missing or wrong."""
    digests = [d for d in values.get('replies', '').split(',') if d]
    expected = signature(key, trial_id, text, values.get('reason', ''), digests)
    if not hmac.compare_digest(expected, values.get('signature', '')):
        return None
    return digests
