"""A bench faults stage run alone: its targets judged, written and printed, its exit status."""

import json

from paramlearn_ros.bench.standalone import finish, judged


def test_targets_are_judged_written_and_give_the_exit_status(tmp_path, capsys):
    def targets(report):
        return {'fast': (report['seconds'], '<= 5 s', report['seconds'] <= 5.0),
                'count': (3, '3', True)}

    printed = []
    report = judged({'seconds': 1.25}, targets)
    assert report['targets']['fast'] == {'measured': 1.25, 'target': '<= 5 s', 'met': True}
    path = tmp_path / 'report.json'
    assert finish(report, path, printed.append) == 0
    assert printed == [report] and json.loads(path.read_text())['targets']['count']['met']
    lines = capsys.readouterr().out.splitlines()
    assert lines == ['  fast: 1.25 (target <= 5 s) met', '  count: 3 (target 3) met']
    assert finish(judged({'seconds': 9.0}, targets), None, printed.append) == 1
    assert 'fast: 9 (target <= 5 s) MISSED' in capsys.readouterr().out
