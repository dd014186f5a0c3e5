"""A stage module of ``bench faults`` (``faults_action``, ``faults_storage``): its stages added
to :mod:`.faults`' entry points (:func:`extended`), or run alone (``python -m
paramlearn_ros.bench.faults_*``: its targets judged, its report written and printed, its exit
status)."""

import json
from pathlib import Path


def extended(entries, part, stages):
    """:mod:`.faults`' three entry points ``entries`` (``faults``, ``targets``,
    ``print_summary``) with a stage module's added as the report's ``part``: ``stages`` is its
    (``run``, ``targets``, ``print_summary``)."""
    faults, targets_of, print_summary_of = entries
    run, targets, print_summary = stages

    def faults_with(config, soak_count, work, log_dir):
        report = faults(config, soak_count, work, log_dir)
        report[part] = run(config, work, log_dir)
        return report

    def targets_with(report):
        checks = targets_of(report)
        if part in report:
            checks.update(judged({}, lambda _: targets(report[part]))['targets'])
        return checks

    def print_summary_with(report):
        if part in report:
            print_summary(report[part])
        print_summary_of(report)
    return faults_with, targets_with, print_summary_with


def judged(report, targets):
    """``report`` with ``report['targets']``: each of ``targets(report)``'s (measured,
    target, met) as a dict."""
    report['targets'] = {name: {'measured': measured, 'target': target, 'met': bool(met)}
                         for name, (measured, target, met) in targets(report).items()}
    return report


def finish(report, path, print_summary):
    """Write ``report`` as JSON to ``path`` (None: not written), print it with
    ``print_summary`` and each target's verdict; 0 if every target is met, else 1."""
    if path:
        Path(path).write_text(json.dumps(report, indent=2, default=str))
    print_summary(report)
    for name, check in report['targets'].items():
        measured = check['measured']
        shown = f'{measured:.3g}' if isinstance(measured, float) else str(measured)
        print(f'  {name}: {shown} (target {check["target"]}) '
              f'{"met" if check["met"] else "MISSED"}')
    return 0 if all(check['met'] for check in report['targets'].values()) else 1
