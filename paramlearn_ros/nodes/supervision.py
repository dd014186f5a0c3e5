"""Supervision of the node processes: they die with their parent, stop on SIGHUP as on
SIGINT/SIGTERM, and ``paramlearn up`` restarts a node that died (with backoff) and fails the
goals a dead learner held.

A node whose configuration is refused while it is constructed (before it spins: a parameter
out of range or of the wrong type, a missing file, a database that is not ours) exits with
:data:`CONFIGURATION_EXIT` after writing its reason to stderr and to the file named by
``PARAMLEARN_EXIT_REASON`` (:func:`configuration_error`): starting it again would fail the
same way, so ``paramlearn up`` does not restart it but stops with that reason. Any other
exit, at start-up or later (a crash, a kill, a storage fault at start-up), is restarted.
"""

import ctypes
import os
import signal
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor

from .diagnostics import diagnostic
from .ros_messages import FINAL_STATES, GOAL_QOS, STATUS_QOS, diagnostic_values, stamp_id

PARENT_VARIABLE = 'PARAMLEARN_SUPERVISOR_PID'  # set by System for its children
REASON_VARIABLE = 'PARAMLEARN_EXIT_REASON'  # a file for a configuration error's reason
CONFIGURATION_EXIT = 78  # exit status of a refused configuration (EX_CONFIG, sysexits.h)
PR_SET_PDEATHSIG = 1  # linux/prctl.h


def configuration_error(text):
    """Exit with CONFIGURATION_EXIT after writing ``text`` (the reason) to stderr and, when
    ``PARAMLEARN_EXIT_REASON`` names a file, to that file."""
    print(text, file=sys.stderr, flush=True)
    path = os.environ.get(REASON_VARIABLE)
    if path:
        try:
            with open(path, 'w') as stream:
                stream.write(text)
        except OSError as error:
            print(f'the reason was not written to {path}: {error}', file=sys.stderr)
    sys.exit(CONFIGURATION_EXIT)


def set_death_signal():
    """Ask Linux to send this process SIGTERM when the thread that started it exits (kept
    across exec; harmless elsewhere). System runs it in each child between fork and exec."""
    if sys.platform.startswith('linux'):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))


def die_with_parent():
    """:func:`set_death_signal`, and exit now if the supervisor that started this process
    (``PARAMLEARN_SUPERVISOR_PID``) is already gone."""
    if not sys.platform.startswith('linux'):
        return
    set_death_signal()
    parent = os.environ.get(PARENT_VARIABLE)
    if parent and os.getppid() != int(parent):
        sys.exit(f'{sys.argv[0]}: the supervisor {parent} is gone')


def hang_up(number, frame):
    raise KeyboardInterrupt  # SIGHUP ends the node like SIGINT


def spin(node, period=0.25, executor=None):
    """Spin ``node`` (on ``executor``, default the global one) until shutdown, returning to
    Python every ``period`` [s] so that the SIGHUP handler runs; rclpy handles SIGINT and
    SIGTERM itself."""
    signal.signal(signal.SIGHUP, hang_up)
    executor = executor or rclpy.get_global_executor()
    executor.add_node(node)
    try:
        while executor.context.ok():
            try:
                executor.spin_once(timeout_sec=period)
            except RuntimeError:  # rclpy's RCLError among them
                if executor.context.ok():
                    raise
                # SIGINT or SIGTERM shut the context down under a take (rclpy raises
                # 'Unable to convert call argument' or an RCLError): the node ends
    finally:
        executor.remove_node(node)


class Backoff:
    """Restart delays of one node [s]: ``first``, doubling up to ``longest``; back to
    ``first`` once the node has run ``stable`` seconds."""

    def __init__(self, first=0.5, longest=8.0, stable=30.0):
        self.first, self.longest, self.stable = first, longest, stable
        self.delay = first

    def after_exit(self, ran_s):
        """The delay before the next start of a node that ran ``ran_s`` [s]."""
        if ran_s >= self.stable:
            self.delay = self.first
        delay, self.delay = self.delay, min(2 * self.delay, self.longest)
        return delay


class GoalWatch:
    """Goals sent to the learner that have no final status yet (a private-context node on
    ``goal`` and ``learner/status``); :meth:`fail_all` ends them ``failed`` with a reason
    when the learner died, since nobody else will."""

    def __init__(self, namespace=''):
        self.context = Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node('paramlearn_up', namespace=namespace or None,
                                      context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.open = {}  # goal id -> goal (list)
        self.status_pub = self.node.create_publisher(DiagnosticArray, 'learner/status',
                                                     STATUS_QOS)
        self.node.create_subscription(PointStamped, 'goal', self._on_goal, GOAL_QOS)
        self.node.create_subscription(DiagnosticArray, 'learner/status', self._on_status,
                                      STATUS_QOS)

    def _on_goal(self, message):
        point = message.point
        self.open[stamp_id(message.header.stamp)] = [point.x, point.y, point.z]

    def _on_status(self, message):
        values = diagnostic_values(message)
        goal_id = values.get('goal_id')
        if values.get('state') in FINAL_STATES:
            self.open.pop(goal_id, None)
        elif goal_id and goal_id not in self.open:
            self.open[goal_id] = values.get('goal', '')

    def spin(self, seconds):
        deadline = time.monotonic() + seconds
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            self.executor.spin_once(timeout_sec=remaining)

    def fail_all(self, reason):
        """Publish ``failed`` with ``reason`` for every open goal; returns their ids."""
        ended = list(self.open)
        for goal_id in ended:
            self.status_pub.publish(diagnostic(
                'learner', 'error', 'failed',
                {'goal_id': goal_id, 'goal': self.open.pop(goal_id), 'state': 'failed',
                 'trials': 0, 'endpoint_error': float('nan'), 'cost': float('nan'),
                 'theta': [], 'reason': reason}, self.node.get_clock().now().to_msg()))
        return ended

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)
