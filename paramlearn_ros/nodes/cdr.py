"""The trial messages in their serialized form (CDR, as rmw publishes them), written from and
read into numpy arrays in bulk: trajectory_msgs/JointTrajectory (:func:`encode_trajectory`,
:func:`decode_trajectory`), and sensor_msgs/JointState and geometry_msgs/PointStamped
(:func:`encode_joint_state`, :func:`encode_point`; read them with rclpy's
``deserialize_message``).

A trial's feedforward and record have 100 to 1000 points; rclpy builds and parses a
JointTrajectory one Python object per point (about 7 us a point each way). Here a message is
laid out once, every point in the same layout, and its arrays are written and read with
numpy: publishers send the bytes (``Publisher.publish`` takes serialized messages), raw
subscriptions (``raw=True``) receive them, and a digest of a reply is that of the very bytes
sent (:mod:`.trial_auth`).

The encoding is plain little-endian CDR (XCDR1, encapsulation ``00 01 00 00``): 4-byte
lengths, strings with their NUL, float64 aligned to 8 bytes from the start of the payload
after the encapsulation; padding is written as zeros (rmw leaves it uninitialized).
Trajectories whose points differ in the length of a field from the first point's are refused
(ValueError): every producer of ours writes uniform points.
"""

import functools
import struct
from typing import NamedTuple

import numpy as np

ENCAPSULATION = b'\x00\x01\x00\x00'  # CDR_LE
FIELDS = ('positions', 'velocities', 'accelerations', 'effort')
MIN_POINT_SIZE = 4 * len(FIELDS) + 8  # [bytes] the lengths and the time of an empty point


class Trajectory(NamedTuple):
    """A decoded JointTrajectory: stamp (sec, nanosec), frame, joint names, times [s] and
    one (points, values) array per field of :data:`FIELDS`."""
    sec: int
    nanosec: int
    frame_id: str
    joint_names: list
    t: np.ndarray
    positions: np.ndarray
    velocities: np.ndarray
    accelerations: np.ndarray
    effort: np.ndarray


def _align(offset, size):
    return offset + (-offset) % size


class _Layout:
    """Offsets in a point that starts at offset 0 or 4 (mod 8) with fields of ``sizes``
    values each: its byte size, the offsets of the lengths, of the data and of the time."""

    def __init__(self, sizes):
        self.sizes = tuple(sizes)
        self.size, self.lengths, self.data, self.time = {}, {}, {}, {}
        for phase in (0, 4):
            offset, lengths, data = phase, [], []
            for count in self.sizes:
                offset = _align(offset, 4)
                lengths.append(offset - phase)
                offset += 4
                if count:
                    offset = _align(offset, 8)
                data.append(offset - phase)
                offset += 8 * count
            offset = _align(offset, 4)
            self.time[phase] = offset - phase
            self.size[phase] = offset + 8 - phase
            self.lengths[phase], self.data[phase] = lengths, data

    def starts(self, first, count):
        """Start offsets and phases of ``count`` points from offset ``first``: the phase of
        a point follows from the previous one's, so from the second point on it repeats
        with a period of at most two."""
        phases = [first % 8]
        for _ in range(2):
            phases.append((phases[-1] + self.size[phases[-1]]) % 8)
        index = np.arange(count)
        phase = np.where(index == 0, phases[0], np.where(index % 2 == 1, phases[1], phases[2]))
        size = np.where(phase == 0, self.size[0], self.size[4])
        starts = first + np.concatenate(([0], np.cumsum(size[:-1]))) if count else index
        return starts.astype(np.int64), phase

    def offsets(self, table, index, starts, phase):
        """Offsets of entry ``index`` of ``table`` (lengths or data) of every point."""
        return starts + np.where(phase == 0, table[0][index], table[4][index])


class _Indices(NamedTuple):
    """Where every point of a trajectory's layout keeps its values: the byte offset after
    the last point (``end``), per field the word index of each point's length
    (``lengths``) and the double index of each of its values (``data``: points x values),
    and the word index of each point's seconds (``time``; its nanoseconds follow)."""
    end: int
    lengths: tuple
    data: tuple
    time: np.ndarray


def _frozen(array):
    array.flags.writeable = False
    return array


# Layouts whose indices are kept (:func:`_indices`): a node sends and receives trajectories
# of one or two layouts (its joints, its frame, its number of points), a few kB each
KEPT_LAYOUTS = 16


@functools.lru_cache(maxsize=KEPT_LAYOUTS)
def _indices(sizes, first, count):
    """The :class:`_Indices` of ``count`` points of fields of ``sizes`` values from payload
    offset ``first`` (read-only arrays, computed once per layout)."""
    layout = _Layout(sizes)
    starts, phase = layout.starts(first, count)
    end = int(starts[-1] + layout.size[int(phase[-1])]) if count else first
    lengths = tuple(_frozen(layout.offsets(layout.lengths, k, starts, phase) // 4)
                    for k in range(len(sizes)))
    data = tuple(_frozen((layout.offsets(layout.data, k, starts, phase) // 8)[:, None]
                         + np.arange(size)) for k, size in enumerate(sizes))
    time = _frozen((starts + np.where(phase == 0, layout.time[0], layout.time[4])) // 4)
    return _Indices(end, lengths, data, time)


class _Writer:
    """Sequential writes of a CDR payload (after the encapsulation), padding with zeros."""

    def __init__(self):
        self.payload = bytearray()

    def align(self, size):
        self.payload += bytes((-len(self.payload)) % size)

    def uint32(self, value):
        self.align(4)
        self.payload += struct.pack('<I', value)

    def header(self, sec, nanosec, frame_id):
        self.align(4)
        self.payload += struct.pack('<iI', sec, nanosec)
        self.string(frame_id)

    def string(self, text):
        raw = text.encode() + b'\x00'
        self.uint32(len(raw))
        self.payload += raw

    def strings(self, texts):
        self.uint32(len(texts))
        for text in texts:
            self.string(text)

    def doubles(self, values, sequence=True):
        values = np.asarray(values, dtype='<f8').ravel()
        if sequence:
            self.uint32(values.size)
        if values.size:
            self.align(8)
            self.payload += values.tobytes()

    def message(self):
        return ENCAPSULATION + bytes(self.payload)


def encode_joint_state(sec, nanosec, names, position, velocity, effort, frame_id=''):
    """A serialized sensor_msgs/JointState (bytes)."""
    writer = _Writer()
    writer.header(sec, nanosec, frame_id)
    writer.strings(list(names))
    for values in (position, velocity, effort):
        writer.doubles(values)
    return writer.message()


def encode_point(sec, nanosec, frame_id, point):
    """A serialized geometry_msgs/PointStamped (bytes) at ``point`` (x, y, z) [m]."""
    writer = _Writer()
    writer.header(sec, nanosec, frame_id)
    writer.doubles(point, sequence=False)
    return writer.message()


def header_stamp(data):
    """(sec, nanosec) of the header that a serialized message starts with."""
    if len(data) < 12 or bytes(data[:2]) != ENCAPSULATION[:2]:
        raise ValueError('not a little-endian CDR message with a header')
    return struct.unpack_from('<iI', data, 4)


def encode_trajectory(sec, nanosec, frame_id, joint_names, t, fields):
    """The serialized JointTrajectory (bytes) of times ``t`` [s] and ``fields``: one
    (points, values) array or None (no values) per field of :data:`FIELDS`."""
    t = np.asarray(t, dtype=float)
    count = len(t)
    arrays = [np.zeros((count, 0)) if f is None or not count
              else np.asarray(f, dtype=float).reshape(count, -1) for f in fields]
    writer = _Writer()
    writer.header(sec, nanosec, frame_id)
    writer.strings(list(joint_names))
    writer.uint32(count)
    head = writer.payload
    indices = _indices(tuple(a.shape[1] for a in arrays), len(head), count)
    end = indices.end
    body = np.zeros(_align(end, 8), dtype=np.uint8)
    body[:len(head)] = np.frombuffer(bytes(head), dtype=np.uint8)
    words, doubles = body.view('<u4'), body.view('<f8')
    for k, values in enumerate(arrays):
        words[indices.lengths[k]] = values.shape[1]
        if values.shape[1]:
            doubles[indices.data[k]] = values
    nanoseconds = np.rint(t * 1e9).astype(np.int64)
    words[indices.time] = (nanoseconds // 1_000_000_000).astype(np.int32).view(np.uint32)
    words[indices.time + 1] = nanoseconds % 1_000_000_000
    return ENCAPSULATION + body[:end].tobytes()


class _Reader:
    """Sequential reads of the header fields, with bounds checks."""

    def __init__(self, payload):
        self.payload, self.offset = payload, 0

    def take(self, size, alignment):
        self.offset = _align(self.offset, alignment)
        if self.offset + size > len(self.payload):
            raise ValueError('the serialized trajectory is truncated')
        start = self.offset
        self.offset += size
        return self.payload[start:self.offset]

    def uint32(self):
        return struct.unpack('<I', self.take(4, 4))[0]

    def string(self):
        raw = self.take(self.uint32(), 1)
        if not raw or raw[-1:] != b'\x00':
            raise ValueError('a string of the serialized trajectory lacks its NUL')
        return bytes(raw[:-1]).decode()


def decode_trajectory(data):
    """The :class:`Trajectory` of a serialized JointTrajectory; ValueError if it is not one
    of uniform points in little-endian CDR."""
    data = bytes(data)
    if data[:2] != ENCAPSULATION[:2]:
        raise ValueError('not a little-endian CDR trajectory')
    payload = memoryview(data)[4:]
    reader = _Reader(payload)
    sec, nanosec = struct.unpack('<iI', reader.take(8, 4))
    frame_id = reader.string()
    joint_names = [reader.string() for _ in range(reader.uint32())]
    count = reader.uint32()
    first = reader.offset
    if count * MIN_POINT_SIZE > len(payload) - first:
        raise ValueError(f'the serialized trajectory is too short for {count} points')
    sizes = []
    for _ in FIELDS:  # the first point's fields give the layout of all
        size = reader.uint32() if count else 0
        sizes.append(size)
        if size:
            reader.take(8 * size, 8)
    indices = _indices(tuple(sizes), first, count)
    if indices.end > len(payload):
        raise ValueError('the serialized trajectory is truncated or its points differ in '
                         'their number of values')
    words = np.frombuffer(payload[:len(payload) // 4 * 4], dtype='<u4')
    doubles = np.frombuffer(payload[:len(payload) // 8 * 8], dtype='<f8')
    arrays = []
    for k, size in enumerate(sizes):
        if np.any(words[indices.lengths[k]] != size):
            raise ValueError(f'the points differ in their number of {FIELDS[k]}')
        arrays.append(doubles[indices.data[k]] if size else np.zeros((count, 0)))
    at = indices.time
    seconds = words[at].view(np.int32).astype(float) if count else np.zeros(0)
    t = seconds + 1e-9 * words[at + 1] if count else seconds
    return Trajectory(sec, nanosec, frame_id, joint_names, t, *arrays)
