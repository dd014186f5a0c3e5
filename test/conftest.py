"""Test-run environment: loopback-only ROS discovery and a domain of this run's own."""

import os
import random

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # before numpy: tiny problems, 2 cores
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 200)))


# A shared-memory port of Fast DDS that a killed process left empty (its segment created,
# never sized) hangs the next participant that picks that port, for ever (Fast DDS 2.14,
# SharedMemGlobal::open_port_internal): this run's participants must not meet one that an
# earlier run on the machine left. One is empty, older than STALE_PORT_S (its creator sizes
# it within microseconds) and open in no process.
SHM = '/dev/shm'
STALE_PORT_S = 60.0


def _open_anywhere():
    """The files that some process has open (every readable /proc/<pid>/fd)."""
    names = set()
    for pid in filter(str.isdigit, os.listdir('/proc')):
        try:
            for fd in os.listdir(f'/proc/{pid}/fd'):
                names.add(os.readlink(f'/proc/{pid}/fd/{fd}'))
        except OSError:
            continue
    return names


def remove_stale_ports(now, directory=SHM):
    """Remove the empty Fast DDS ports of ``directory`` that are stale at ``now`` [s]."""
    if not os.path.isdir(directory):
        return
    stale = []
    for name in os.listdir(directory):
        path = os.path.join(directory, name)
        if not name.startswith('fastrtps_port') or name.endswith('_el'):
            continue
        try:
            status = os.stat(path)
        except OSError:
            continue
        if status.st_size == 0 and now - status.st_mtime > STALE_PORT_S:
            stale.append(path)
    if stale:
        held = _open_anywhere()
        for path in stale:
            if path not in held:
                try:
                    os.remove(path)
                except OSError:
                    pass


def pytest_sessionstart(session):
    import time
    remove_stale_ports(time.time())
