"""``paramlearn bench ros``: latencies of the ROS system, against its targets (TARGETS).

Parts (``--parts``, all by default):

- ``round_trip`` — the trial round trip learner -> simulator -> learner: a client builds the
  feedforward of a theta as the learner does (knots every ``feedforward_period``), publishes
  it and waits for ``endpoint``, ``trial_state`` and ``trial_record``; also the simulator's
  real-time factor from ``simulator/status`` (``sim_s``). Once per engine of ``--engines``:
  ``pinocchio`` (the model as the true robot) and ``mujoco`` (the ``mujoco`` scenario of
  ``config/scenarios.yaml``), reported as ``round_trip`` and ``round_trip_mujoco``.
- ``goals`` — goals through the whole system (learner, store, simulator; optionally a
  mismatched ``--scenario`` so that goals need several trials): per trial the time from the
  learner's feedforward to its status for that trial, per goal the wall time.
- ``demo`` — ``paramlearn demo`` as a subprocess, start-up included.
- ``query`` — interpolation queries against a store of ``--store-size`` synthetic tasks
  (bulk-filled with :meth:`KnowledgeStore.add_many`), and the store's memory (RSS of the
  process, and the index size it reports), start-to-ready time and memory per task (RSS
  above an empty store's). ``--store-sizes`` runs it at each size (the targets are judged
  at the largest) and plots RSS, ready time and query latency against the size
  (``store_scaling.png`` under ``--plots``, default beside ``--json``).
- ``load`` — the system under load, with a cheap goal: the first Table 2 goal, learned once,
  so every later goal is a revisit of one trial. A burst of ``--burst`` goals on the topic
  at once, then ``--load-rate`` goals/s for ``--load-seconds`` (each goal must get exactly
  one final status: converged, or rejected when the queue is full), then as many queries/s
  on the query service for as long (latency; none may go unanswered).
- ``cli`` — :mod:`.cli_latency`: ``paramlearn goal X Y --wait``, ``paramlearn query X Y`` and
  ``paramlearn goal --help`` as new processes against a running system, ``--cli-runs`` each.
- ``faults`` — :mod:`.faults`: every malformed input kind refused with a reason, a
  soak of ``--soak`` goals (RSS growth of each node), SIGKILL of each node during a goal.

Times in ms unless named ``_s``.
"""

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from ..cli.client import LearnerClient
from . import cli_latency as bench_cli, faults as bench_faults
from ..cli.commands import System, process_memory_kb, scenario_parameters
from ..core.evaluation.paper_example import TABLE2_GOALS
from ..core.knowledge.store import KnowledgeStore
from ..core.knowledge.tasks import LearnedTask
from ..core.learning.planning import LinearEndpoint, ReducedProblem, random_final_joints
from ..nodes.ros_messages import FINAL_STATES
from ..nodes import cdr
from ..nodes.ros_common import (TRIAL_REPLY_QOS, TRIAL_REPLY_TOPICS, diagnostic_values,
                                message_from_bytes, record_from_bytes, stamp_id, trajectory_bytes)
from ..core.config import build_setup, node_parameters
from ..core.sim.simulation import reference_from_theta
from ..core.sim.true_robot import load_scenarios
from .engine import TARGET_RATIO as ENGINE_RATIO
from .engine import TRIALS as ENGINE_TRIALS
from .engine import engine_ratio
from .progress import Steps

CLI_PACKAGE = __package__.rpartition('.')[0] + '.cli'  # the command line, for -m

PARTS = ('round_trip', 'goals', 'demo', 'query', 'load', 'cli', 'faults')
ENGINES = {'pinocchio': '', 'mujoco': 'mujoco'}  # engine -> scenario of the round trip
TARGETS = {'round_trip_median_ms': 5.0, 'real_time_factor_median': 500.0,
           'round_trip_mujoco_median_ms': 5.0, 'real_time_factor_mujoco_median': 500.0,
           'trial_mujoco_over_rollout': ENGINE_RATIO, 'round_trip_mujoco_beyond_rollout_ms': 2.0,
           'demo_s': 60.0,
           'query_median_ms': 10.0, 'query_p99_ms': 2.0, 'store_rss_MiB': 300.0,
           'store_ready_s': 3.0,
           'burst_goals_without_one_final_status': 0, 'stream_goals_without_one_final_status': 0,
           'load_query_p99_ms': 5.0, 'load_queries_unanswered': 0,
           **{f'cli_{part}_{name}': value for part in bench_cli.COMMANDS
              for name, value in bench_cli.TARGETS.items()}}
# the round trip of a spatial arm (Panda, UR5): its own target, its real-time factor not judged
SPATIAL_ROUND_TRIP_MS = 10.0
REPLY_TIMEOUT = 10.0  # [s]


def add_arguments(parser):
    parser.add_argument('--json', required=True, help='write the report here')
    parser.add_argument('--config', default='planar4.yaml', help='params file (config/*.yaml)')
    parser.add_argument('--parts', default=','.join(PARTS),
                        help=f'comma-separated subset of {", ".join(PARTS)}')
    parser.add_argument('--trials', type=int, default=50, help='round trips measured')
    parser.add_argument('--engines', default=','.join(ENGINES),
                        help=f'comma-separated engines of the round trip ({", ".join(ENGINES)})')
    parser.add_argument('--cli-runs', type=int, default=10,
                        help='runs of each command of the cli part')
    parser.add_argument('--scenario', default='mild',
                        help="true-robot scenario of the goals part ('' for the model)")
    parser.add_argument('--store-size', type=int, default=100_000,
                        help='synthetic tasks in the store of the query part')
    parser.add_argument('--store-sizes',
                        help='comma-separated store sizes: the query part at each, and a plot')
    parser.add_argument('--plots', metavar='DIR',
                        help='write store_scaling.png here (default: beside --json)')
    parser.add_argument('--queries', type=int, default=200, help='queries measured')
    parser.add_argument('--work-dir', help='database, demo output and logs (default: temp)')
    parser.add_argument('--burst', type=int, default=1000, help='goals of the load burst')
    parser.add_argument('--load-rate', type=float, default=100.0,
                        help='goals/s and queries/s of the load part')
    parser.add_argument('--load-seconds', type=float, default=60.0,
                        help='duration of the goal stream and of the query stream [s]')
    parser.add_argument('--soak', type=int, default=2000,
                        help='goals in a row of the faults part (RSS growth of each node)')


def statistics(values):
    """median, p90, p99, mean, min, max and count of a list of numbers."""
    values = np.asarray(values, dtype=float)
    if values.size == 0:
        return {'count': 0}
    return {'median': float(np.median(values)), 'p90': float(np.percentile(values, 90)),
            'p99': float(np.percentile(values, 99)), 'mean': float(values.mean()),
            'min': float(values.min()), 'max': float(values.max()), 'count': int(values.size)}


class Arrivals:
    """Messages of several topics on a client, keyed by header stamp, with arrival times.

    ``topics`` maps a kind to (message type, topic); the simulator's reply topics are
    subscribed with its :data:`TRIAL_REPLY_QOS`, so a reply published before our side of
    the match completed still arrives.
    """

    def __init__(self, node, topics, raw=()):
        self.messages = {kind: {} for kind in topics}
        self.times = {kind: {} for kind in topics}
        self.subscriptions = [
            node.create_subscription(message_type, topic, self._receiver(kind, kind in raw),
                                     TRIAL_REPLY_QOS if topic in TRIAL_REPLY_TOPICS else 50,
                                     raw=kind in raw)
            for kind, (message_type, topic) in topics.items()]

    def heard(self):
        """Every topic has a matched publisher (discovery is complete for our side)."""
        return all(s.get_publisher_count() > 0 for s in self.subscriptions)

    def _receiver(self, kind, raw):
        """Kinds in ``raw`` arrive serialized (bytes), as the learner takes the replies."""
        def receive(message):
            if raw:
                sec, nanosec = cdr.header_stamp(message)
                key = stamp_id(Time(sec=sec, nanosec=nanosec))
            else:
                key = stamp_id(message.header.stamp)
            self.times[kind][key] = time.perf_counter()
            self.messages[kind][key] = message
        return receive

    def have(self, key, kinds):
        return all(key in self.messages[kind] for kind in kinds)

    def forget(self, key):
        for kind in self.messages:
            self.messages[kind].pop(key, None)
            self.times[kind].pop(key, None)


# ---------------------------------------------------------------- round trip
REPLIES = ('endpoint', 'state', 'record')


def _trial_topics():
    return {'endpoint': (PointStamped, 'endpoint'), 'state': (JointState, 'trial_state'),
            'record': (JointTrajectory, 'trial_record'),
            'status': (DiagnosticArray, 'simulator/status')}


def _parse_replies(arrivals, key, joint_names):
    """The trial record of the serialized replies of ``key``, with its state and endpoint
    read too (the learner's work on a trial's replies)."""
    message_from_bytes(arrivals.messages['state'][key], JointState)
    message_from_bytes(arrivals.messages['endpoint'][key], PointStamped)
    return record_from_bytes(arrivals.messages['record'][key], joint_names)


def round_trip(config, trials, log_dir, scenario='', warm_up=3):
    """Trial round trips against a simulator node (true robot: the named ``scenario``), as
    the learner runs them."""
    learner = node_parameters(config, 'learner')
    setup = build_setup(learner)
    period = float(learner.get('feedforward_period', 0.01))
    theta0 = np.asarray(learner.get('initial_theta', np.zeros(setup.structure.dim)), float)
    problem = setup.problem(setup.robot.fk(setup.q0))  # the goal plays no part in a trial
    rng = np.random.default_rng(0)
    system = System(config, {'simulator': scenario_parameters(scenario)},
                    log_dir=log_dir).start(['simulator'])
    rows = []
    try:
        with LearnerClient(name='bench_round_trip') as client:
            arrivals = Arrivals(client.node, _trial_topics(), raw=REPLIES)
            publisher = client.node.create_publisher(JointTrajectory, 'feedforward', 10)
            if not client.spin_until(
                    lambda: publisher.get_subscription_count() > 0 and arrivals.heard(), 60.0):
                raise RuntimeError('the simulator did not come up within 60 s')
            for index in range(warm_up + trials):
                theta = theta0 + 0.1 * rng.standard_normal(theta0.shape)
                started = time.perf_counter()
                reference = reference_from_theta(problem, theta, period)
                stamp = client.ids.next()
                message = trajectory_bytes(setup.robot.joint_names, reference.t,
                                           reference.q, reference.qd, reference.qdd, stamp)
                built = time.perf_counter()
                publisher.publish(message)
                key = stamp_id(stamp)
                if not client.spin_until(lambda: arrivals.have(key, REPLIES + ('status',)),
                                         REPLY_TIMEOUT):
                    raise RuntimeError(f'trial {key}: no reply within {REPLY_TIMEOUT:g} s')
                replied = max(arrivals.times[kind][key] for kind in REPLIES)
                parsing = time.perf_counter()  # the replies read as the learner reads them
                record = _parse_replies(arrivals, key, setup.robot.joint_names)
                parsed_s = time.perf_counter() - parsing
                status = diagnostic_values(arrivals.messages['status'][key])
                if index >= warm_up:
                    rows.append({'round_trip_ms': 1e3 * (replied - started + parsed_s),
                                 'build_ms': 1e3 * (built - started),
                                 'sim_s': float(status['sim_s']),
                                 'knots': len(reference.t),
                                 'record_points': len(record.t)})
                arrivals.forget(key)
    finally:
        system.stop()
    duration = setup.structure.T
    factors = [duration / r['sim_s'] for r in rows]
    side = {}
    if scenario and load_scenarios()[scenario].get('engine') == 'mujoco':
        side = {'beside_rollout': engine_ratio(config, scenario, min(trials, ENGINE_TRIALS))}
    return {**side, 'scenario': scenario or 'model', 'T_s': duration,
            'step_s': float(node_parameters(config, 'simulator').get('step', 0.001)),
            'feedforward_period_s': period, 'knots': rows[0]['knots'],
            'record_points': rows[0]['record_points'],
            'round_trip_ms': statistics([r['round_trip_ms'] for r in rows]),
            'build_ms': statistics([r['build_ms'] for r in rows]),
            'simulate_ms': statistics([1e3 * r['sim_s'] for r in rows]),
            'transport_ms': statistics([r['round_trip_ms'] - r['build_ms'] - 1e3 * r['sim_s']
                                        for r in rows]),
            'real_time_factor': statistics(factors)}


# --------------------------------------------------------------------- goals
def goals_end_to_end(config, scenario, goals, log_dir, timeout=120.0, settle=2.0):
    """The given goals through learner, store and simulator; per-trial and per-goal times."""
    overrides = {'simulator': scenario_parameters(scenario),
                 'knowledge_store': {'database': ':memory:'}}
    system = System(config, overrides, log_dir=log_dir).start()
    results = []
    try:
        with LearnerClient(name='bench_goals_end_to_end') as client:
            arrivals = Arrivals(client.node, {'feedforward': (JointTrajectory, 'feedforward')})
            client.wait_for_system(arrivals)
            client.spin_until(lambda: False, settle)  # discovery between the nodes
            for goal in goals:
                results.append(_timed_goal(client, arrivals, goal, timeout))
    finally:
        system.stop()
    latencies = [x for r in results for x in r.pop('trial_ms')]
    return {'scenario': scenario or 'model', 'goals': results,
            'trial_ms': statistics(latencies),
            'overhead_per_trial_ms': statistics(
                [1e3 * (r['wall_s'] - r['compute_s']) / r['trials'] for r in results
                 if r['trials']])}


def _timed_goal(client, arrivals, goal, timeout):
    before = set(arrivals.messages['feedforward'])
    trial_statuses = []

    def on_status(status):
        if status['state'] in ('learning', 'optimizing'):
            trial_statuses.append(time.perf_counter())
    started = time.perf_counter()
    status = client.send_goal(goal, timeout=timeout, on_status=on_status)
    wall = time.perf_counter() - started
    sent = [arrivals.times['feedforward'][k] for k in arrivals.messages['feedforward']
            if k not in before]
    trial_ms = ([1e3 * (s - f) for f, s in zip(sent, trial_statuses)]
                if len(sent) == len(trial_statuses) else [])
    for key in list(arrivals.messages['feedforward']):
        arrivals.forget(key)
    return {'goal': list(goal), 'state': status['state'], 'trials': status.get('trials', 0),
            'model_iterations': status.get('model_iterations'),
            'compute_s': float(status.get('compute_s', 0.0)), 'wall_s': wall,
            'cost': status.get('cost'), 'trial_ms': trial_ms}


# ---------------------------------------------------------------------- demo
def demo_wall_time(work_dir, timeout=300.0):
    """``paramlearn demo`` in a subprocess, start-up included [s]."""
    out = Path(work_dir) / 'demo'
    started = time.perf_counter()
    result = subprocess.run([sys.executable, '-m', f'{CLI_PACKAGE}.main', 'demo', '--out',
                             str(out)], capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - started
    reported = re.search(r'demo finished in ([0-9.]+) s', result.stdout)
    goals = []
    if (out / 'demo.json').is_file():
        goals = [{'goal': g['goal'], 'state': g['state'], 'trials': g.get('trials'),
                  'cost': g.get('cost')}
                 for g in json.loads((out / 'demo.json').read_text())['goals']]
    return {'wall_s': wall, 'returncode': result.returncode,
            'reported_s': float(reported.group(1)) if reported else None, 'goals': goals,
            'stderr_tail': result.stderr[-2000:] if result.returncode else ''}


# --------------------------------------------------------------------- query
def synthetic_tasks(setup, count, seed=0):
    """``count`` plausible learned tasks, generated one at a time: random final postures
    within the joint limits, their tip positions as goals, and for each the least-cost theta
    reaching that posture (the weighted minimum-norm solution of :class:`ReducedProblem`).
    ``trials`` is 0: they were computed, not learned."""
    problem = setup.problem(setup.robot.fk(setup.q0))
    criterion = setup.criterion(problem)
    reduced = ReducedProblem(problem, LinearEndpoint.nominal(problem),
                             criterion.quadratic_weight(np.zeros(setup.structure.dim)))
    for q_final in random_final_joints(problem, count, seed):
        theta = reduced.theta(q_final)
        yield LearnedTask(setup.knowledge_key, setup.structure, setup.q0, setup.qd0,
                          setup.robot.fk(q_final), theta, criterion.value(theta), 0)


def query_latency(config, store_size, queries, work_dir, log_dir, seed=1):
    """Query round trips against a knowledge_store node holding ``store_size`` tasks (0: an
    empty store, its memory and start-up only)."""
    setup = build_setup(node_parameters(config, 'knowledge_store'))
    database = Path(work_dir) / f'store_{store_size}.db'
    for stale in database.parent.glob(database.name + '*'):
        stale.unlink()
    goals = []

    def kept(tasks):
        for task in tasks:
            goals.append(task.goal)
            yield task
    store = KnowledgeStore(database)
    started = time.perf_counter()
    if store_size:
        store.add_many(kept(synthetic_tasks(setup, store_size, seed)))
    fill_s = time.perf_counter() - started  # generation included
    store.close()
    rng = np.random.default_rng(seed)
    asked = (np.array(goals)[rng.integers(0, len(goals), queries)] + 0.01 * rng.standard_normal(
        (queries, len(setup.robot.task_axes)))) if goals else []
    goals.clear()
    system = System(config, {'knowledge_store': {'database': str(database)}},
                    log_dir=log_dir)
    started = time.perf_counter()
    system.start(['knowledge_store'])
    latencies = []
    try:
        with LearnerClient(name='bench_query') as client:
            client.wait_for_system(timeout=120.0, topics=(), learner=False)
            ready_s = time.perf_counter() - started
            success, message = client.call('knowledge_store/summary', timeout=30.0)
            summary = json.loads(message)
            if len(asked):
                _first_answer(client, asked[0])
            for goal in asked:
                started = time.perf_counter()
                found = client.query(goal, timeout=REPLY_TIMEOUT)
                latencies.append(1e3 * (time.perf_counter() - started))
                if found is None:
                    raise RuntimeError('the store answered no knowledge')
            memory = process_memory_kb(system.processes['knowledge_store'].pid)
    finally:
        system.stop()
    return {'tasks': summary['tasks'], 'index_bytes': summary['index_bytes'],
            'database_bytes': database.stat().st_size, 'rss_kB': memory.get('VmRSS'),
            'peak_rss_kB': memory.get('VmHWM'), 'fill_s': fill_s,
            'start_to_ready_s': ready_s, 'query_ms': statistics(latencies)}


def store_scaling(config, sizes, queries, work_dir, log_dir):
    """The query part at each of ``sizes``, and an empty store: memory per task is the RSS
    above the empty store's, per task [bytes]."""
    empty = query_latency(config, 0, 0, work_dir, log_dir / 'empty')
    runs = []
    for size in sizes:
        _progress(f'queries against {size} tasks')
        run = query_latency(config, size, queries, work_dir, log_dir / str(size))
        run['memory_per_task_B'] = 1024 * (run['rss_kB'] - empty['rss_kB']) / run['tasks']
        run['index_bytes_per_task'] = run['index_bytes'] / run['tasks']
        runs.append(run)
    return {'empty': empty, 'sizes': runs}


def plot_store_scaling(scaling, path):
    """RSS, start-to-ready time and query latency of the store against its size, with the
    targets (TARGETS) as dashed lines; a PNG at ``path``."""
    from matplotlib.figure import Figure  # only the plot needs matplotlib
    runs = scaling['sizes']
    tasks = [r['tasks'] for r in runs]
    figure = Figure(figsize=(12, 3.6))
    rss, ready, query = figure.subplots(1, 3)
    rss.plot(tasks, [r['rss_kB'] / 1024 for r in runs], 'o-', label='RSS')
    rss.plot(tasks, [r['index_bytes'] / 2 ** 20 for r in runs], 's-', label='index arrays')
    rss.axhline(scaling['empty']['rss_kB'] / 1024, color='grey', lw=0.8, label='empty store')
    rss.axhline(TARGETS['store_rss_MiB'], color='red', ls='--', label='target')
    rss.set_ylabel('memory [MiB]')
    ready.plot(tasks, [r['start_to_ready_s'] for r in runs], 'o-', label='start to ready')
    ready.axhline(TARGETS['store_ready_s'], color='red', ls='--', label='target')
    ready.set_ylabel('time [s]')
    query.plot(tasks, [r['query_ms']['median'] for r in runs], 'o-', label='median')
    query.plot(tasks, [r['query_ms']['p99'] for r in runs], 's-', label='p99')
    query.axhline(TARGETS['query_p99_ms'], color='red', ls='--', label='p99 target')
    query.set_ylabel('query round trip [ms]')
    for axes in (rss, ready, query):
        axes.set_xscale('log')
        axes.set_xlabel('tasks in the store')
        axes.set_ylim(bottom=0)
        axes.grid(True, alpha=0.3)
        axes.legend(fontsize=8)
    figure.suptitle('knowledge_store against its size (bench ros --store-sizes)')
    figure.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path


def _first_answer(client, goal, timeout=30.0):
    """Query until the store answers: its replies reach us once discovery is complete."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return client.query(goal, timeout=2.0)
        except RuntimeError:
            if time.monotonic() > deadline:
                raise


# ----------------------------------------------------------------------- load
def load(config, burst, rate, seconds, log_dir, goal=TABLE2_GOALS[0], seed=2):
    """Goals and queries under load (the module docstring); times in ms."""
    with System(config, {'knowledge_store': {'database': ':memory:'}}, log_dir=log_dir), \
            LearnerClient(name='bench_load') as client:
        client.wait_for_system(timeout=120.0)
        first = client.send_goal(goal, timeout=120.0)
        if first.get('state') != 'converged':
            raise RuntimeError(f'the load goal {goal} did not converge: {first}')
        report = {'goal': list(goal), 'first_trials': first['trials']}
        started = time.perf_counter()
        ids = [client.send_goal(goal, wait=False) for _ in range(burst)]
        report['burst'] = _finals(client, ids, started, 60.0 + burst * 0.1)
        started = time.perf_counter()
        ids = []
        for k in range(int(rate * seconds)):
            client.spin_until(lambda: time.perf_counter() >= started + k / rate, 1.0)
            ids.append(client.send_goal(goal, wait=False))
        report['stream'] = _finals(client, ids, started, 60.0 + seconds)
        report['stream']['rate_per_s'] = rate
        report['queries'] = _query_stream(client, goal, rate, seconds, seed)
    return report


def _finals(client, ids, started, timeout):
    """Final statuses of ``ids``: counts by state, goals without exactly one, wall time."""
    wanted, finals = set(ids), {}

    def arrived():
        while client.statuses:
            status = client.statuses.pop(0)
            if status.get('goal_id') in wanted and status.get('state') in FINAL_STATES:
                finals.setdefault(status['goal_id'], []).append(status['state'])
        return len(finals) == len(wanted)
    client.spin_until(arrived, timeout)
    client.spin_until(lambda: arrived() and False, 1.0)  # late duplicates would show here
    states = [s for found in finals.values() for s in found]
    return {'goals': len(ids), 'states': {s: states.count(s) for s in sorted(set(states))},
            'without_one_final_status': sum(len(finals.get(i, [])) != 1 for i in wanted),
            'wall_s': time.perf_counter() - started}


def _query_stream(client, goal, rate, seconds, seed):
    """``rate`` queries/s near ``goal`` for ``seconds``: latency and unanswered calls."""
    rng = np.random.default_rng(seed)
    latencies, unanswered = [], 0
    started = time.perf_counter()
    for k in range(int(rate * seconds)):
        client.spin_until(lambda: time.perf_counter() >= started + k / rate, 1.0)
        asked = np.asarray(goal) + 0.01 * rng.standard_normal(len(goal))
        sent = time.perf_counter()
        try:
            client.query(asked, timeout=REPLY_TIMEOUT)
        except RuntimeError:
            unanswered += 1
            continue
        latencies.append(1e3 * (time.perf_counter() - sent))
    return {'queries': int(rate * seconds), 'unanswered': unanswered,
            'latency_ms': statistics(latencies),
            'p99_ms': float(np.percentile(latencies, 99)) if latencies else float('nan')}


# ----------------------------------------------------------------------- run
def _targets(report):
    checks, targets = {}, dict(TARGETS)
    planar = report.get('robot_name') == 'planar4'
    for engine in ENGINES:
        part = _round_trip_part(engine)
        if part not in report:
            continue
        suffix = '' if engine == 'pinocchio' else f'_{engine}'
        name = f'round_trip{suffix}_median_ms'
        checks[name] = report[part]['round_trip_ms']['median']
        side = report[part].get('beside_rollout')
        if side:  # the engine in-process, and the node's round trip, beside mujoco.rollout
            checks[f'trial{suffix}_over_rollout'] = side['ratio']
            checks[f'round_trip{suffix}_beyond_rollout_ms'] = \
                checks[name] - side['rollout_ms']
        if not planar:
            targets[name] = SPATIAL_ROUND_TRIP_MS
        else:
            checks[f'real_time_factor{suffix}_median'] = \
                report[part]['real_time_factor']['median']
    if 'demo' in report:
        checks['demo_s'] = report['demo']['wall_s']
    if 'query' in report:
        query = report['query']
        checks['query_median_ms'] = query['query_ms']['median']
        checks['query_p99_ms'] = query['query_ms']['p99']
        checks['store_rss_MiB'] = query['rss_kB'] / 1024
        checks['store_ready_s'] = query['start_to_ready_s']
    if 'load' in report:
        load_report = report['load']
        checks['burst_goals_without_one_final_status'] = \
            load_report['burst']['without_one_final_status']
        checks['stream_goals_without_one_final_status'] = \
            load_report['stream']['without_one_final_status']
        checks['load_query_p99_ms'] = load_report['queries']['p99_ms']
        checks['load_queries_unanswered'] = load_report['queries']['unanswered']
    if 'cli' in report:
        for part in bench_cli.COMMANDS:
            for name in bench_cli.TARGETS:
                checks[f'cli_{part}_{name}'] = report['cli'][part][name]
    return {name: {'measured': value, 'target': targets[name],
                   'met': bool(value >= targets[name] if name.startswith('real_time')
                               else value <= targets[name])}
            for name, value in checks.items()}


def _round_trip_part(engine):
    return 'round_trip' if engine == 'pinocchio' else f'round_trip_{engine}'


def run(args):
    parts = [p for p in args.parts.split(',') if p]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        raise ValueError(f'unknown parts {unknown}; choose from {PARTS}')
    if args.trials < 1 or args.queries < 1 or args.store_size < 1 or args.burst < 1:
        raise ValueError('--trials, --queries, --store-size and --burst must be >= 1')
    engines = [e for e in args.engines.split(',') if e]
    if not engines or set(engines) - set(ENGINES):
        raise ValueError(f'--engines must name some of {", ".join(ENGINES)}')
    if args.cli_runs < 1:
        raise ValueError('--cli-runs must be >= 1')
    sizes = [int(size) for size in args.store_sizes.split(',')] if args.store_sizes else []
    if any(size < 1 for size in sizes):
        raise ValueError('--store-sizes must be positive')
    if not (args.load_rate > 0 and args.load_seconds > 0):
        raise ValueError('--load-rate and --load-seconds must be positive')
    steps = Steps(len(engines) * ('round_trip' in parts) + sum(
        part in parts for part in ('goals', 'demo', 'query', 'load', 'cli', 'faults')),
        'bench ros')
    with tempfile.TemporaryDirectory(prefix='paramlearn-bench-ros-') as temporary:
        work = Path(args.work_dir or temporary)
        work.mkdir(parents=True, exist_ok=True)
        logs = work / 'logs'
        report = {'config': args.config, 'cpus': os.cpu_count(),
                  'robot_name': node_parameters(args.config, 'simulator').get('robot_name'),
                  'load_average_before': os.getloadavg()}  # shared machines: read with these
        for engine in engines if 'round_trip' in parts else ():
            _progress(f'trial round trips ({engine})', steps)
            part = _round_trip_part(engine)
            report[part] = round_trip(args.config, args.trials, logs / part, ENGINES[engine])
        if 'goals' in parts:
            _progress(f'goals end to end ({args.scenario or "model"})', steps)
            report['goals'] = goals_end_to_end(args.config, args.scenario, TABLE2_GOALS,
                                               logs / 'goals')
        if 'demo' in parts:
            _progress('paramlearn demo', steps)
            report['demo'] = demo_wall_time(work)
        if 'query' in parts and sizes:
            steps.begin(f'store scaling: queries against {sizes} tasks')
            report['store_scaling'] = store_scaling(args.config, sorted(sizes), args.queries,
                                                    work, logs / 'query')
            report['query'] = report['store_scaling']['sizes'][-1]
            plot = Path(args.plots or Path(args.json).parent) / 'store_scaling.png'
            report['store_scaling']['plot'] = str(plot_store_scaling(report['store_scaling'],
                                                                     plot))
        elif 'query' in parts:
            _progress(f'queries against {args.store_size} tasks', steps)
            report['query'] = query_latency(args.config, args.store_size, args.queries, work,
                                            logs / 'query')
        if 'load' in parts:
            _progress(f'load: a burst of {args.burst} goals, {args.load_rate:g} goals/s and '
                      f'queries/s for {args.load_seconds:g} s each', steps)
            report['load'] = load(args.config, args.burst, args.load_rate, args.load_seconds,
                                  logs / 'load')
        if 'cli' in parts:
            _progress(f'command line: {args.cli_runs} runs of goal --wait, query and --help',
                      steps)
            report['cli'] = bench_cli.measure(args.config, runs=args.cli_runs,
                                              log_dir=logs / 'cli')
        if 'faults' in parts:
            _progress(f'faults: malformed inputs, a soak of {args.soak} goals, SIGKILL of '
                      'each node during a goal', steps)
            report['faults'] = bench_faults.faults(args.config, args.soak, work, logs)
            report['faults']['targets'] = bench_faults.targets(report['faults'])
    steps.close()
    report['load_average_after'] = os.getloadavg()
    report['targets'] = _targets(report)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=2))
    _print_summary(report)
    return 0


def _progress(text, steps=None):
    print(f'bench ros: {text}', flush=True)
    if steps is not None:
        steps.begin(text)


def _print_summary(report):
    for part in map(_round_trip_part, ENGINES):
        if part not in report:
            continue
        r = report[part]
        print(f'trial round trip ({r["scenario"]}): median {r["round_trip_ms"]["median"]:.1f} ms, '
              f'p90 {r["round_trip_ms"]["p90"]:.1f} ms (build {r["build_ms"]["median"]:.1f}, '
              f'simulate {r["simulate_ms"]["median"]:.1f}, transport '
              f'{r["transport_ms"]["median"]:.1f}); simulator '
              f'{r["real_time_factor"]["median"]:.0f}x real time '
              f'(min {r["real_time_factor"]["min"]:.0f}x)')
    if 'goals' in report:
        g = report['goals']
        print(f'goals ({g["scenario"]}): trial through the learner median '
              f'{g["trial_ms"].get("median", float("nan")):.1f} ms; trials '
              f'{[x["trials"] for x in g["goals"]]}')
    if 'demo' in report:
        print(f'paramlearn demo: {report["demo"]["wall_s"]:.1f} s '
              f'(exit {report["demo"]["returncode"]})')
    if 'store_scaling' in report:
        empty = report['store_scaling']['empty']
        print(f'empty store: RSS {empty["rss_kB"] / 1024:.0f} MiB, ready in '
              f'{empty["start_to_ready_s"]:.2f} s')
        for q in report['store_scaling']['sizes']:
            _print_query(q)
            print(f'  memory per task {q["memory_per_task_B"]:.0f} B above the empty store '
                  f'(index arrays {q["index_bytes_per_task"]:.0f} B)')
        print(f'plot: {report["store_scaling"]["plot"]}')
    elif 'query' in report:
        _print_query(report['query'])
    if 'load' in report:
        r = report['load']
        for name in ('burst', 'stream'):
            print(f'load {name}: {r[name]["goals"]} goals -> final states {r[name]["states"]}, '
                  f'{r[name]["without_one_final_status"]} without exactly one (target 0), '
                  f'{r[name]["wall_s"]:.1f} s')
        q = r['queries']
        print(f'load queries: {q["queries"]} at {r["stream"]["rate_per_s"]:g}/s, p99 '
              f'{q["p99_ms"]:.2f} ms (target < 5), median {q["latency_ms"].get("median", 0):.2f}'
              f' ms, {q["unanswered"]} unanswered (target 0)')
    if 'cli' in report:
        for part in ('goal_wait', 'query', 'help'):
            r = report['cli'][part]
            print(f'paramlearn {part}: median {r["median_s"]:.3f} s, min {r["min_s"]:.3f}, '
                  f'max {r["max_s"]:.3f} over {len(r["runs"])} runs')
    if 'faults' in report:
        bench_faults.print_summary(report['faults'])
    _print_targets(report)


def _print_query(q):
    print(f'query against {q["tasks"]} tasks: median {q["query_ms"]["median"]:.2f} ms, '
          f'p99 {q["query_ms"]["p99"]:.2f} ms; store RSS {q["rss_kB"] / 1024:.0f} MiB '
          f'(peak {q["peak_rss_kB"] / 1024:.0f}), index {q["index_bytes"] / 2 ** 20:.1f} MiB, '
          f'ready in {q["start_to_ready_s"]:.2f} s (filled in {q["fill_s"]:.0f} s)')


def _print_targets(report):
    print(f'load average (1, 5, 15 min) before {report["load_average_before"]}, after '
          f'{report["load_average_after"]} on {report["cpus"]} CPUs')
    for name, check in report['targets'].items():
        print(f'  {name}: {check["measured"]:.3g} (target {check["target"]:g}) '
              f'{"met" if check["met"] else "MISSED"}')
