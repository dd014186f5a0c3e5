"""Which replies to a trial are the simulator's: the simulator signs what it published.

Jazzy's rclpy hands a subscription callback no publisher identity (its ``MessageInfo`` has
timestamps and sequence numbers only; ``publisher_gid`` arrived after Jazzy, ros2/rclpy#1466),
so the learner cannot tell a forged ``endpoint`` from the simulator's by its sender. Instead the
simulator's ``simulator/status`` of a trial carries ``replies`` (the SHA-256 digests of the
canonical encoding of the ``trial_record``, ``trial_state`` and ``endpoint`` it published: not
their CDR serialization, whose alignment padding is not initialized) and ``signature``,
an HMAC-SHA256 over the trial id, the status text, its reason and those digests, keyed by a
secret of the system. The learner accepts a trial's replies only when a correctly signed status
names their digests. The key is the environment variable ``PARAMLEARN_TRIAL_KEY`` (hex, at least
16 bytes): ``paramlearn up`` makes one per system and gives it to its nodes. It is never a ROS
parameter, which any node on the domain could read.
"""

import array
import hashlib
import hmac
import os
import struct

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


def digest(message):
    """SHA-256 (hex) of a message's contents, field by field (equal for equal contents)."""
    chunks = []
    _encode(message, chunks)
    return hashlib.sha256(b''.join(chunks)).hexdigest()


def _encode(value, chunks):
    """A canonical, typed byte encoding of a ROS message value into ``chunks``."""
    if hasattr(value, 'get_fields_and_field_types'):
        for name in value.get_fields_and_field_types():
            _encode(getattr(value, name), chunks)
    elif isinstance(value, bool):
        chunks.append(b'b1' if value else b'b0')
    elif isinstance(value, int):
        chunks.append(b'i' + struct.pack('<q', value))
    elif isinstance(value, float):
        chunks.append(b'f' + struct.pack('<d', value))
    elif isinstance(value, str):
        text = value.encode()
        chunks.append(b's' + struct.pack('<I', len(text)) + text)
    elif isinstance(value, array.array) and value.typecode in 'fd':
        chunks.append(b'F' + struct.pack('<I', len(value))
                      + struct.pack(f'<{len(value)}d', *value))
    else:  # sequences of messages, strings, integers
        items = list(value)
        chunks.append(b'L' + struct.pack('<I', len(items)))
        for item in items:
            _encode(item, chunks)


def signature(key, trial_id, text, reason, digests):
    """HMAC-SHA256 (hex) of what a status states about one trial."""
    payload = '\n'.join([trial_id, text, reason, *digests]).encode()
    return hmac.new(key, payload, hashlib.sha256).hexdigest()


def signed_values(key, trial_id, text, reason, replies=()):
    """Status entries ``replies`` and ``signature`` for a trial (empty without a key)."""
    if key is None:
        return {}
    digests = [digest(message) for message in replies]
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
