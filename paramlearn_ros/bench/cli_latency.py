"""Command-line latency: wall time of ``paramlearn goal X Y --wait``, ``paramlearn query X Y``
and ``paramlearn goal --help`` as a user runs them, each a new process, against a running
system.

:func:`measure` starts the system (or uses the one on the caller's ROS_DOMAIN_ID), waits until
it is up and has learned the goal once, then times ``runs`` of each command. Run it as
``python -m paramlearn_ros.bench.cli_latency --json out.json`` or call :func:`measure` (a part of
``bench ros``).
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..cli.client import LearnerClient
from ..cli.commands import System

CLI_PACKAGE = __package__.rpartition('.')[0] + '.cli'  # the command line, for -m

TARGETS = {'median_s': 0.7, 'max_s': 1.0}  # of each of COMMANDS
COMMANDS = ('goal_wait', 'query')  # the timed commands that have targets


def _wall_times(arguments, runs, timeout):
    """Wall times [s] of ``runs`` runs of ``paramlearn <arguments>``; RuntimeError on a
    failure (its output in the message)."""
    command = [sys.executable, '-m', CLI_PACKAGE, *arguments]
    times = []
    for _ in range(runs):
        started = time.perf_counter()
        result = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
        times.append(time.perf_counter() - started)
        if result.returncode != 0:
            raise RuntimeError(f'{" ".join(arguments)} exited with {result.returncode}: '
                               f'{result.stderr.strip()[-500:]}')
    return times


def _summary(times):
    values = np.asarray(times)
    return {'median_s': float(np.median(values)), 'min_s': float(values.min()),
            'max_s': float(values.max()), 'runs': [round(float(v), 4) for v in values]}


def measure(config='planar4.yaml', goal=(1.7, 1.6), runs=10, start=True, log_dir=None,
            timeout=60.0):
    """{'goal_wait', 'query', 'help': {'median_s', 'min_s', 'max_s', 'runs'}, 'targets'}.

    With ``start`` the nodes of ``config`` are started for the measurement (their store in
    a temporary database) and stopped after; else a system must run on this ROS_DOMAIN_ID.
    The goal is learned once before the runs, so each run of ``goal --wait`` is one learned
    goal (the learner's trial included)."""
    point = [f'{v:g}' for v in goal]
    system = None
    work = tempfile.TemporaryDirectory(prefix='paramlearn-bench-cli-')
    if start:
        overrides = {'knowledge_store': {'database': str(Path(work.name) / 'knowledge.db')}}
        system = System(config, overrides, log_dir=log_dir).start()
    try:
        with LearnerClient(name='bench_cli') as client:
            client.wait_for_system(timeout=timeout)
            first = client.send_goal(goal, timeout=timeout)
        if first.get('state') != 'converged':
            raise RuntimeError(f'the goal {goal} was not learned: {first.get("reason")}')
        report = {'goal_wait': _summary(_wall_times(['goal', *point, '--wait'], runs,
                                                    timeout)),
                  'query': _summary(_wall_times(['query', *point], runs, timeout)),
                  'help': _summary(_wall_times(['goal', '--help'], runs, timeout))}
    finally:
        if system is not None:
            system.stop()
        work.cleanup()
    report['targets'] = {f'{part}_{key}': {'value': report[part][key], 'target': target,
                                           'met': report[part][key] <= target}
                         for part in COMMANDS for key, target in TARGETS.items()}
    return report


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--json', help='write the report here')
    parser.add_argument('--config', default='planar4.yaml')
    parser.add_argument('--runs', type=int, default=10)
    parser.add_argument('--attach', action='store_true',
                        help='measure the system running on ROS_DOMAIN_ID (else start one)')
    args = parser.parse_args(argv)
    report = measure(args.config, runs=args.runs, start=not args.attach)
    for part in ('goal_wait', 'query', 'help'):
        r = report[part]
        print(f'{part}: median {r["median_s"]:.3f} s, min {r["min_s"]:.3f}, '
              f'max {r["max_s"]:.3f} over {len(r["runs"])} runs')
    for name, check in report['targets'].items():
        print(f'  {name}: {check["value"]:.3f} (target {check["target"]:g}) '
              f'{"met" if check["met"] else "MISSED"}')
    if args.json:
        with open(args.json, 'w') as stream:
            json.dump(report, stream, indent=2)
    return 0


if __name__ == '__main__':
    sys.exit(main())
