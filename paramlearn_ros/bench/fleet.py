"""``paramlearn bench fleet --robots N --goals M``: robots of one kind sharing one PostgreSQL
knowledge store, each with its own simulator, learner (with an outbox) and store node.

A throwaway PostgreSQL cluster (:mod:`.pgcluster`) is the shared database; robot k runs
under the namespace ``/robot<k>``. Phases:

1. ``cold``: robot 0 learns M goals (random in a band of the workspace), one at a time.
2. ``carry_over``: every other robot (robot 0 itself when N is 1) learns M new goals, each
   within ``--near`` of one robot 0 learned, all robots at once: trials per goal (the
   carry-over across robots of one kind: the target is a median <= 1.5 on ``mild``) and
   the fleet's goals per second.
3. ``queries``: query latency of the shared store, in process (PostgresKnowledgeStore) and
   through robot 1's store node over ROS.
4. ``outage`` (``--outage-s`` > 0): all robots learn M more goals while the database is
   stopped after ``--outage-after`` s and started again ``--outage-s`` later; the outboxes
   keep what the stores could not take. At the end every task acknowledged (a status
   with ``stored: True``) must be a row of the database, once: lost and duplicated count.
   ``--outage-goals`` sets this phase's goals per robot (default ``--goals``).

With ``--store-size`` N > 0, first the PostgreSQL backend at N synthetic tasks (bench
ros's), in a database of its own in the cluster (the fleet's knowledge is not touched) or
on ``--store-url`` (a database of yours: its tasks and N more): the fill, the index load of
a store opened in process and its queries, and a store node's start to ready and query
round trips over ROS, against the targets (ready <= 3 s, p99 <= 2 ms), and the lag of
another store's write: ``--lag-writes`` tasks at new goals, each added by a second store in
process, then queried until the answer holds it, in process and through the node
(``notify_lag_ms``: from the write's acknowledgement to the answer holding it; the phase
adds these tasks to the database). ``--robots 0`` runs that phase only.

Planar configurations (two task axes) only. Writes a JSON report.
"""

import json
import math
import sqlite3
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psycopg
from diagnostic_msgs.msg import DiagnosticArray

from .pgcluster import ThrowawayCluster
from .ros import REPLY_TIMEOUT, _first_answer, statistics, synthetic_tasks
from ..cli.client import LearnerClient
from ..cli.commands import System, process_memory_kb, scenario_parameters
from ..core.config import build_setup, config_path, node_parameters
from ..core.knowledge.postgres import PostgresKnowledgeStore, shown_url
from ..nodes.ros_messages import FINAL_STATES, STATUS_QOS, status_fields

RADII = (1.5, 3.0)  # [m] goals lie this far from the base (planar4 reaches 4.07 m) ...
BEARING = 0.8  # [rad] ... within this of the x axis: a band the arm reaches comfortably
SPIN_S = 0.02  # [s] each client is spun this long per round of the scheduler
DELIVERY_TIMEOUT_S = 120.0  # [s] after the last goal, outboxes must be empty within this
STORE_TARGETS = {'ready_s': 3.0, 'query_p99_ms': 2.0}  # the PostgreSQL backend at 1M tasks
STORE_DATABASE = 'store_scale'  # the store phase's database in the cluster
QUERY_NOISE_M = 0.01  # [m] queried goals lie about this far from stored ones (as bench ros)
LAG_TIMEOUT_S = 10.0  # [s] a write not answered within this fails the store phase


def add_arguments(parser):
    parser.add_argument('--robots', type=int, default=2,
                        help='robots in the fleet (0: the store phase only)')
    parser.add_argument('--goals', type=int, default=5, help='goals per robot and phase')
    parser.add_argument('--outage-goals', type=int,
                        help='goals per robot in the outage phase (default: --goals)')
    parser.add_argument('--store-size', type=int, default=0,
                        help='synthetic tasks of the store phase (0: no store phase)')
    parser.add_argument('--store-url',
                        help='the store phase on this PostgreSQL database instead of one in '
                             'the throwaway cluster (its tasks, plus --store-size more)')
    parser.add_argument('--config', default='planar4.yaml', help='params file (config/*.yaml)')
    parser.add_argument('--scenario', default='mild', help='true robot (config/scenarios.yaml)')
    parser.add_argument('--near', type=float, default=0.02,
                        help="carry-over goals lie this far from robot 0's [m]")
    parser.add_argument('--outage-s', type=float, default=10.0,
                        help='the database is stopped this long in the outage phase (0: none)')
    parser.add_argument('--outage-after', type=float, default=3.0,
                        help='the outage starts this long into its phase [s]')
    parser.add_argument('--queries', type=int, default=500, help='queries per latency series')
    parser.add_argument('--lag-writes', type=int, default=50,
                        help="store phase: another store's writes whose lag is measured")
    parser.add_argument('--timeout', type=float, default=180.0, help='per goal [s]')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--json', required=True, help='write the report here')
    parser.add_argument('--log-dir', help='node output goes here (default: a temporary one)')


def band_goals(rng, count):
    """``count`` goals in the workspace band [m]."""
    r = rng.uniform(*RADII, count)
    phi = rng.uniform(-BEARING, BEARING, count)
    return np.column_stack([r * np.cos(phi), r * np.sin(phi)])


def near_goals(rng, goals, distance):
    """One goal ``distance`` [m] from each of ``goals``, in a random direction."""
    phi = rng.uniform(0, 2 * math.pi, len(goals))
    return np.asarray(goals) + distance * np.column_stack([np.cos(phi), np.sin(phi)])


class Robot:
    """One robot's system (simulator, learner with an outbox, store node on the shared
    database) and a client that records every learner/status by goal id."""

    def __init__(self, k, config, scenario, url, work):
        self.name = f'/robot{k}'
        self.outbox = work / f'robot{k}_outbox.db'
        overrides = {'simulator': dict(scenario),
                     'knowledge_store': {'database': url, 'goal_radius': 0.0},
                     'learner': {'outbox_file': str(self.outbox)}}
        self.system = System(config, overrides, namespace=self.name,
                             log_dir=work / f'robot{k}')
        self.client = None
        self.statuses = {}  # goal id -> [status, ...] in arrival order
        self.lock = threading.Lock()

    def start(self):
        self.system.start()
        return self

    def connect(self, timeout):
        self.client = LearnerClient(self.name, name='bench_fleet')
        self.client.node.create_subscription(DiagnosticArray, 'learner/status', self._on_status,
                                             STATUS_QOS)
        self.client.wait_for_system(timeout=timeout)

    def _on_status(self, message):
        status = status_fields(message)
        with self.lock:
            self.statuses.setdefault(status.get('goal_id'), []).append(status)

    def final(self, goal_id):
        for status in self.statuses.get(goal_id, []):
            if status.get('state') in FINAL_STATES:
                return status
        return None

    def stored(self, goal_id):
        """The last word on ``goal_id``'s task: 'True', 'False', 'pending' or None."""
        finals = [s for s in self.statuses.get(goal_id, []) if s.get('state') == 'converged']
        return str(finals[-1].get('stored')) if finals else None

    def close(self):
        if self.client is not None:
            self.client.close()
        self.system.stop()


def learn_all(robots, plans, timeout, during=None):
    """Each robot learns its plan's goals one at a time, all robots at once; ``during``
    (callable(elapsed s)) runs between rounds. Returns per robot [(goal, goal id, final)]
    and the wall time [s]."""
    queues = {id(r): list(plan) for r, plan in zip(robots, plans)}
    done = {id(r): [] for r in robots}
    flight = {}  # id(robot) -> (goal, goal id, sent at)
    started = time.monotonic()
    while any(queues.values()) or flight:
        for robot in robots:
            key = id(robot)
            if key not in flight and queues[key]:
                goal = queues[key].pop(0)
                goal_id = robot.client.send_goal([float(v) for v in goal], wait=False)
                flight[key] = (goal, goal_id, time.monotonic())
            robot.client.spin_until(lambda: False, SPIN_S)
            if key in flight:
                goal, goal_id, sent = flight[key]
                final = robot.final(goal_id)
                if final is None and time.monotonic() - sent > timeout:
                    final = {'state': 'timeout', 'trials': 0}
                if final is not None:
                    done[key].append((goal, goal_id, final))
                    del flight[key]
        if during is not None:
            during(time.monotonic() - started)
    return [done[id(r)] for r in robots], time.monotonic() - started


def trials_of(results):
    return [int(f.get('trials', 0)) for _, _, f in results if f.get('state') == 'converged']


def query_latencies(robot, url, setup, goals, count):
    """Latency [ms] of ``count`` queries: in process on the shared database, and through
    ``robot``'s store node over ROS."""
    store = PostgresKnowledgeStore(url)
    key, s = setup.knowledge_key, setup
    direct = []
    for k in range(count):
        goal = goals[k % len(goals)]
        began = time.perf_counter()
        store.query(key, s.structure, s.q0, s.qd0, goal)
        direct.append(1e3 * (time.perf_counter() - began))
    tasks = store.count()
    store.close()
    ros = []
    for k in range(count):
        began = time.perf_counter()
        robot.client.query([float(v) for v in goals[k % len(goals)]])
        ros.append(1e3 * (time.perf_counter() - began))
    return {'tasks': tasks, 'in_process_ms': statistics(direct[10:]),
            'ros_service_ms': statistics(ros[10:])}


def database_goals(url):
    """Rows of the tasks table: count, distinct (group, goal), and the goals."""
    with psycopg.connect(url) as connection:
        rows, distinct = connection.execute(
            'SELECT COUNT(*), COUNT(DISTINCT (group_id, goal_key)) FROM tasks').fetchone()
        goals = [json.loads(g) for g, in connection.execute('SELECT goal FROM tasks')]
    return rows, distinct, goals


def write_lags(url, setup, answered, count):
    """Lag [ms] of ``count`` writes of another store, each at a new goal: from its
    acknowledgement until ``answered(task)`` holds (queried over and over), and the share
    answered by the first query after the acknowledgement. The writer indexes nothing
    (max_structure_size 0: it opens at once on any database). New goals each run: seeded
    from the clock."""
    writer = PostgresKnowledgeStore(url, max_structure_size=0)
    lags, first = [], 0
    try:
        for task in synthetic_tasks(setup, count, time.time_ns() % 2 ** 32):
            writer.add(task)
            acknowledged, queries = time.perf_counter(), 0
            while True:
                queries += 1
                if answered(task):
                    break
                if time.perf_counter() - acknowledged > LAG_TIMEOUT_S:
                    raise RuntimeError(f'task {task.task_id} not answered after '
                                       f'{LAG_TIMEOUT_S} s')
            lags.append(1e3 * (time.perf_counter() - acknowledged))
            first += queries == 1
    finally:
        writer.close()
    return {**statistics(lags), 'answered_by_the_first_query': first / max(count, 1)}


def store_phase(url, config, setup, size, queries, log_dir, seed, lag_writes=0):
    """The PostgreSQL backend on database ``url`` after adding ``size`` synthetic tasks
    (none: the tasks it holds, of ``setup``'s class): the fill (generation included), the
    index load of a store opened in process (``open_s``) and its query latency, then a store
    node on it: start to ready (its services up, the index loaded) and query round trips
    over ROS; the targets judged. Queries ask near stored goals."""
    store = PostgresKnowledgeStore(url)
    started = time.perf_counter()
    if size:
        store.add_many(synthetic_tasks(setup, size, seed))
    fill_s = time.perf_counter() - started
    goals = [t.goal for t in store.tasks(setup.knowledge_key, queries)]
    store.close()
    if not goals:
        raise ValueError(f'{shown_url(url)} holds no tasks of {setup.knowledge_key}')
    rng = np.random.default_rng(seed)
    asked = np.array(goals)[rng.integers(0, len(goals), queries)] + \
        QUERY_NOISE_M * rng.standard_normal((queries, len(setup.robot.task_axes)))
    started = time.perf_counter()
    store = PostgresKnowledgeStore(url)
    open_s = time.perf_counter() - started
    direct = []
    try:
        for goal in asked:
            began = time.perf_counter()
            if store.query(setup.knowledge_key, setup.structure, setup.q0, setup.qd0,
                           goal) is None:
                raise RuntimeError('the store answered no knowledge')
            direct.append(1e3 * (time.perf_counter() - began))
        tasks = store.count()
        listening = store.listening

        def in_process(task):
            found = store.query(setup.knowledge_key, setup.structure, setup.q0, setup.qd0,
                                task.goal, weighting='nearest')
            return found is not None and found.task_ids == [task.task_id]
        lag = write_lags(url, setup, in_process, lag_writes) if lag_writes else None
    finally:
        store.close()
    namespace = '/store_scale'
    system = System(config, {'knowledge_store': {'database': url}}, namespace=namespace,
                    log_dir=log_dir / 'store_scale')
    latencies = []
    started = time.perf_counter()
    system.start(['knowledge_store'])
    try:
        with LearnerClient(namespace, name='bench_fleet_store') as client:
            client.wait_for_system(timeout=120.0, topics=(), learner=False)
            ready_s = time.perf_counter() - started
            _first_answer(client, asked[0])
            for goal in asked:
                began = time.perf_counter()
                if client.query(goal, timeout=REPLY_TIMEOUT) is None:
                    raise RuntimeError('the store node answered no knowledge')
                latencies.append(1e3 * (time.perf_counter() - began))
            memory = process_memory_kb(system.processes['knowledge_store'].pid)

            def over_ros(task):
                found = client.query(task.goal, timeout=REPLY_TIMEOUT)
                return found is not None and task.task_id in [
                    n['task_id'] for n in found['neighbours']]
            ros_lag = write_lags(url, setup, over_ros, lag_writes) if lag_writes else None
    finally:
        system.stop()
    report = {'tasks': tasks, 'fill_s': fill_s, 'open_s': open_s, 'listening': listening,
              'in_process_ms': statistics(direct), 'node_start_to_ready_s': ready_s,
              'ros_service_ms': statistics(latencies), 'rss_kB': memory.get('VmRSS'),
              'notify_lag_ms': {'in_process': lag, 'ros_service': ros_lag},
              'targets': STORE_TARGETS}
    report['met'] = {'ready_s': ready_s <= STORE_TARGETS['ready_s'],
                     'query_p99_ms': report['ros_service_ms']['p99']
                     <= STORE_TARGETS['query_p99_ms']}
    return report


def run(args):
    if args.robots < 0 or args.goals < 1 or args.store_size < 0:
        raise ValueError('--robots and --store-size must be >= 0, --goals >= 1')
    if not (args.robots or args.store_size or args.store_url):
        raise ValueError('--robots 0 runs the store phase only: give --store-size or '
                         '--store-url')
    if args.lag_writes < 0:
        raise ValueError('--lag-writes must be >= 0')
    if args.outage_goals is not None and args.outage_goals < 1:
        raise ValueError('--outage-goals must be >= 1')
    setup = build_setup(node_parameters(config_path(args.config), 'learner'))
    if len(setup.robot.task_axes) != 2:
        raise ValueError('bench fleet needs a planar configuration (two task axes)')
    scenario = scenario_parameters(args.scenario)
    rng = np.random.default_rng(args.seed)
    work = Path(args.log_dir or tempfile.mkdtemp(prefix='paramlearn-fleet-'))
    work.mkdir(parents=True, exist_ok=True)
    report = {'robots': args.robots, 'goals': args.goals, 'config': args.config,
              'scenario': args.scenario, 'near_m': args.near, 'log_dir': str(work)}
    if args.store_url and not args.robots:  # no cluster needed
        return _store_only(args, args.store_url, setup, work, report)
    with ThrowawayCluster() as cluster:
        url = cluster.url
        if args.store_size or args.store_url:
            store_url = args.store_url or _new_database(cluster, STORE_DATABASE)
            if not args.robots:
                return _store_only(args, store_url, setup, work, report)
            report['store'] = store_phase(store_url, args.config, setup, args.store_size,
                                          args.queries, work, args.seed, args.lag_writes)
            print(json.dumps(report['store'], indent=1), file=sys.stderr)
        PostgresKnowledgeStore(url).close()  # schema before the nodes start
        robots = [Robot(k, args.config, scenario, url, work) for k in range(args.robots)]
        try:
            started = time.monotonic()
            for robot in robots:  # all at once
                robot.start()
            for robot in robots:
                robot.connect(timeout=60.0)
            report['ready_s'] = time.monotonic() - started
            _phases(args, robots, cluster, url, setup, rng, report)
        finally:
            for robot in robots:
                robot.close()
    text = json.dumps(report, indent=1)
    Path(args.json).write_text(text + '\n')
    shown = ('cold', 'carry_over', 'queries', 'outage', 'integrity')
    print(json.dumps({k: report[k] for k in shown if k in report}, indent=1), file=sys.stderr)
    return 0


def _new_database(cluster, name):
    """A new database ``name`` in ``cluster``: its URL."""
    with psycopg.connect(cluster.url, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE {name}')
    return cluster.url.rpartition('/')[0] + '/' + name


def _store_only(args, url, setup, work, report):
    """The store phase alone: its report written and printed; 1 when a target is missed."""
    report['store'] = store_phase(url, args.config, setup, args.store_size, args.queries,
                                  work, args.seed, args.lag_writes)
    print(json.dumps(report['store'], indent=1), file=sys.stderr)
    Path(args.json).write_text(json.dumps(report, indent=1) + '\n')
    return 0 if all(report['store']['met'].values()) else 1


def _phases(args, robots, cluster, url, setup, rng, report):
    every = []  # (robot, goal, goal id, final) of all phases
    seeds = band_goals(rng, args.goals)
    (cold,), wall = learn_all(robots[:1], [seeds], args.timeout)
    every += [(robots[0], *r) for r in cold]
    report['cold'] = {'trials': statistics(trials_of(cold)), 'wall_s': wall,
                      'converged': len(trials_of(cold))}
    others = robots[1:] or robots[:1]
    learned = [g for g, _, f in cold if f.get('state') == 'converged'] or list(seeds)
    plans = [near_goals(rng, learned, args.near) for _ in others]
    results, wall = learn_all(others, plans, args.timeout)
    carried = [t for r in results for t in trials_of(r)]
    every += [(robot, *r) for robot, rs in zip(others, results) for r in rs]
    report['carry_over'] = {'trials': statistics(carried), 'wall_s': wall,
                            'goals_per_s': sum(len(r) for r in results) / wall,
                            'target_median_trials': 1.5}
    probe = robots[1] if len(robots) > 1 else robots[0]
    report['queries'] = query_latencies(probe, url, setup, band_goals(rng, 50), args.queries)
    if args.outage_s > 0:
        report['outage'] = _outage(args, robots, cluster, rng, every)
    rows, distinct, stored_goals = database_goals(url)
    acknowledged = {(r.name, gid): g for r, g, gid, f in every if r.stored(gid) == 'True'}
    in_db = {tuple(np.round(g, 12)) for g in stored_goals}
    lost = [g for g in acknowledged.values() if tuple(np.round(g, 12)) not in in_db]
    report['integrity'] = {'acknowledged': len(acknowledged), 'rows': rows,
                           'duplicated': rows - distinct, 'lost': len(lost),
                           'pending_in_outboxes': sum(_pending(r.outbox) for r in robots)}


def _outage(args, robots, cluster, rng, every):
    state = {'stopped': None, 'restarted': None}

    def during(elapsed):
        if state['stopped'] is None and elapsed >= args.outage_after:
            cluster.stop(remove=False)
            state['stopped'] = elapsed
        elif state['restarted'] is None and state['stopped'] is not None and \
                elapsed >= state['stopped'] + args.outage_s:
            cluster.start()
            state['restarted'] = elapsed
    plans = [band_goals(rng, args.outage_goals or args.goals) for _ in robots]
    began = time.monotonic()
    results, wall = learn_all(robots, plans, args.timeout, during)
    while state['restarted'] is None:  # the goals ended before the outage did
        time.sleep(0.05)
        during(time.monotonic() - began)
    every += [(robot, *r) for robot, rs in zip(robots, results) for r in rs]
    deadline = time.monotonic() + DELIVERY_TIMEOUT_S
    while time.monotonic() < deadline and any(_pending(r.outbox) for r in robots):
        for robot in robots:
            robot.client.spin_until(lambda: False, SPIN_S)
    for robot in robots:  # the last republished statuses
        robot.client.spin_until(lambda: False, 0.5)
    pending = sum(1 for r, _, gid, _ in every if r.stored(gid) == 'pending')
    return {'goals': sum(len(r) for r in results), 'outage_s': args.outage_s,
            'stopped_at_s': state['stopped'], 'restarted_at_s': state['restarted'],
            'wall_s': wall, 'converged': sum(len(trials_of(r)) for r in results),
            'still_pending': pending}


def _pending(path):
    """Entries in an outbox file."""
    if not Path(path).exists():
        return 0
    connection = sqlite3.connect(path)
    try:
        return connection.execute('SELECT COUNT(*) FROM outbox').fetchone()[0]
    except sqlite3.Error:
        return 0
    finally:
        connection.close()
