"""Shared helpers of the ROS tests: a domain per test module, loopback only, and listeners.

Every module that runs ROS picks its own ``offset``, so modules never hear each other even
when several test runs share the machine (the domain also depends on the process id).
"""

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading

import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.context import Context
from rclpy.parameter import Parameter

from paramlearn_ros.cli.commands import wait_until
from paramlearn_ros.core.config import node_parameters
from paramlearn_ros.nodes.ros_common import diagnostic_values, stamp_id

MODULE_DOMAINS = 7  # ROS test modules: offsets 0 .. 6


# test runs side by side: slot 0 .. 30, from PARAMLEARN_TEST_SLOT or the pid; their domains
# 1 .. 217 stay below the Makefile's for demos, benches and the tests that take its
# ROS_DOMAIN_ID (223 .. 232): a slot whose block reached them shared a domain with another
# test's learner, whose heartbeat a client takes for a restart
SLOTS = 31


def _slot():
    """This test process's slot: PARAMLEARN_TEST_SLOT, else the process id (or, under
    pytest-xdist, the run's id) modulo SLOTS; pytest-xdist's workers of one run take the
    slots after it, one each, so that they never share a domain."""
    given = os.environ.get('PARAMLEARN_TEST_SLOT')
    if given is not None and not 0 <= int(given) < SLOTS:
        raise ValueError(f'PARAMLEARN_TEST_SLOT must be in [0, {SLOTS})')
    worker = os.environ.get('PYTEST_XDIST_WORKER', '')  # 'gw0', 'gw1', ...
    if not worker.startswith('gw'):
        return int(given) if given is not None else os.getpid() % SLOTS
    run = os.environ.get('PYTEST_XDIST_TESTRUNUID', '0')
    base = int(given) if given is not None else int(run, 16) % SLOTS
    return (base + int(worker[2:])) % SLOTS


def domain_id(offset):
    """ROS_DOMAIN_ID of this test process for module ``offset`` (1 .. 217).

    Runs that must not meet (several clones tested at once) set ``PARAMLEARN_TEST_SLOT``
    to distinct values in 0 .. 30 (a run with pytest-xdist's N workers takes N slots from
    it); otherwise the slot comes from the process id (:func:`_slot`).
    """
    if not 0 <= offset < MODULE_DOMAINS:
        raise ValueError(f'offset must be in [0, {MODULE_DOMAINS})')
    return 1 + _slot() * MODULE_DOMAINS + offset


@contextlib.contextmanager
def ros_environment(offset):
    """Set ROS_DOMAIN_ID and loopback-only discovery for this process and its children."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv('ROS_DOMAIN_ID', str(domain_id(offset)))
        patch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        yield domain_id(offset)


@contextlib.contextmanager
def private_context(offset):
    """A private rclpy Context on module ``offset``'s domain, loopback only, shut down after
    the block."""
    with ros_environment(offset):
        context = Context()
        rclpy.init(context=context, domain_id=domain_id(offset))
        try:
            yield context
        finally:
            rclpy.try_shutdown(context=context)


@contextlib.contextmanager
def spinning(context, nodes, threads=4):
    """``nodes`` (nodes on ``context``: a dict or a list) on a MultiThreadedExecutor of
    ``threads`` spun in a thread; the executor. After the block: the executor shut down,
    the nodes destroyed."""
    from rclpy.executors import MultiThreadedExecutor
    nodes = list(nodes.values() if isinstance(nodes, dict) else nodes)
    executor = MultiThreadedExecutor(num_threads=threads, context=context)
    for node in nodes:
        executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield executor
    finally:
        executor.shutdown()
        spinner.join(timeout=5.0)
        for node in nodes:
            node.destroy_node()


@contextlib.contextmanager
def paused(executor, node):
    """``node`` off ``executor`` for the block (it answers nothing), then back on it."""
    executor.remove_node(node)
    try:
        yield
    finally:
        executor.add_node(node)


def flat(values, prefix=''):
    """A params-file section's nested dicts as the dotted names rcl gives them."""
    out = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(flat(value, f'{prefix}{key}.'))
        else:
            out[prefix + key] = value
    return out


JTC_ARM_RATES = dict(update_rate=250.0, state_publish_rate=50.0)  # [Hz] in-process arms


def jtc_arm_parameters(task, arm_config, real_time_factor, **overrides):
    """Parameter overrides of an in-process jtc_arm: the ``task`` values, the arm of
    ``arm_config`` (a config file's jtc_arm section), controller ``arm_controller`` at
    ``real_time_factor`` and JTC_ARM_RATES, then ``overrides``."""
    values = dict(task)
    values.update(flat(node_parameters(arm_config, 'jtc_arm')))
    values.update(controller_name='arm_controller', real_time_factor=real_time_factor,
                  **JTC_ARM_RATES)
    values.update(overrides)
    return [Parameter(k, value=v) for k, v in values.items()]


def alive(pid):
    """Whether process ``pid`` runs (not gone, not a zombie)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f'/proc/{pid}/stat') as stream:
            return stream.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except OSError:
        return True


class UpProcess:
    """``paramlearn up`` with ``arguments`` in a child process: its output lines and the pids
    of the nodes it started (from its "name (pid N)" lines)."""

    def __init__(self, arguments):
        self.process = subprocess.Popen(
            [sys.executable, '-m', 'paramlearn_ros.cli.main', 'up', *arguments],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines, self.pids = [], {}
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.process.stdout:
            self.lines.append(line)
            for node, pid in re.findall(r'(\w+) (?:restarted )?\(pid (\d+)\)', line):
                self.pids[node] = int(pid)

    def stop(self, interrupt=True):
        """Stop ``up`` (SIGINT first with ``interrupt``, SIGKILL after 10 s or at once
        without), then SIGKILL any node not gone NODES_STOP_S after it, whatever failed
        (its death sends them SIGTERM: a node killed while Fast DDS sets up its transports
        may leave them half made for the next process)."""
        if self.process.poll() is None:
            if interrupt:
                self.process.send_signal(signal.SIGINT)
            try:
                self.process.wait(10.0 if interrupt else 0.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(10.0)
        nodes = list(self.pids.values())
        wait_for(lambda: not any(alive(pid) for pid in nodes), NODES_STOP_S)
        for pid in nodes:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


WAIT_TIMEOUT = 10.0  # [s] of wait_for unless told
NODES_STOP_S = 10.0  # [s] UpProcess.stop waits for the nodes before it kills them


def wait_for(predicate, timeout=WAIT_TIMEOUT, poll=0.005):
    """Poll ``predicate`` every ``poll`` [s] until it holds (True) or ``timeout`` [s] passes."""
    return wait_until(predicate, timeout, poll)


class ByStamp:
    """Messages of one topic on a client node, keyed by their header stamp (the id)."""

    def __init__(self, node, message_type, topic, depth=50):
        self.messages = {}
        node.create_subscription(message_type, topic, self._on_message, depth)

    def _on_message(self, message):
        self.messages[stamp_id(message.header.stamp)] = message


class SimulatorStatus(ByStamp):
    """simulator/status by trial id: (message text, {key: value})."""

    def __init__(self, node):
        super().__init__(node, DiagnosticArray, 'simulator/status')

    def get(self, trial_id):
        message = self.messages.get(trial_id)
        if message is None:
            return None
        return message.status[0].message, diagnostic_values(message)
