"""``paramlearn bench ros --parts faults``: malformed inputs, killed nodes and a soak.

Runs ``paramlearn up`` as a user would (a child process that supervises the nodes) and:

- **malformed** — sends every malformed input kind on each input (feedforwards to the
  simulator, goals to the learner, tasks and queries to the store, and trial replies forged
  by another node during a goal); each must be refused (or ignored) with a reason, every node
  still be the process it was, and the database pass ``PRAGMA integrity_check``.
- **kills** — on a system whose simulator replays trials in real time (so that a trial is in
  flight), SIGKILLs each node once during a goal: the goal's final status and how long after
  the kill it came, how long until the node is back (its new endpoints matched, or the store
  answering), whether the next goal converges; the goals whose task the store acknowledged
  against the database rows (one per goal: a revisit replaces its task).
- **soak** — ``soak`` goals in a row; the resident memory (VmRSS) of each node after a
  warm-up and at the end.

Times in s unless named ``_ms``.
"""

import math
import os
import re
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import yaml
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from paramlearn_interfaces.srv import QueryKnowledge, StoreTask
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from . import faults_action, faults_storage
from ..core.structure.basis import Structure
from ..cli.client import LearnerClient
from ..cli.commands import process_memory_kb, wait_until
from ..nodes.ros_common import (TRIAL_REPLY_QOS, diagnostic, diagnostic_values,
                                joint_state_message, point_message, stamp_id, theta_labels,
                                trajectory_message)
from ..nodes.ros_messages import FINAL_STATES
from ..core.config import build_setup, config_path, node_parameters
from ..core.sim.simulation import reference_from_theta

CLI_PACKAGE = __package__.rpartition('.')[0] + '.cli'  # the command line, for -m

NODES = ('knowledge_store', 'simulator', 'learner')
PACED_TRIAL_TIMEOUT = 2.0  # [s] the learner's trial_timeout on the paced system
BACK_WITHIN = 5.0  # [s] target: a killed node serves again
REPLY_TIMEOUT = 10.0  # [s]
GOAL_TIMEOUT = 120.0  # [s]


# ------------------------------------------------------------------ the system
class _Quoting(yaml.SafeDumper):
    """Quotes every string: rcl's YAML reads a bare y as a boolean."""


_Quoting.add_representer(
    str, lambda dumper, text: dumper.represent_scalar('tag:yaml.org,2002:str', text, style="'"))


def paced_config(config, path):
    """``config`` with a simulator that replays each trial in real time and a learner whose
    trial_timeout is PACED_TRIAL_TIMEOUT, written to ``path``."""
    document = yaml.safe_load(config_path(config).read_text())
    document.setdefault('/**/simulator', {}).setdefault('ros__parameters', {})['real_time'] = True
    document.setdefault('/**/learner', {}).setdefault('ros__parameters', {})[
        'trial_timeout'] = PACED_TRIAL_TIMEOUT
    Path(path).write_text(yaml.dump(document, Dumper=_Quoting))
    return Path(path)


class Up:
    """``paramlearn up`` in a child process: its output lines and its nodes' pids."""

    def __init__(self, config, database, log_dir, timeout=60.0):
        self.process = subprocess.Popen(
            [sys.executable, '-m', f'{CLI_PACKAGE}.main', 'up', '--config', str(config),
             '--database', str(database), '--log-dir', str(log_dir)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines, self.pids, self.restarted = [], {}, {}
        threading.Thread(target=self._read, daemon=True).start()
        if not wait_until(lambda: len(self.pids) == len(NODES), timeout):
            self.stop()
            raise RuntimeError(f'paramlearn up did not start its nodes: {self.lines[-5:]}')
        self.first_pids = dict(self.pids)

    def _read(self):
        for line in self.process.stdout:
            self.lines.append(line)
            for node, pid in re.findall(r'(\w+) (?:restarted )?\(pid (\d+)\)', line):
                if node in self.pids and int(pid) != self.pids[node]:
                    self.restarted[node] = time.monotonic()
                self.pids[node] = int(pid)

    def alive(self):
        """{node: True if its current process runs}."""
        return {node: _running(pid) for node, pid in self.pids.items()}

    def stop(self):
        """SIGTERM to up; the seconds until up and every node are gone."""
        started = time.monotonic()
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(15.0)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        wait_until(lambda: not any(_running(pid) for pid in self.pids.values()), 10.0)
        for pid in self.pids.values():
            if _running(pid):
                os.kill(pid, signal.SIGKILL)
        return time.monotonic() - started


def _running(pid):
    try:
        os.kill(pid, 0)
        with open(f'/proc/{pid}/stat') as stream:
            return stream.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except (OSError, IndexError):
        return False


def _rss_kb(pid):
    try:
        return process_memory_kb(pid).get('VmRSS')
    except OSError:
        return None


def integrity(database):
    """``PRAGMA integrity_check`` of the store's file (read only) and its task rows."""
    with sqlite3.connect(f'file:{database}?mode=ro', uri=True) as connection:
        check = connection.execute('PRAGMA integrity_check').fetchone()[0]
        rows = connection.execute('SELECT COUNT(*) FROM tasks').fetchone()[0]
    return check, rows


class Watch:
    """A bench client (LearnerClient) that also sees feedforwards and simulator/status."""

    def __init__(self, name):
        self.client = LearnerClient(name=name)
        node = self.client.node
        self.feedforwards, self.simulator = {}, {}
        node.create_subscription(JointTrajectory, 'feedforward', self._on_feedforward, 50)
        node.create_subscription(DiagnosticArray, 'simulator/status',
                                 lambda m: self.simulator.update({stamp_id(m.header.stamp): m}),
                                 TRIAL_REPLY_QOS)
        self.feedforward_pub = node.create_publisher(JointTrajectory, 'feedforward', 10)
        self.store_client = node.create_client(StoreTask, 'knowledge_store/store')
        self.query_client = node.create_client(QueryKnowledge, 'knowledge_store/query')
        self.forge = None  # callable(feedforward) while replies are being forged

    def _on_feedforward(self, message):
        self.feedforwards[stamp_id(message.header.stamp)] = time.monotonic()
        if self.forge is not None:
            self.forge(message)

    def spin_until(self, predicate, timeout):
        return self.client.spin_until(predicate, timeout)

    def call(self, client, request, timeout=REPLY_TIMEOUT):
        if not self.spin_until(client.service_is_ready, timeout):
            return None
        future = client.call_async(request)
        return future.result() if self.spin_until(future.done, timeout) else None

    def final(self, goal_id, timeout):
        """The final learner/status of ``goal_id`` (dict) and when it came; (None, None)."""
        found = {}

        def arrived():
            for status in self.client.statuses:
                if status.get('goal_id') == goal_id and status.get('state') in FINAL_STATES:
                    found.setdefault('status', status)
                    found.setdefault('at', time.monotonic())
            return bool(found)
        self.spin_until(arrived, timeout)
        return found.get('status'), found.get('at')

    def endpoints(self, topic, node):
        """Endpoint ids of ``node``'s subscriptions to ``topic``."""
        return {bytes(e.endpoint_gid) for e in self.client.node.get_subscriptions_info_by_topic(
            self.client.node.resolve_topic_name(topic)) if e.node_name == node}

    def close(self):
        self.client.close()


# ------------------------------------------------------------- malformed kinds
def feedforward_kinds(setup):
    """(kind, JointTrajectory) pairs the simulator must reject."""
    reference = reference_from_theta(setup.problem([2.0, 1.5]),
                                     np.linspace(-1.0, 1.0, setup.structure.dim), 0.01)
    names = list(setup.robot.joint_names)

    def base(**changes):
        q, qd, qdd = (changes.get(k, getattr(reference, k)) for k in ('q', 'qd', 'qdd'))
        return trajectory_message(changes.get('names', names), changes.get('t', reference.t),
                                  q, qd, qdd, Time())

    def edited(edit):
        message = base()
        edit(message)
        return message

    def field(index, name, value):
        def edit(message):
            getattr(message.points[index], name)[0] = value
        return edit

    def resized(name, size):
        def edit(message):
            for point in message.points:
                setattr(point, name, [0.0] * size)
        return edit

    def swap(message):
        a, b = message.points[3], message.points[4]
        a.time_from_start, b.time_from_start = b.time_from_start, a.time_from_start

    def repeat(message):
        message.points[5].time_from_start = message.points[4].time_from_start

    def shift(message):
        for point in message.points:
            point.time_from_start.nanosec += 5_000_000

    outside = np.array(reference.q, copy=True)
    outside[0] = setup.robot.upper + 1.0
    n = len(names)
    kinds = [
        ('unknown joint names', base(names=[f'other{i}' for i in range(n)])),
        ('repeated joint', base(names=[names[0]] * n)),
        ('no points', edited(lambda m: setattr(m, 'points', []))),
        ('one point', edited(lambda m: setattr(m, 'points', m.points[:1]))),
        ('time order', edited(swap)),
        ('repeated time', edited(repeat)),
        ('first point not at 0', edited(shift)),
        ('longer than max_duration', base(t=reference.t * 100.0)),
        ('initial state outside the limits', base(q=outside)),
    ]
    for name in ('positions', 'velocities', 'accelerations'):
        kinds += [(f'{name}: nan', edited(field(10, name, math.nan))),
                  (f'{name}: inf', edited(field(10, name, math.inf))),
                  (f'{name}: empty', edited(resized(name, 0))),
                  (f'{name}: one too many', edited(resized(name, n + 1))),
                  (f'{name}: one too few', edited(resized(name, n - 1)))]
    return kinds


def goal_kinds(setup):
    """(kind, position [x, y, z], frame_id, stamp or None for a fresh one)."""
    inside = [1.5, 1.2, 0.0]
    axes = setup.robot.task_axes
    off_axis = [0.0 if a in axes else 0.5 for a in 'xyz']
    off_axis[{'x': 0, 'y': 1, 'z': 2}[axes[0]]] = 1.5
    return [('nan', [math.nan, 1.0, 0.0], '', None), ('inf', [math.inf, 1.0, 0.0], '', None),
            ('outside the reach', [50.0, 0.0, 0.0], '', None),
            ('another frame', inside, 'world', None),
            ('zero stamp (no id)', inside, '', Time()),
            ('off the task axes', off_axis, '', None)]


def task_kinds(setup):
    """(kind, StoreTask.Request) pairs the store must refuse, and one plausible request."""
    problem = setup.problem(np.zeros(len(setup.robot.task_axes)))
    theta = np.linspace(-1.0, 1.0, setup.structure.dim)
    endpoint = problem.endpoint(theta)
    cost = setup.criterion(problem).value(theta)

    def task(**changes):
        structure = changes.get('structure', setup.structure)
        request = StoreTask.Request()
        request.knowledge_key = changes.get('key', setup.knowledge_key)
        request.theta_names = changes.get('names',
                                          theta_labels(setup.robot.joint_names, structure))
        request.theta = [float(v) for v in changes.get('theta', theta)]
        request.goal = [float(v) for v in changes.get('goal', endpoint)]
        request.q0 = [float(v) for v in changes.get('q0', setup.q0)]
        request.qd0 = setup.qd0.tolist()
        request.final_time = float(setup.structure.T)
        request.cost = float(changes.get('cost', cost))
        request.trials = int(changes.get('trials', 2))
        request.compute_s = float(changes.get('compute_s', 0.1))
        return request
    big = Structure('laguerre', 1500, setup.structure.T, setup.robot.nq)
    kinds = [
        ('structure beyond max_structure_size', task(structure=big, theta=np.zeros(big.dim),
                                                     cost=0.0)),
        ('theta far from its goal', task(goal=endpoint + 1.0)),
        ('cost disagrees with theta', task(cost=cost * 0.1 + 0.5)),
        ('negative cost', task(cost=-1e9)),
        ('non-finite cost', task(cost=math.nan)),
        ('absurd theta', task(theta=np.full(setup.structure.dim, 1e300))),
        ('non-finite theta', task(theta=np.full(setup.structure.dim, math.nan))),
        ('goal far outside the reach', task(goal=np.full(len(endpoint), 1e308))),
        ('absurd trials', task(trials=4_000_000_000)),
        ('negative compute_s', task(compute_s=-1.0)),
        ('another knowledge key', task(key='other|tip|x,y')),
        ('another initial state', task(q0=setup.q0 + 0.1)),
        ('theta names and values differ', task(names=['joint1/monomial/0'])),
        ('goal of another dimension', task(goal=[1.0])),
    ]
    return kinds, task()


def query_kinds():
    return [('nan goal', [math.nan, 1.0, 0.0], ''), ('inf goal', [math.inf, 0.0, 0.0], ''),
            ('another frame', [1.0, 1.0, 0.0], 'world')]


# --------------------------------------------------------------------- malformed
def malformed(watch, setup, up, database):
    """Every malformed kind on every input; (kind, refused with a reason, reason) rows."""
    rows = []
    watch.spin_until(lambda: watch.feedforward_pub.get_subscription_count() > 0, REPLY_TIMEOUT)
    watch.spin_until(watch.client.takes_goals, REPLY_TIMEOUT)  # the learner's reader matched
    for kind, message in feedforward_kinds(setup):
        message.header.stamp = watch.client.ids.next()
        trial = stamp_id(message.header.stamp)
        watch.feedforward_pub.publish(message)
        answered = watch.spin_until(lambda: trial in watch.simulator, REPLY_TIMEOUT)
        status = watch.simulator.get(trial)
        text = status.status[0].message if answered and status.status else 'no answer'
        reason = diagnostic_values(status).get('reason', '') if answered else ''
        rows.append(_row('feedforward', kind, text == 'rejected' and bool(reason), reason))
    for kind, position, frame, stamp in goal_kinds(setup):
        stamp = stamp or watch.client.ids.next()
        watch.client.goal_pub.publish(point_message(position, frame, stamp))
        status, _ = watch.final(stamp_id(stamp), REPLY_TIMEOUT)
        rows.append(_row('goal', kind, bool(status) and status['state'] == 'rejected'
                         and bool(status.get('reason')), (status or {}).get('reason', '')))
    duplicate = watch.client.ids.next()  # a valid goal, then the same id again
    for _ in range(2):
        watch.client.goal_pub.publish(point_message([1.6, 1.3, 0.0], '', duplicate))
    first, _ = watch.final(stamp_id(duplicate), GOAL_TIMEOUT)
    again = [s for s in watch.client.statuses if s.get('goal_id') == stamp_id(duplicate)
             and s.get('state') == 'rejected']
    rows.append(_row('goal', 'duplicate id', bool(first) and bool(again),
                     again[0].get('reason', '') if again else ''))
    kinds, plausible = task_kinds(setup)
    for kind, request in kinds:
        response = watch.call(watch.store_client, request)
        rows.append(_row('knowledge_store/store', kind,
                         response is not None and not response.stored and bool(response.reason),
                         response.reason if response is not None else 'no answer'))
    for kind, position, frame in query_kinds():
        request = QueryKnowledge.Request()
        request.goal = point_message(position, frame, watch.client.ids.next())
        response = watch.call(watch.query_client, request)
        rows.append(_row('knowledge_store/query', kind,
                         response is not None and not response.success
                         and bool(response.reason),
                         response.reason if response is not None else 'no answer'))
    stored = watch.call(watch.store_client, plausible)
    forged = forged_replies(watch, setup)
    rows += forged['rows']
    check, task_rows = integrity(database)
    return {'rows': rows, 'refused': sum(r['refused'] for r in rows), 'kinds': len(rows),
            'plausible_task_stored': bool(stored and stored.stored),
            'forged_goal': forged['goal'], 'nodes_alive': up.alive(),
            'same_processes': up.pids == up.first_pids, 'integrity_check': check,
            'task_rows': task_rows}


def _row(channel, kind, refused, reason):
    return {'input': channel, 'kind': kind, 'refused': bool(refused), 'reason': reason}


def forged_replies(watch, setup, goal=(1.7, 1.4)):
    """A goal while this client answers every feedforward at once with forged replies (the
    exact goal as endpoint, zero joints, and a 'rejected' status): it must converge on the
    simulator's replies (endpoint error > 0) instead."""
    names = list(setup.robot.joint_names)
    zeros = np.zeros((2, len(names)))
    node = watch.client.node
    publishers = {topic: node.create_publisher(kind, topic, TRIAL_REPLY_QOS)  # as the simulator
                  for topic, kind in (('endpoint', PointStamped), ('trial_state', JointState),
                                      ('trial_record', JointTrajectory),
                                      ('simulator/status', DiagnosticArray))}
    forged = []

    def forge(message):
        stamp = message.header.stamp
        for topic, reply in (
                ('endpoint', point_message(goal, setup.base_frame, stamp)),
                ('trial_state', joint_state_message(names, zeros[0], zeros[0], zeros[0],
                                                    stamp)),
                ('trial_record', trajectory_message(names, [0.0, 1.0], zeros, zeros, zeros,
                                                    stamp, setup.base_frame, effort=zeros)),
                ('simulator/status', diagnostic('simulator', 'error', 'rejected',
                                                {'trial_id': stamp_id(stamp),
                                                 'reason': 'forged'}, stamp))):
            publishers[topic].publish(reply)
            forged.append(topic)
    watch.spin_until(lambda: all(p.get_subscription_count() for p in publishers.values()), 10.0)
    watch.forge = forge
    try:
        status = watch.client.send_goal(list(goal), timeout=GOAL_TIMEOUT)
    finally:
        watch.forge = None
        for publisher in publishers.values():
            node.destroy_publisher(publisher)
    error = float(status.get('endpoint_error', math.nan))
    ignored = status.get('state') == 'converged' and error > 0.0
    row = _row('trial replies', 'forged endpoint, trial_state, trial_record, simulator/status '
               'from another node', ignored and bool(forged),
               f'goal {status.get("state")} on the simulator\'s replies, endpoint error '
               f'{error:.3g} m; {len(forged)} forged replies ignored')
    return {'rows': [row], 'goal': {'state': status.get('state'), 'endpoint_error': error,
                                    'forged': len(forged)}}


# ------------------------------------------------------------------------ kills
def kills(watch, up, database, goal=(1.9, 1.2), next_goal=(1.8, 1.1)):
    """SIGKILL each node once during a goal; what became of the goal, the node, the next.
    The store keeps one task per goal (a revisit replaces it): the goals it acknowledged
    must each have their row."""
    acknowledged, rows = set(), []  # goals whose task the store acknowledged
    warm = watch.client.send_goal(list(goal), timeout=GOAL_TIMEOUT)
    if str(warm.get('stored')) == 'True':
        acknowledged.add(goal)
    for node in NODES:
        topic = {'learner': 'goal', 'simulator': 'feedforward'}.get(node)
        before = watch.endpoints(topic, node) if topic else set()
        sent = set(watch.feedforwards)
        goal_id = watch.client.send_goal(list(goal), wait=False)
        watch.spin_until(lambda: set(watch.feedforwards) - sent, REPLY_TIMEOUT)
        old = up.pids[node]
        os.kill(old, signal.SIGKILL)
        killed = time.monotonic()
        status, at = watch.final(goal_id, PACED_TRIAL_TIMEOUT + 10.0)
        if status and str(status.get('stored')) == 'True':
            acknowledged.add(goal)
        back = _back(watch, up, node, old, topic, before, killed)
        after = watch.client.send_goal(list(next_goal), timeout=GOAL_TIMEOUT)
        if str(after.get('stored')) == 'True':
            acknowledged.add(next_goal)
        rows.append({'node': node, 'goal_state': (status or {}).get('state'),
                     'goal_reason': (status or {}).get('reason', 'no final status'),
                     'final_after_kill_s': (at - killed) if at else None,
                     'back_after_s': back, 'next_goal_state': after.get('state'),
                     'next_goal_stored': str(after.get('stored')) == 'True'})
        next_goal = (next_goal[0] - 0.1, next_goal[1] + 0.05)
    check, task_rows = integrity(database)
    return {'kills': rows, 'trial_timeout_s': PACED_TRIAL_TIMEOUT,
            'acknowledged_tasks': len(acknowledged), 'task_rows': task_rows,
            'acknowledged_lost': max(0, len(acknowledged) - task_rows),
            'integrity_check': check, 'nodes_alive': up.alive()}


def _back(watch, up, node, old, topic, before, killed, timeout=30.0):
    """Seconds from the kill until the restarted ``node`` serves: its new subscription is on
    the graph (learner, simulator) or it answers a query (store); None if never."""
    def serving():
        if up.pids.get(node) == old or not _running(up.pids[node]):
            return False
        if topic is not None:
            return bool(watch.endpoints(topic, node) - before)
        request = QueryKnowledge.Request()
        request.goal = point_message([1.5, 1.5, 0.0], '', watch.client.ids.next())
        response = watch.call(watch.query_client, request, timeout=0.5)
        return response is not None and response.success
    return (time.monotonic() - killed) if watch.spin_until(serving, timeout) else None


# ------------------------------------------------------------------------- soak
def soak_goals(setup, count, seed=5):
    """``count`` distinct reachable goals: tips of random postures 0.8 .. 3.6 m out."""
    rng = np.random.default_rng(seed)
    robot = setup.robot
    lower, upper = np.maximum(robot.lower, -np.pi), np.minimum(robot.upper, np.pi)
    goals = []
    while len(goals) < count:
        tip = robot.fk(rng.uniform(lower, upper))
        if 0.8 < np.linalg.norm(tip) < 3.6:
            goals.append([round(float(v), 6) for v in tip])
    return goals


def soak(watch, up, setup, count, warm_up=None):
    """``count`` goals in a row; VmRSS of each node after a warm-up and at the end."""
    warm_up = warm_up or max(10, count // 20)
    states, started, baseline = {}, time.monotonic(), None
    for index, goal in enumerate(soak_goals(setup, count)):
        status = watch.client.send_goal(goal, timeout=GOAL_TIMEOUT)
        states[status.get('state')] = states.get(status.get('state'), 0) + 1
        watch.client.statuses.clear()
        watch.feedforwards.clear()
        watch.simulator.clear()
        if index + 1 == min(warm_up, count):
            baseline = {node: _rss_kb(pid) for node, pid in up.pids.items()}
    end = {node: _rss_kb(pid) for node, pid in up.pids.items()}
    growth = {node: (end[node] / baseline[node] - 1.0) if baseline and baseline.get(node)
              and end.get(node) else None for node in end}
    return {'goals': count, 'states': states, 'wall_s': time.monotonic() - started,
            'rss_after_warm_up_kB': baseline, 'rss_end_kB': end, 'rss_growth': growth,
            'warm_up_goals': min(warm_up, count), 'same_processes': up.pids == up.first_pids}


# --------------------------------------------------------------------------- run
def faults(config, soak_count, work, log_dir):
    """The three stages on two systems (paced for the kills); the report (dict)."""
    setup = build_setup(node_parameters(config, 'learner'))
    work = Path(work)
    report = {}
    database = work / 'faults.db'
    up = Up(config_path(config), database, Path(log_dir) / 'faults')
    try:
        watch = Watch('bench_faults')
        try:
            watch.client.wait_for_system(timeout=60.0)
            report['malformed'] = malformed(watch, setup, up, database)
            report['soak'] = soak(watch, up, setup, soak_count)
        finally:
            watch.close()
    finally:
        report['stop_s'] = up.stop()
    paced_database = work / 'faults_paced.db'
    paced = Up(paced_config(config, work / 'paced.yaml'), paced_database,
               Path(log_dir) / 'faults_paced')
    try:
        watch = Watch('bench_faults_kills')
        try:
            watch.client.wait_for_system(timeout=60.0)
            report['kills'] = kills(watch, paced, paced_database)
        finally:
            watch.close()
    finally:
        report['paced_stop_s'] = paced.stop()
    return report


def targets(report):
    """{name: {'measured', 'target', 'met'}} of the fault targets."""
    checks = {}
    if 'malformed' in report:
        m = report['malformed']
        checks['malformed_refused'] = (m['refused'], m['kinds'], m['refused'] == m['kinds'])
        checks['malformed_nodes_alive'] = (sum(m['nodes_alive'].values()), len(NODES),
                                           all(m['nodes_alive'].values())
                                           and m['same_processes'])
        checks['malformed_integrity_ok'] = (m['integrity_check'], 'ok',
                                            m['integrity_check'] == 'ok')
    if 'kills' in report:
        k = report['kills']
        limit = k['trial_timeout_s'] + 2.0
        for row in k['kills']:
            name = row['node']
            checks[f'kill_{name}_goal_final_s'] = (
                row['final_after_kill_s'], limit, row['final_after_kill_s'] is not None
                and row['final_after_kill_s'] <= limit
                and (row['goal_state'] == 'failed' or name == 'knowledge_store'))
            checks[f'kill_{name}_back_s'] = (row['back_after_s'], BACK_WITHIN,
                                             row['back_after_s'] is not None
                                             and row['back_after_s'] <= BACK_WITHIN)
            checks[f'kill_{name}_next_goal'] = (row['next_goal_state'], 'converged',
                                                row['next_goal_state'] == 'converged')
        checks['acknowledged_lost'] = (k['acknowledged_lost'], 0, k['acknowledged_lost'] == 0)
    if 'soak' in report:
        for node, growth in report['soak']['rss_growth'].items():
            checks[f'soak_rss_growth_{node}'] = (growth, 0.10, growth is not None
                                                 and growth < 0.10)
    return {name: {'measured': m, 'target': t, 'met': bool(ok)}
            for name, (m, t, ok) in checks.items()}


def print_summary(report):
    if 'malformed' in report:
        m = report['malformed']
        print(f'faults, malformed: {m["refused"]}/{m["kinds"]} kinds refused with a reason '
              f'(target all); nodes alive {m["nodes_alive"]}, same processes '
              f'{m["same_processes"]}; integrity_check {m["integrity_check"]}')
        for row in m['rows']:
            if not row['refused']:
                print(f'  NOT refused: {row["input"]} / {row["kind"]}: {row["reason"]!r}')
    if 'kills' in report:
        k = report['kills']
        for row in k['kills']:
            final = row['final_after_kill_s']
            back = row['back_after_s']
            wanted = 'final' if row['node'] == 'knowledge_store' else 'failed'
            print(f'faults, SIGKILL {row["node"]}: goal {row["goal_state"]} '
                  f'{"-" if final is None else f"{final:.2f}"} s after the kill (target '
                  f'{wanted} within {k["trial_timeout_s"] + 2:g} s) "{row["goal_reason"][:70]}"; '
                  f'back after {"-" if back is None else f"{back:.2f}"} s (target '
                  f'{BACK_WITHIN:g}); next goal {row["next_goal_state"]}')
        print(f'faults, acknowledged tasks {k["acknowledged_tasks"]}, rows {k["task_rows"]}, '
              f'lost {k["acknowledged_lost"]} (target 0); integrity_check '
              f'{k["integrity_check"]}')
    if 'soak' in report:
        s = report['soak']
        growth = {n: f'{100 * g:+.1f} %' if g is not None else '-'
                  for n, g in s['rss_growth'].items()}
        print(f'faults, soak: {s["goals"]} goals in {s["wall_s"]:.0f} s, states {s["states"]};'
              f' RSS growth after {s["warm_up_goals"]} goals {growth} (target < 10 %)')
    for name, check in targets(report).items():
        measured = check['measured']
        shown = f'{measured:.3g}' if isinstance(measured, float) else str(measured)
        print(f'  {name}: {shown} (target {check["target"]}) '
              f'{"met" if check["met"] else "MISSED"}')


faults, targets, print_summary = faults_storage.extend(faults, targets, print_summary)
faults, targets, print_summary = faults_action.extend(faults, targets, print_summary)
