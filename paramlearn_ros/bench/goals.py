"""``paramlearn bench goals``: goals from a CSV file through the full ROS system.

One goal a row: columns named after the task axes of the configuration (``x, y`` or
``x, y, z``) and an optional ``scenario`` (an entry of ``--scenarios``, by default
config/scenarios.yaml; empty: the simulator of the configuration). Goals of one scenario
run, in file order, on one system started with that scenario's simulator parameters (and
``--method`` for the learner) and an empty in-memory store, so later goals may use what
earlier ones taught. The simulator records every 1 ms; the last trial of each goal is
kept: the executed trajectory (``t``, ``q``, ``qdd``), the measured endpoint and, from
``simulator/ground_truth``, the true one (``true_endpoint_error``); ``history`` has per
trial the measured and true endpoint errors [m] and the cost the learner reported.
"""

import csv
import json
import sys
import time
from pathlib import Path

import numpy as np
from geometry_msgs.msg import PointStamped
from trajectory_msgs.msg import JointTrajectory

from .ros import Arrivals, statistics
from ..cli.client import LearnerClient
from ..cli.commands import System
from ..nodes.ros_common import record_from_message, task_point
from ..core.config import TASK_PARAMETERS, node_parameters
from ..core.sim.true_robot import load_scenarios
from .progress import progress

RECORD_PERIOD = 1e-3  # [s] of the executed trajectories in the report
AXES = ('x', 'y', 'z')


def add_arguments(parser):
    parser.add_argument('--config', default='planar4.yaml', help='params file (config/*.yaml)')
    parser.add_argument('--goals', required=True, help='CSV: x,y[,z][,scenario] per row')
    parser.add_argument('--scenarios', default='scenarios.yaml',
                        help='YAML of named true robots, the format of config/scenarios.yaml')
    parser.add_argument('--method', help="the learner's method (default: the config's)")
    parser.add_argument('--json', required=True, help='write the report here')
    parser.add_argument('--timeout', type=float, default=120.0, help='per goal [s]')
    parser.add_argument('--settle', type=float, default=2.0,
                        help='wait after start-up for discovery between the nodes [s]')
    parser.add_argument('--log-dir', help='node output goes here (default: this terminal)')


def read_goals(path, axes):
    """[(row index, goal, scenario)] from a CSV file; ValueError if it does not fit ``axes``."""
    with open(path, newline='') as stream:
        reader = csv.DictReader(stream)
        columns = [c.strip() for c in (reader.fieldnames or [])]
        missing = [a for a in axes if a not in columns]
        if missing:
            raise ValueError(f'{path}: no column {missing} (the task axes are {list(axes)})')
        extra = [c for c in columns if c in AXES and c not in axes]
        unknown = [c for c in columns if c not in AXES and c != 'scenario']
        if unknown:
            raise ValueError(f'{path}: unknown columns {unknown}')
        goals = []
        for index, row in enumerate(reader):
            row = {k.strip(): (v or '').strip() for k, v in row.items()}
            if any(row.get(c) for c in extra):
                raise ValueError(f'{path} row {index + 1}: a value for {extra}, not a task '
                                 f'axis of this configuration')
            try:
                goal = [float(row[a]) for a in axes]
            except ValueError as error:
                raise ValueError(f'{path} row {index + 1}: {error}') from error
            if not np.all(np.isfinite(goal)):
                raise ValueError(f'{path} row {index + 1}: goal must be finite')
            goals.append((index, goal, row.get('scenario', '')))
    if not goals:
        raise ValueError(f'{path}: no goals')
    return goals


def _record_topics():
    return {'feedforward': (JointTrajectory, 'feedforward'),
            'record': (JointTrajectory, 'trial_record'),
            'endpoint': (PointStamped, 'endpoint'),
            'truth': (PointStamped, 'simulator/ground_truth')}


def system_overrides(scenario, method=None):
    """Parameter overrides of the nodes for a scenario's values and a learner method."""
    overrides = {'simulator': {**scenario, 'record_period': RECORD_PERIOD},
                 'knowledge_store': {'database': ':memory:'}}
    if method:
        overrides['learner'] = {'method': method}
    return overrides


def run_scenario(config, name, scenario, goals, joint_names, axes, timeout, settle, log_dir,
                 method=None, bar=None):
    """Goals [(index, goal)] on one system with the simulator of ``scenario`` (its values,
    named ``name``); entries per goal (``bar``, a progress bar, advances one per goal)."""
    entries = []
    system = System(config, system_overrides(scenario, method),
                    log_dir=Path(log_dir) / (name or 'config') if log_dir else None)
    system.start()
    try:
        with LearnerClient(name='bench_goals') as client:
            arrivals = Arrivals(client.node, _record_topics())
            client.wait_for_system(arrivals)
            client.spin_until(lambda: False, settle)
            for index, goal in goals:
                entry = _run_goal(client, arrivals, goal, joint_names, axes, timeout)
                entries.append({'index': index, 'scenario': name, **entry})
                if bar is not None:
                    bar.update(1)
                print(f'  {name or "config"} {goal}: {entry["state"]}, '
                      f'{entry["trials"]} trials, error {entry["endpoint_error"]:.2e} m '
                      f'(true {entry["true_endpoint_error"]:.2e} m), '
                      f'J_c {entry["cost"]:.4f}', flush=True)
    finally:
        system.stop()
    return entries


def _run_goal(client, arrivals, goal, joint_names, axes, timeout):
    before = set(arrivals.messages['feedforward'])
    costs = {}

    def on_status(status):
        if status.get('state') in ('learning', 'optimizing'):
            costs[status.get('trials')] = status.get('cost', float('nan'))
    started = time.perf_counter()
    status = client.send_goal(goal, timeout=timeout, on_status=on_status)
    wall = time.perf_counter() - started
    trial_ids = sorted(k for k in arrivals.messages['feedforward'] if k not in before)
    last = trial_ids[-1] if trial_ids else None
    # the simulator's replies reach us on their own path: wait for every trial's (a bench
    # far behind fast trials can lose some: the simulator keeps the last ten per topic)
    client.spin_until(lambda: all(arrivals.have(k, ('endpoint', 'truth')) for k in trial_ids)
                      and (last is None or arrivals.have(last, ('record',))), 10.0)
    lost = [k for k in trial_ids if not arrivals.have(k, ('endpoint', 'truth'))]
    if lost:
        print(f'  {goal}: lost the endpoint or ground truth of {len(lost)} of its '
              f'{len(trial_ids)} trials (their errors are NaN)', file=sys.stderr, flush=True)
    goal_point = np.asarray(goal)

    def error(kind, key):
        if key not in arrivals.messages[kind]:
            return float('nan')
        return float(np.linalg.norm(task_point(arrivals.messages[kind][key], axes)
                                    - goal_point))
    history = [{'trial': k + 1, 'endpoint_error': error('endpoint', key),
                'true_endpoint_error': error('truth', key),
                'cost': costs.get(k + 1, float('nan'))} for k, key in enumerate(trial_ids)]
    entry = {'goal': goal, 'state': status['state'], 'reason': status.get('reason', ''),
             'trials': status.get('trials', 0), 'feedforwards': len(trial_ids),
             'model_iterations': status.get('model_iterations', 0),
             'compute_s': status.get('compute_s', 0.0), 'wall_s': wall,
             'cost': status.get('cost', float('nan')), 'theta': status.get('theta', []),
             'knowledge': status.get('knowledge', []), 'stored': status.get('stored'),
             'endpoint_error': float('nan'), 'true_endpoint_error': float('nan'),
             'endpoint': [], 'true_endpoint': [], 'joint_names': list(joint_names),
             't': [], 'q': [], 'qdd': [], 'history': history, 'lost_replies': len(lost)}
    if last is not None and last not in lost and arrivals.have(last, ('record',)):
        record = record_from_message(arrivals.messages['record'][last], joint_names)
        entry.update(endpoint=task_point(arrivals.messages['endpoint'][last], axes).tolist(),
                     true_endpoint=task_point(arrivals.messages['truth'][last], axes).tolist(),
                     endpoint_error=history[-1]['endpoint_error'],
                     true_endpoint_error=history[-1]['true_endpoint_error'],
                     t=record.t.tolist(), q=record.q.tolist(), qdd=record.qdd.tolist())
    for key in trial_ids:
        arrivals.forget(key)
    return entry


def summarize(entries):
    """Counts and statistics over goal entries (converged ones for errors and costs)."""
    converged = [e for e in entries if e['state'] == 'converged']
    return {'goals': len(entries), 'converged': len(converged),
            'failed': sum(e['state'] == 'failed' for e in entries),
            'rejected': sum(e['state'] == 'rejected' for e in entries),
            'trials': statistics([e['trials'] for e in entries]),
            'model_iterations': statistics([e['model_iterations'] for e in entries]),
            'compute_s': statistics([e['compute_s'] for e in entries]),
            'wall_s': statistics([e['wall_s'] for e in entries]),
            'cost': statistics([e['cost'] for e in converged]),
            'endpoint_error': statistics(_finite(e['endpoint_error'] for e in converged)),
            'true_endpoint_error': statistics(_finite(e['true_endpoint_error']
                                                      for e in converged)),
            'lost_replies': sum(e['lost_replies'] for e in entries)}


def _finite(values):
    """The finite ones (a goal whose last replies were lost has NaN errors)."""
    return [v for v in values if np.isfinite(v)]


def run(args):
    parameters = node_parameters(args.config, 'learner')
    axes = tuple(parameters.get('task_axes', TASK_PARAMETERS['task_axes'][0]))
    joint_names = list(parameters.get('joint_names', TASK_PARAMETERS['joint_names'][0]))
    rows = read_goals(args.goals, axes)
    scenarios = list(dict.fromkeys(scenario for _, _, scenario in rows))
    known = load_scenarios(args.scenarios)  # bad files and unknown names fail before start
    unknown = [s for s in scenarios if s and s not in known]
    if unknown:
        raise ValueError(f'unknown scenario {unknown} in {args.goals}; {args.scenarios} has '
                         f'{sorted(known)}')
    entries = []
    bar = progress(None, 'bench goals', total=len(rows))
    for scenario in scenarios:
        print(f'bench goals: scenario {scenario or "(config)"}', flush=True)
        chosen = [(index, goal) for index, goal, s in rows if s == scenario]
        entries += run_scenario(args.config, scenario, known.get(scenario, {}), chosen,
                                joint_names, axes, args.timeout, args.settle, args.log_dir,
                                args.method, bar)
    bar.close()
    entries.sort(key=lambda e: e['index'])
    report = {'config': args.config, 'goals_file': str(args.goals),
              'scenarios_file': str(args.scenarios),
              'method': args.method or parameters.get('method', 'ours'),
              'record_period_s': RECORD_PERIOD, 'goals': entries,
              'summary': {'all': summarize(entries),
                          'scenarios': {s or 'config': summarize(
                              [e for e in entries if e['scenario'] == s]) for s in scenarios}}}
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(report, indent=1))
    total = report['summary']['all']
    print(f'bench goals: {total["converged"]}/{total["goals"]} converged, trials median '
          f'{total["trials"]["median"]:g}, wrote {args.json}')
    return 0 if total['converged'] == total['goals'] else 1
