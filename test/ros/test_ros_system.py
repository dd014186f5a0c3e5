"""The ROS system end to end: the three nodes as child processes, driven as a user would.

Two systems share this module's ROS domain: the default one (file database, the paper's
example) and, under the namespace ``/paced``, one whose simulator is the ``mild`` scenario
paced to real time, with a queue of one goal and a short trial timeout, for the mismatch,
overflow and crash tests. Every wait has a timeout; the store and the simulator are killed
with SIGKILL where a crash is the point.
"""

import hashlib
import json
import signal
import sqlite3
import time

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from core_fixtures import THETA0, THETA0_ENDPOINT, paper_setup, planar_fk
from paramlearn_ros.cli import main as cli
from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.cli.commands import System, scenario_parameters
from paramlearn_ros.core.knowledge.store import KnowledgeStore
from paramlearn_ros.core.knowledge.tasks import LearnedTask
from paramlearn_ros.nodes.ros_common import stamp_id, task_point, trajectory_message
from paramlearn_ros.core.sim.simulation import reference_from_theta
from ros_fixtures import ByStamp, SimulatorStatus, ros_environment

pytestmark = pytest.mark.ros

CONFIG = 'planar4.yaml'
TOLERANCE = 1e-4  # endpoint_tolerance of the learner in config/planar4.yaml [m]
GOAL_TIMEOUT = 60.0
PACED = '/paced'
PACED_TRIAL_TIMEOUT = 2.0  # [s], longer than one real-time replay (T = 1 s)
PACED_GOAL = [2.0, 1.5]
QUERY_TIMEOUT = 2.0  # [s] the learner waits for the store's answer and acknowledgement


class Probe:
    """A client that also watches feedforward, endpoint and simulator/status."""

    def __init__(self, namespace=''):
        self.client = LearnerClient(namespace, name='test_probe')
        node = self.client.node
        self.feedforwards = ByStamp(node, JointTrajectory, 'feedforward')
        self.endpoints = ByStamp(node, PointStamped, 'endpoint')
        self.states = ByStamp(node, JointState, 'trial_state')
        self.simulator = SimulatorStatus(node)
        self.feedforward_pub = node.create_publisher(JointTrajectory, 'feedforward', 10)

    def goal(self, goal, **options):
        """Send a goal, wait for its final status; also the trial ids sent meanwhile."""
        before = set(self.feedforwards.messages)
        status = self.client.send_goal(goal, timeout=options.pop('timeout', GOAL_TIMEOUT),
                                       **options)
        trial_ids = [k for k in self.feedforwards.messages if k not in before]
        # The last trial's replies come from the simulator, not the learner: give them time.
        self.spin_until(lambda: all(k in self.endpoints.messages for k in trial_ids), 5.0)
        return status, trial_ids

    def spin_until(self, predicate, timeout):
        return self.client.spin_until(predicate, timeout)

    def trial(self, message, timeout=10.0):
        """Publish a feedforward as is, stamped with a fresh id; (text, values) of its status."""
        message.header.stamp = self.client.ids.next()
        trial_id = stamp_id(message.header.stamp)
        self.feedforward_pub.publish(message)
        assert self.spin_until(lambda: self.simulator.get(trial_id) is not None, timeout), \
            f'no simulator/status for trial {trial_id}'
        return trial_id, self.simulator.get(trial_id)

    def summary(self, timeout=20.0):
        """The store's summary (dict), retrying while a restarted store is being found."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                success, message = self.client.call('knowledge_store/summary', 2.0)
                assert success
                return json.loads(message)
            except RuntimeError:
                if time.monotonic() > deadline:
                    raise

    def close(self):
        self.client.close()


def _acknowledged(status):
    return status['state'] == 'converged' and status['stored'] == 'True'


def _theta0_feedforward():
    setup = paper_setup()
    reference = reference_from_theta(setup.problem([2.0, 1.5]), THETA0, 0.01)
    return setup, reference, trajectory_message(setup.robot.joint_names, reference.t,
                                                reference.q, reference.qd, reference.qdd,
                                                Time())


def _sha256(path):
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------ fixtures
@pytest.fixture(scope='module')
def domain():
    with ros_environment(0) as domain_id:
        yield domain_id


@pytest.fixture(scope='module')
def files(tmp_path_factory):
    return tmp_path_factory.mktemp('ros_system')


@pytest.fixture(scope='module')
def system(domain, files):
    overrides = {'knowledge_store': {'database': str(files / 'knowledge.db'),
                                     'snapshot': str(files / 'snapshot.db')},
                 'learner': {'query_timeout': QUERY_TIMEOUT}}
    with System(CONFIG, overrides, log_dir=files / 'logs') as running:
        yield running


@pytest.fixture(scope='module')
def probe(system, files):
    probe = Probe()
    try:
        probe.client.wait_for_system()
        _until_linked(probe, [2.0, 1.5], [])
        empty = files / 'snapshot.db'
        KnowledgeStore(empty).close()
        key = paper_setup().knowledge_key
        assert probe.client.load() == (True, f'loaded 0 tasks of {key} from {empty} '
                                             '(0 in the file)')
        empty.unlink()
        yield probe
    finally:
        probe.close()


def _until_linked(probe, goal, learned, timeout=30.0):
    """Revisit ``goal`` until the learner gets knowledge from the store (discovery after a
    start can take seconds); acknowledged statuses go to ``learned``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status, _ = probe.goal(goal)
        assert status['state'] == 'converged', status
        if _acknowledged(status):
            learned.append(status)
        if status['knowledge']:
            return
    raise AssertionError(f'the learner did not reach the store within {timeout:g} s')


@pytest.fixture(scope='module')
def learned():
    """Acknowledged learned tasks of the default system: list of final statuses."""
    return []


def _kept(learned):
    """What the store keeps of ``learned``: the last acknowledged status of each goal (a
    revisit replaces the task of its goal)."""
    return {tuple(s['goal']): s for s in learned}


@pytest.fixture(scope='module')
def paced(domain, files):
    overrides = {'knowledge_store': {'database': ':memory:'},
                 'simulator': {**scenario_parameters('mild'), 'real_time': True},
                 'learner': {'queue_size': 1, 'trial_timeout': PACED_TRIAL_TIMEOUT}}
    system = System(CONFIG, overrides, namespace=PACED, log_dir=files / 'paced_logs').start()
    probe = Probe(PACED)
    try:
        probe.client.wait_for_system()
        _until_linked(probe, PACED_GOAL, [])
        yield system, probe
    finally:
        probe.close()
        system.stop()


# ------------------------------------------------------------ learning goals
@pytest.mark.slow
def test_goal_converges_with_the_measured_endpoint_within_tolerance(probe, learned):
    goal = [2.0, 1.5]
    status, trial_ids = probe.goal(goal)
    assert status['state'] == 'converged', status
    assert status['goal'] == goal and status['knowledge'] == []  # an empty store: cold
    assert status['trials'] == len(trial_ids) >= 1  # one feedforward per reported trial
    measured = task_point(probe.endpoints.messages[trial_ids[-1]], ('x', 'y'))
    error = np.linalg.norm(measured - goal)
    assert error < TOLERANCE
    assert status['endpoint_error'] == pytest.approx(error, rel=1e-6, abs=1e-12)
    assert _acknowledged(status)
    learned.append(status)


def test_second_visit_of_a_learned_goal_needs_one_trial(probe, learned):
    first = learned[0]
    status, trial_ids = probe.goal(first['goal'])
    assert status['state'] == 'converged'
    assert status['trials'] == len(trial_ids) == 1
    assert len(status['knowledge']) == 1  # the exact hit, nothing else
    assert status['model_iterations'] == 0  # the learned theta is replayed: no planning
    assert status['endpoint_error'] < TOLERANCE
    learned.append(status)


@pytest.mark.slow
def test_store_killed_with_sigkill_keeps_every_acknowledged_task(system, probe, learned):
    for goal in ([2.0, 1.0], [1.5, 1.2]):
        status, _ = probe.goal(goal)
        assert _acknowledged(status), status
        learned.append(status)
    system.kill('knowledge_store')  # right after the last acknowledgement
    system.start(['knowledge_store'])
    summary = probe.summary()
    assert summary['tasks'] == len(_kept(learned))
    for goal, status in _kept(learned).items():
        expected = status['theta']
        found = probe.client.query(goal, timeout=5.0)
        assert found is not None
        assert all(n['distance'] == 0.0 for n in found['neighbours'])
        theta = [found['theta'][k] for k in _theta_labels(len(expected))]
        np.testing.assert_allclose(theta, expected, rtol=1e-8, atol=1e-9)


def _theta_labels(dim):
    setup = paper_setup()
    size = dim // setup.robot.nq
    return [f'{joint}/{setup.structure.family}/{k}' for joint in setup.robot.joint_names
            for k in range(size)]


@pytest.mark.slow
def test_new_goal_near_learned_ones_needs_fewer_model_iterations_than_cold(system, probe,
                                                                           learned):
    near = [1.8, 1.3]
    system.stop(['knowledge_store'])
    cold, _ = probe.goal(near)  # the learner times out on its query: a cold start
    assert cold['state'] == 'converged' and cold['knowledge'] == []
    assert cold['stored'] == 'False'  # nobody acknowledged it
    system.start(['knowledge_store'])
    assert probe.summary()['tasks'] == len(_kept(learned))
    _until_linked(probe, learned[0]['goal'], learned)
    warm, trial_ids = probe.goal(near)
    assert warm['state'] == 'converged' and len(warm['knowledge']) >= 3
    assert warm['trials'] <= cold['trials']
    assert warm['model_iterations'] < cold['model_iterations']
    assert warm['cost'] == pytest.approx(cold['cost'], rel=1e-3)  # the same optimum
    learned.append(warm)


@pytest.mark.slow
def test_a_paused_store_means_stored_false_and_the_task_is_not_committed_later(system,
                                                                               probe):
    """SIGSTOP the store: the goal converges cold with ``stored: False``; after SIGCONT
    the store takes the request past its deadline and refuses it: nothing is committed."""
    before = probe.summary()['tasks']
    goal = [1.2, 1.8]
    store = system.processes['knowledge_store']
    store.send_signal(signal.SIGSTOP)
    try:
        status, _ = probe.goal(goal)
    finally:
        store.send_signal(signal.SIGCONT)
    assert status['state'] == 'converged' and status['stored'] == 'False'
    assert status['knowledge'] == []  # the query timed out too: a cold start
    probe.spin_until(lambda: False, 1.0)  # the store works off what queued meanwhile
    assert probe.summary()['tasks'] == before
    found = probe.client.query(goal)
    assert found is None or min(n['distance'] for n in found['neighbours']) > 0.0


# --------------------------------------------------------------- bad inputs
@pytest.mark.parametrize('goal, frame, reason', [
    ([float('nan'), 1.0], '', 'not finite'),
    ([10.0, 0.0], '', 'outside the reachable workspace'),
    ([1.5, 1.5], 'world', 'not the base frame'),
])
def test_bad_goal_is_rejected_and_the_learner_serves_the_next(probe, learned, goal, frame,
                                                              reason):
    status, trial_ids = probe.goal(goal, frame_id=frame)
    assert status['state'] == 'rejected' and reason in status['reason']
    assert trial_ids == []
    valid, _ = probe.goal(learned[0]['goal'])
    assert valid['state'] == 'converged'
    learned.append(valid)


def _malformed(kind):
    _, _, message = _theta0_feedforward()
    if kind == 'joint names':
        message.joint_names = ['a', 'b', 'c', 'd']
    elif kind == 'time order':
        first, second = message.points[3], message.points[4]
        first.time_from_start, second.time_from_start = (second.time_from_start,
                                                         first.time_from_start)
    elif kind == 'nan':
        message.points[10].positions[2] = float('nan')
    elif kind == 'velocities':
        for point in message.points:
            point.velocities = []
    elif kind == 'one point':
        message.points = message.points[:1]
    return message


@pytest.mark.parametrize('kind', ['joint names', 'time order', 'nan', 'velocities',
                                  'one point'])
def test_malformed_feedforward_is_rejected_and_a_valid_trial_served(system, probe, kind):
    trial_id, (text, values) = probe.trial(_malformed(kind))
    assert text == 'rejected' and values['trial_id'] == trial_id and values['reason']
    assert trial_id not in probe.endpoints.messages
    trial_id, (text, values) = probe.trial(_theta0_feedforward()[2])
    assert text == 'executed' and values['trial_id'] == trial_id
    assert probe.spin_until(lambda: trial_id in probe.endpoints.messages, 5.0)
    endpoint = task_point(probe.endpoints.messages[trial_id], ('x', 'y'))
    np.testing.assert_allclose(endpoint, THETA0_ENDPOINT, atol=5e-3)  # the paper's figure
    _, reference, _ = _theta0_feedforward()
    np.testing.assert_allclose(endpoint, planar_fk(reference.q[-1]), atol=1e-5)
    assert system.exited() == {}


# ------------------------------------------------------------- store files
def test_save_writes_a_snapshot_and_load_replaces_the_contents(probe, learned, files):
    snapshot = files / 'snapshot.db'
    success, message = probe.client.call('knowledge_store/save')
    assert success and str(snapshot) in message and f'{len(_kept(learned))} tasks' in message
    saved = KnowledgeStore(snapshot)
    assert sorted(t.goal.tolist() for t in saved.tasks()) == sorted(map(list, _kept(learned)))
    setup = paper_setup()
    theta = np.linspace(-1.0, 1.0, setup.structure.dim)
    saved.close()
    snapshot.unlink()
    other = KnowledgeStore(snapshot)
    other.add(LearnedTask(setup.knowledge_key, setup.structure, setup.q0, setup.qd0,
                          [0.5, 2.5], theta, 1.0, 3))
    other.close()
    success, message = probe.client.call('knowledge_store/load')
    assert success and message == (f'loaded 1 tasks of {setup.knowledge_key} from '
                                   f'{snapshot} (1 in the file)')
    assert probe.summary()['tasks'] == 1
    found = probe.client.query([1.0, 1.0])
    np.testing.assert_allclose([found['theta'][k] for k in _theta_labels(len(theta))], theta)
    snapshot.unlink()
    success, message = probe.client.call('knowledge_store/load')
    assert not success and 'no knowledge database' in message
    assert probe.summary()['tasks'] == 1


@pytest.mark.slow
def test_cli_learns_queries_and_summarizes_through_the_client(probe, capsys):
    """``paramlearn goal --wait --json`` (the action: a JSON line per trial, then the result),
    ``query`` and ``summary`` against the running system."""
    assert cli.main(['goal', '1.5', '1.2', '--wait', '--json',
                     '--timeout', str(GOAL_TIMEOUT)]) == 0
    out = capsys.readouterr().out
    feedback = [json.loads(line) for line in out[:out.rindex('{\n')].splitlines()]
    result = json.loads(out[out.rindex('{\n'):])
    assert result['state'] == 'converged' and result['stored'] is True
    assert [f['trial'] for f in feedback] == list(range(1, result['trials'] + 1))
    assert result['endpoint_error'] < TOLERANCE
    assert cli.main(['query', '1.5', '1.2']) == 0
    found = json.loads(capsys.readouterr().out)
    assert found['neighbours'][0]['distance'] == 0.0
    assert cli.main(['summary']) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary['tasks'] == probe.summary()['tasks'] >= 1
    assert cli.main(['query', '1.5', '1.2', '0.3']) == 2  # refused: off the task axes
    assert 'off the task axes' in capsys.readouterr().err


def _garbage(path):
    path.write_bytes(b'this is not an SQLite file\n' * 100)


def _foreign(path):
    connection = sqlite3.connect(path)
    connection.execute('CREATE TABLE tasks (id INTEGER PRIMARY KEY, name TEXT)')
    connection.execute("INSERT INTO tasks (name) VALUES ('somebody else')")
    connection.commit()
    connection.close()


@pytest.mark.slow
@pytest.mark.parametrize('make, reason', [(_garbage, 'not a usable SQLite database'),
                                          (_foreign, 'not a paramlearn knowledge database')])
def test_corrupt_or_foreign_database_stops_the_store_and_is_left_unchanged(domain, tmp_path,
                                                                           make, reason):
    database = tmp_path / 'knowledge.db'
    make(database)
    before = _sha256(database)
    store = System(CONFIG, {'knowledge_store': {'database': str(database)}},
                   log_dir=tmp_path / 'logs').start(['knowledge_store'])
    try:
        code = store.processes['knowledge_store'].wait(timeout=30)
    finally:
        store.stop()
    log = (tmp_path / 'logs' / 'knowledge_store.log').read_text()
    assert code != 0
    assert reason in log and str(database) in log
    assert _sha256(database) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['knowledge.db', 'logs']


# ------------------------------------------- a robot unlike its model, crashes
def test_second_visit_on_a_robot_unlike_the_model_needs_one_trial(paced):
    _, probe = paced
    status, trial_ids = probe.goal(PACED_GOAL)  # learned on this robot by the fixture
    assert status['state'] == 'converged' and len(status['knowledge']) >= 1
    assert status['trials'] == len(trial_ids) == 1
    assert status['endpoint_error'] < TOLERANCE


def test_queue_overflow_is_rejected_never_dropped(paced):
    _, probe = paced
    client = probe.client
    goals = [[2.0, 1.5], [2.0, 1.0], [1.5, 1.2], [1.0, 1.5], [1.5, 1.8], [1.7, 1.6]]
    ids = [client.send_goal(goal, wait=False) for goal in goals]
    final = {}

    def all_final():
        while client.statuses:
            status = client.statuses.pop(0)
            if status['state'] in ('converged', 'failed', 'rejected'):
                final[status['goal_id']] = status
        return set(ids) <= set(final)
    assert probe.spin_until(all_final, GOAL_TIMEOUT), 'a goal got no final status'
    rejected = [i for i in ids if final[i]['state'] == 'rejected']
    assert len(rejected) >= len(goals) - 2  # one in work, one waiting
    assert all('queue is full' in final[i]['reason'] for i in rejected)
    assert all(final[i]['state'] == 'converged' for i in ids if i not in rejected)


def test_simulator_killed_mid_goal_fails_then_the_next_goal_converges(paced):
    system, probe = paced
    first, _ = probe.goal([1.2, 1.6])
    assert first['state'] == 'converged'
    # The simulator is stopped (SIGSTOP) before the next goal: it cannot answer that goal's
    # first trial, which is surely in flight when the SIGKILL lands (on a loaded machine
    # the real-time replay of the last trial, 1 s, could end before the trial came).
    before = set(probe.feedforwards.messages)
    simulator = system.processes['simulator']
    simulator.send_signal(signal.SIGSTOP)
    try:
        goal_id = probe.client.send_goal([1.3, 1.7], wait=False)
        assert probe.spin_until(lambda: set(probe.feedforwards.messages) - before, 5.0)
        assert simulator.poll() is None and all(  # in flight: not answered
            probe.simulator.get(i) is None for i in set(probe.feedforwards.messages) - before)
    finally:
        system.kill('simulator')  # SIGKILL: a stopped process dies too
    killed = time.monotonic()
    status = _final(probe, goal_id, GOAL_TIMEOUT)
    assert status['state'] == 'failed' and 'simulator' in status['reason']
    assert time.monotonic() - killed < PACED_TRIAL_TIMEOUT + 3.0
    system.start(['simulator'])
    _wait_for_simulator(probe)
    status, trial_ids = probe.goal([1.3, 1.7])
    assert status['state'] == 'converged' and status['endpoint_error'] < TOLERANCE
    assert probe.spin_until(lambda: all(probe.simulator.get(i) for i in trial_ids), 5.0)
    assert all(probe.simulator.get(i)[0] == 'executed' for i in trial_ids)


def _final(probe, goal_id, timeout):
    final = {}

    def arrived():
        while probe.client.statuses:
            status = probe.client.statuses.pop(0)
            if status['goal_id'] == goal_id and status['state'] in ('converged', 'failed',
                                                                    'rejected'):
                final.update(status)
        return bool(final)
    assert probe.spin_until(arrived, timeout), f'goal {goal_id}: no final status'
    return final


def _wait_for_simulator(probe, timeout=20.0):
    """Until the restarted simulator executes a trial of ours."""
    deadline = time.monotonic() + timeout
    while True:
        message = _theta0_feedforward()[2]
        try:
            _, (text, _) = probe.trial(message, timeout=2.0)
            assert text == 'executed'
            # the replay of this trial takes T in real time: let it finish
            probe.spin_until(lambda: False, 1.2)
            return
        except AssertionError:
            if time.monotonic() > deadline:
                raise


# ------------------------------------------------- two stores, one database
@pytest.mark.slow
def test_two_stores_in_namespaces_on_one_database_count_their_own_key(domain, tmp_path):
    database = tmp_path / 'shared.db'
    setup = paper_setup()
    shared = KnowledgeStore(database)
    rng = np.random.default_rng(5)
    for robot, count in (('arm1', 3), ('arm2', 2)):
        for _ in range(count):
            shared.add(LearnedTask(f'{robot}|tip|x,y', setup.structure, setup.q0, setup.qd0,
                                   rng.uniform(0.5, 2.0, 2), rng.normal(size=setup.structure.dim),
                                   1.0, 1))
    shared.close()
    systems = [System(CONFIG, {'knowledge_store': {'database': str(database),
                                                   'robot_name': robot}},
                      namespace=f'/{robot}', log_dir=tmp_path / robot).start(['knowledge_store'])
               for robot in ('arm1', 'arm2')]
    try:
        for robot, count in (('arm1', 3), ('arm2', 2)):
            with LearnerClient(f'/{robot}', name='test_counts') as client:
                summary = _retry(client.summary)
                key = f'{robot}|tip|x,y'
                assert (summary['knowledge_key'], summary['tasks']) == (key, count)
                assert summary['tasks_in_database'] == 5
                assert [g['robot'] for g in summary['groups']] == [key]
                assert client.load() == (True, f'loaded {count} tasks of {key} from '
                                               f'{database} (5 in the file)')
                assert len(client.query([1.0, 1.0])['neighbours']) == count
    finally:
        for system in systems:
            system.stop()


def _retry(call, timeout=20.0):
    """``call()`` until the freshly started node answers."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return call()
        except RuntimeError:
            if time.monotonic() > deadline:
                raise
