"""``paramlearn bench goals``: goals from a CSV file through the full ROS system.

One goal a row: columns named after the task axes of the configuration (``x, y`` or
``x, y, z``) and an optional ``scenario`` (config/scenarios.yaml; empty: the simulator of
the configuration). Goals of one scenario run, in file order, on one system started with
that scenario's simulator parameters and an empty in-memory store, so later goals may use
what earlier ones taught. The simulator records every 1 ms; the last trial of each goal is
kept: the executed trajectory (``t``, ``q``, ``qdd``) and the measured endpoint.
"""

import csv
import json
import time
from pathlib import Path

import numpy as np
from geometry_msgs.msg import PointStamped
from trajectory_msgs.msg import JointTrajectory

from .bench_ros import Arrivals, statistics
from .client import LearnerClient
from .commands import System, scenario_parameters
from .ros_common import record_from_message, task_point
from .setup_config import TASK_PARAMETERS, node_parameters

RECORD_PERIOD = 1e-3  # [s] of the executed trajectories in the report
AXES = ('x', 'y', 'z')


def add_arguments(parser):
    parser.add_argument('--config', default='planar4.yaml', help='params file (config/*.yaml)')
    parser.add_argument('--goals', required=True, help='CSV: x,y[,z][,scenario] per row')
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
            'endpoint': (PointStamped, 'endpoint')}


def run_scenario(config, scenario, goals, joint_names, axes, timeout, settle, log_dir):
    """Goals [(index, goal)] on one system with ``scenario``'s simulator; entries per goal."""
    overrides = {'simulator': {**scenario_parameters(scenario), 'record_period': RECORD_PERIOD},
                 'knowledge_store': {'database': ':memory:'}}
    entries = []
    system = System(config, overrides,
                    log_dir=Path(log_dir) / (scenario or 'config') if log_dir else None)
    system.start()
    try:
        with LearnerClient(name='bench_goals') as client:
            arrivals = Arrivals(client.node, _record_topics())
            client.wait_for_system(arrivals)
            client.spin_until(lambda: False, settle)
            for index, goal in goals:
                entry = _run_goal(client, arrivals, goal, joint_names, axes, timeout)
                entries.append({'index': index, 'scenario': scenario, **entry})
                print(f'  {scenario or "config"} {goal}: {entry["state"]}, '
                      f'{entry["trials"]} trials, error {entry["endpoint_error"]:.2e} m, '
                      f'J_c {entry["cost"]:.4f}', flush=True)
    finally:
        system.stop()
    return entries


def _run_goal(client, arrivals, goal, joint_names, axes, timeout):
    before = set(arrivals.messages['feedforward'])
    started = time.perf_counter()
    status = client.send_goal(goal, timeout=timeout)
    wall = time.perf_counter() - started
    trial_ids = [k for k in arrivals.messages['feedforward'] if k not in before]
    last = trial_ids[-1] if trial_ids else None
    # the simulator's replies reach us on their own path: wait for the last trial's
    if last is not None and not client.spin_until(
            lambda: arrivals.have(last, ('record', 'endpoint')), 10.0):
        raise RuntimeError(f'goal {goal}: no record of its last trial {last}')
    entry = {'goal': goal, 'state': status['state'], 'reason': status.get('reason', ''),
             'trials': status.get('trials', 0), 'feedforwards': len(trial_ids),
             'model_iterations': status.get('model_iterations', 0),
             'compute_s': status.get('compute_s', 0.0), 'wall_s': wall,
             'cost': status.get('cost', float('nan')), 'theta': status.get('theta', []),
             'knowledge': status.get('knowledge', []), 'stored': status.get('stored'),
             'endpoint_error': float('nan'), 'endpoint': [], 'joint_names': list(joint_names),
             't': [], 'q': [], 'qdd': []}
    if last is not None:
        endpoint = task_point(arrivals.messages['endpoint'][last], axes)
        record = record_from_message(arrivals.messages['record'][last], joint_names)
        entry.update(endpoint=endpoint.tolist(),
                     endpoint_error=float(np.linalg.norm(endpoint - np.asarray(goal))),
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
            'endpoint_error': statistics([e['endpoint_error'] for e in converged])}


def run(args):
    parameters = node_parameters(args.config, 'learner')
    axes = tuple(parameters.get('task_axes', TASK_PARAMETERS['task_axes'][0]))
    joint_names = list(parameters.get('joint_names', TASK_PARAMETERS['joint_names'][0]))
    rows = read_goals(args.goals, axes)
    scenarios = list(dict.fromkeys(scenario for _, _, scenario in rows))
    for scenario in scenarios:
        scenario_parameters(scenario)  # unknown names fail before anything starts
    entries = []
    for scenario in scenarios:
        print(f'bench goals: scenario {scenario or "(config)"}', flush=True)
        chosen = [(index, goal) for index, goal, s in rows if s == scenario]
        entries += run_scenario(args.config, scenario, chosen, joint_names, axes,
                                args.timeout, args.settle, args.log_dir)
    entries.sort(key=lambda e: e['index'])
    report = {'config': args.config, 'goals_file': str(args.goals),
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
