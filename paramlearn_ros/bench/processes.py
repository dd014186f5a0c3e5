"""Child processes of the benches and tests: a free port, a clean stop, CPU time."""

import os
import signal
import socket
import subprocess

STOP_TIMEOUT = 15.0  # [s] a child stops on SIGINT (SIGTERM for the browser), else killed
CLOCK_TICKS = os.sysconf('SC_CLK_TCK')


def free_port():
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


def stop(process, sig=signal.SIGINT, group=False):
    """Stop a child: ``sig`` (to its process group with ``group``), then SIGKILL after
    STOP_TIMEOUT."""
    if process.poll() is not None:
        return
    try:
        os.killpg(process.pid, sig) if group else process.send_signal(sig)
        process.wait(STOP_TIMEOUT)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL) if group else process.kill()
        process.wait()
    except ProcessLookupError:
        process.wait()


def cpu_seconds(session=None, pid=None):
    """User + system CPU time [s] of a process (``pid``) or of every process of a session
    (``session``: a child started with ``start_new_session``) that is alive now."""
    total = 0.0
    for entry in [str(pid)] if pid is not None else os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as stream:
                fields = stream.read().rpartition(')')[2].split()
        except OSError:
            continue
        # after the command: state ppid pgrp session ... utime (12) stime (13)
        if session is None or int(fields[3]) == session:
            total += (int(fields[11]) + int(fields[12])) / CLOCK_TICKS
    return total
