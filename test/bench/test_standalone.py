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


def test_a_stage_module_extends_the_entry_points_of_bench_faults(capsys):
    from paramlearn_ros.bench.standalone import extended
    entries = (lambda config, soak, work, logs: {'malformed': [config, soak, work, logs]},
               lambda report: {'kills': {'measured': 0, 'target': '0', 'met': True}},
               lambda report: print('faults'))
    stages = (lambda config, work, logs: {'seconds': 7.0},
              lambda part: {'fast': (part['seconds'], '<= 5 s', part['seconds'] <= 5.0)},
              lambda part: print('stage', part['seconds']))
    faults, targets, print_summary = extended(entries, 'stage', stages)
    report = faults('planar4.yaml', 20, '/w', '/l')
    assert report == {'malformed': ['planar4.yaml', 20, '/w', '/l'], 'stage': {'seconds': 7.0}}
    assert targets(report) == {'kills': {'measured': 0, 'target': '0', 'met': True},
                               'fast': {'measured': 7.0, 'target': '<= 5 s', 'met': False}}
    assert targets({'malformed': []}) == {'kills': {'measured': 0, 'target': '0', 'met': True}}
    print_summary(report)
    assert capsys.readouterr().out.splitlines() == ['stage 7.0', 'faults']
