"""Supervision: ``paramlearn up`` as a user runs it, signalled and with its nodes killed.

``up`` runs a configuration whose simulator replays every trial in real time (T = 1 s), so a
trial is in flight long enough to kill a node during it, with a trial timeout of 2 s. Node
process ids are read from the line ``up`` prints at start and after each restart. Every wait
has a timeout.
"""

import os
import signal
import time

import pytest
import rclpy
import yaml
from rclpy.context import Context
from trajectory_msgs.msg import JointTrajectory

from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.core.config import config_path
from paramlearn_ros.nodes.supervision import Backoff, spin
from ros_fixtures import ByStamp, UpProcess, alive, ros_environment, wait_for

pytestmark = pytest.mark.ros

OFFSET = 3  # shared with test_ros_trust (modules run one after the other)
TRIAL_TIMEOUT = 2.0  # [s] of the learner here
STOP_S = 5.0  # nodes stop within this after a signal [s]
GOAL_TIMEOUT = 60.0
SYSTEM_TIMEOUT = 60.0  # [s] for three nodes to come up while another test file loads both cores


@pytest.fixture(scope='module')
def domain():
    with ros_environment(OFFSET) as domain_id:
        yield domain_id


@pytest.fixture(scope='module')
def config(tmp_path_factory):
    """planar4.yaml with a real-time simulator and a short trial timeout."""
    document = yaml.safe_load(config_path('planar4.yaml').read_text())
    document['/**/simulator']['ros__parameters']['real_time'] = True
    document['/**/learner']['ros__parameters'].update(trial_timeout=TRIAL_TIMEOUT,
                                                      random_starts=4)
    path = tmp_path_factory.mktemp('supervision') / 'paced.yaml'
    path.write_text(yaml.dump(document, Dumper=_Quoting))
    return path


class _Quoting(yaml.SafeDumper):
    """Quotes every string: rcl's YAML reads a bare y as a boolean."""


_Quoting.add_representer(
    str, lambda dumper, text: dumper.represent_scalar('tag:yaml.org,2002:str', text, style="'"))


class Up(UpProcess):
    """``paramlearn up`` of ``config`` with its database and logs in ``work``, its three
    nodes started."""

    def __init__(self, config, work):
        super().__init__(['--config', str(config), '--database', str(work / 'knowledge.db'),
                          '--log-dir', str(work / 'logs')])
        self.logs = work / 'logs'
        assert wait_for(lambda: len(self.pids) == 3, 30.0), self.lines

    def report(self, lines=40):
        """What ``up`` printed and the last ``lines`` lines of each node's log."""
        parts = [''.join(self.lines)]
        for log in sorted(self.logs.glob('*.log')):
            tail = log.read_text(errors='replace').splitlines()[-lines:]
            parts.append(f'--- {log.name}\n' + '\n'.join(tail))
        return '\n'.join(parts)

    def stop(self):
        super().stop(interrupt=False)


@pytest.fixture
def up(domain, config, tmp_path):
    running = Up(config, tmp_path)
    try:
        yield running
    finally:
        running.stop()


def test_a_system_not_up_is_reported_part_by_part(domain):
    """Before any ``up`` of this module: nothing on the domain, and the error of
    wait_for_system names every part that is missing."""
    with LearnerClient(name='test_not_up') as client:
        with pytest.raises(RuntimeError) as raised:
            client.wait_for_system(timeout=0.3)
    message = str(raised.value)
    assert 'did not come up within 0.3 s' in message
    for part in ('no subscriber of /goal', 'no subscriber of /feedforward',
                 "the store's service /knowledge_store/query is not ready",
                 'no learner heartbeat heard'):
        assert part in message, message


@pytest.mark.slow
@pytest.mark.parametrize('number', [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_to_up_stops_every_node_within_5_s(up, number):
    nodes = list(up.pids.values())
    assert all(alive(pid) for pid in nodes)
    up.process.send_signal(number)
    started = time.monotonic()
    assert up.process.wait(STOP_S + 1.0) == 0
    assert wait_for(lambda: not any(alive(pid) for pid in nodes), 0.5)
    assert time.monotonic() - started < STOP_S + 1.0
    assert any(signal.Signals(number).name in line for line in up.lines)


def test_nodes_die_with_up_when_it_is_killed(up):
    nodes = list(up.pids.values())
    up.process.kill()  # SIGKILL: up cannot stop them; PR_SET_PDEATHSIG does
    up.process.wait(5.0)
    assert wait_for(lambda: not any(alive(pid) for pid in nodes), STOP_S)


def _in_flight(client, feedforwards, goal):
    """Send ``goal`` on the topic; its id once its first trial is on its way."""
    before = set(feedforwards.messages)
    goal_id = client.send_goal(goal, wait=False)
    assert client.spin_until(lambda: set(feedforwards.messages) - before, 10.0)
    return goal_id


def _final(client, goal_id, timeout):
    final = {}

    def arrived():
        while client.statuses:
            status = client.statuses.pop(0)
            if status.get('goal_id') == goal_id and status.get('state') in (
                    'converged', 'failed', 'rejected', 'canceled'):
                final.update(status)
        return bool(final)
    assert client.spin_until(arrived, timeout), f'goal {goal_id}: no final status'
    return final


def _endpoints(client, node):
    """Endpoint ids of ``node``'s subscription to its input (goal or feedforward)."""
    topic = {'learner': '/goal', 'simulator': '/feedforward'}[node]
    return {bytes(e.endpoint_gid) for e in client.node.get_subscriptions_info_by_topic(topic)
            if e.node_name == node}


@pytest.mark.slow
@pytest.mark.parametrize('node, reasons', [
    ('simulator', ('simulator did not answer',)),
    # the supervisor's status for the dead learner's goal
    ('learner', ('learner exited',))])
def test_a_killed_node_is_restarted_its_goal_fails_and_the_next_converges(up, node, reasons):
    with LearnerClient(name='test_supervision') as client:
        feedforwards = ByStamp(client.node, JointTrajectory, 'feedforward')
        try:
            client.wait_for_system(timeout=SYSTEM_TIMEOUT)
        except RuntimeError as error:
            pytest.fail(f'{error}\n{up.report()}')
        warm = client.send_goal([1.8, 1.3], timeout=GOAL_TIMEOUT)
        assert warm['state'] == 'converged', warm
        old, before = up.pids[node], _endpoints(client, node)
        killed_instance = client.instance
        goal_id = _in_flight(client, feedforwards, [1.9, 1.2])
        os.kill(old, signal.SIGKILL)
        killed = time.monotonic()
        status = _final(client, goal_id, TRIAL_TIMEOUT + 2.0)
        assert status['state'] == 'failed', status
        assert any(reason in status['reason'] for reason in reasons), status
        assert time.monotonic() - killed < TRIAL_TIMEOUT + 2.0
        assert wait_for(lambda: up.pids[node] != old, 5.0), up.lines
        assert any(f'{node} exited' in line for line in up.lines)
        # the dead node's endpoints stay on the graph until their lease ends: wait for new ones
        assert client.spin_until(lambda: _endpoints(client, node) - before, 30.0)
        # the same client: it follows the restarted learner (its heartbeat) on its own
        status = client.send_goal([1.9, 1.2], timeout=GOAL_TIMEOUT)
        assert status['state'] == 'converged', (status, _heard(client), up.lines)
        if node == 'learner':  # the restarted learner has it, and says so
            assert status['instance'] == client.instance != killed_instance, status
        assert all(alive(pid) for pid in up.pids.values())


def _heard(client):
    """The learner instances ``client`` heard: id, start [ns], last beat sent [ns]."""
    return [(i[:8], k.started_ns, k.beat_ns) for i, k in client.watch.instances.items()]


def test_a_status_after_the_context_went_down_does_not_raise(domain):
    """The shutdown race: SIGTERM shuts the context down while the worker still reports a
    goal; publishing then raises RCLError, which must not kill the worker."""
    context = Context()
    rclpy.init(context=context, domain_id=domain)
    learner = LearnerNode(context=context, namespace='/race')
    try:
        rclpy.shutdown(context=context)
        learner._status('1.000000001', [1.0, 1.0], 'failed', reason='shutting down')
        assert learner._worker.is_alive()
    finally:
        started = time.monotonic()
        learner.destroy_node()
        assert time.monotonic() - started < STOP_S
        assert not learner._worker.is_alive()


def test_restart_delays_double_to_their_longest_and_reset_after_a_stable_run():
    backoff = Backoff(first=0.5, longest=4.0, stable=30.0)
    assert [backoff.after_exit(1.0) for _ in range(5)] == [0.5, 1.0, 2.0, 4.0, 4.0]
    assert backoff.after_exit(31.0) == 0.5  # it ran long enough: start over
    assert backoff.after_exit(1.0) == 1.0


class _Executor:
    """An executor whose spin_once raises what rclpy raises when SIGTERM shuts its context
    down under a take: after ``shut`` calls the context is down, then the take fails."""

    def __init__(self, shut):
        self.context, self.calls, self.shut = self, 0, shut
        self.nodes = []

    def ok(self):
        return self.calls < self.shut

    def add_node(self, node):
        self.nodes.append(node)

    def remove_node(self, node):
        self.nodes.remove(node)

    def spin_once(self, timeout_sec):
        self.calls += 1
        if self.calls >= self.shut:
            raise RuntimeError('Unable to convert call argument \'0\' to Python object')


def test_a_take_that_fails_once_the_context_is_down_ends_the_spin_not_the_node():
    executor = _Executor(shut=3)
    spin('node', period=0.0, executor=executor)  # returns: the node is destroyed by main()
    assert executor.calls == 3 and executor.nodes == []
    alive = _Executor(shut=3)
    alive.ok = lambda: True  # the same error while the context is up is a fault
    with pytest.raises(RuntimeError, match='Unable to convert'):
        spin('node', period=0.0, executor=alive)
    assert alive.nodes == []
