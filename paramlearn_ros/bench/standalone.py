"""A stage module of ``bench faults`` run alone (``python -m paramlearn_ros.bench.faults_*``):
its targets judged, its report written and printed, its exit status."""

import json
from pathlib import Path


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
