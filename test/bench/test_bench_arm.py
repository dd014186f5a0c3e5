"""``paramlearn bench arm`` in small: planar4, one goal, the position interface with links
2 % longer than the model's, ours and plain, through the ROS system on jtc_arm.

Independent reference: the position interface is ideal and every link of the true planar
arm is 2 % longer, so the true tip of any final pose is 1.02 times the model's; plain's
first trial is the model optimum, which ends on the goal on the model, so its true error is
0.02 |goal| (and the tracker, noise free, shows the learner the same).
"""

import json
import math

import numpy as np
import pytest

from paramlearn_ros.bench.arm import LINK_SCALE
from paramlearn_ros.core.learning.timing import PHASES
from paramlearn_ros.cli import main as cli
from ros_fixtures import ros_environment

GOAL = np.array([2.0, 1.5])  # the first Table 2 goal
TOLERANCE = 1e-4  # [m] the case's endpoint tolerance (no noise)


@pytest.fixture(scope='module')
def report(tmp_path_factory):
    work = tmp_path_factory.mktemp('bench_arm')
    with ros_environment(2):
        code = cli.main(['bench', 'arm', '--robots', 'planar4', '--cases', 'position_links',
                         '--goals', '1', '--json', str(work / 'arm.json'),
                         '--plots', str(work / 'plots'), '--log-dir', str(work / 'logs')])
    assert code == 0
    return json.loads((work / 'arm.json').read_text()), work


def _goal(report, method):
    run, = [r for r in report['runs'] if r['method'] == method]
    goal, = run['goals']
    return goal


@pytest.mark.bench
@pytest.mark.ros
@pytest.mark.slow
def test_plains_first_trial_misses_by_the_link_scale(report):
    first = _goal(report[0], 'plain')['per_trial'][0]
    expected = (LINK_SCALE - 1.0) * np.linalg.norm(GOAL)
    assert first['true_error'] == pytest.approx(expected, abs=2e-4)
    assert first['measured_error'] == pytest.approx(first['true_error'], abs=1e-6)


@pytest.mark.bench
@pytest.mark.ros
@pytest.mark.slow
@pytest.mark.parametrize('method', ['ours', 'plain'])
def test_both_methods_converge_to_the_true_goal(report, method):
    goal = _goal(report[0], method)
    assert goal['state'] == 'converged', goal['reason']
    assert goal['true_error'] < TOLERANCE
    assert goal['trials_to_0.0001'] is not None
    assert goal['trials_to_0.001'] <= goal['trials_to_0.0001'] <= goal['trials']
    assert len(goal['per_trial']) == goal['trials']


@pytest.mark.bench
@pytest.mark.ros
@pytest.mark.slow
def test_wall_time_is_split_per_trial_and_plots_are_written(report):
    data, work = report
    for method in ('ours', 'plain'):
        goal = _goal(data, method)
        for row in goal['per_trial']:
            parts = [row[k] for k in ('compute_s', 'reset_s', 'trial_s', 'settle_s')]
            assert all(p >= 0 and math.isfinite(p) for p in parts)
            assert row['trial_s'] > 0
        total = sum(row[k] for row in goal['per_trial']
                    for k in ('compute_s', 'reset_s', 'trial_s', 'settle_s'))
        assert total <= goal['wall_s'] + 1e-6
        assert all(row['reset_s'] > 0 for row in goal['per_trial'][1:])  # back to q0
        assert 0 < goal['learner_compute_s'] < goal['wall_s']  # the learner's own compute
        # its phases so far in every status: cumulative, the final one the whole goal's
        marks = [row['learner_phases_s'] for row in goal['per_trial']]
        marks.append(goal['learner_phases_s'])
        assert set(marks[-1]) == set(PHASES)
        for before, after in zip(marks, marks[1:]):
            assert all(after[name] >= before[name] >= 0 for name in PHASES)
        assert marks[-1]['knowledge_query'] > 0 and marks[-1]['store'] > 0
        assert marks[-1]['global_plan'] > 0
        spent = [row['learner_s'] for row in goal['per_trial']] + [goal['learner_s']]
        assert 0 < spent[0] and all(a <= b for a, b in zip(spent, spent[1:]))
        assert goal['learner_s'] >= sum(marks[-1].values())  # its phases, and the rest
    for row in data['summary']:  # its overhead: that compute over the arm's time
        goal = _goal(data, row['method'])
        assert row['think_s'] == pytest.approx(goal['learner_compute_s'] / goal['trials'])
        assert row['overhead'] == pytest.approx(
            goal['learner_compute_s'] / (goal['wall_s'] - goal['learner_compute_s']))
    assert {p.name for p in (work / 'plots').iterdir()} == {'arm_true_error.png',
                                                            'arm_trials.png'}
    assert _goal(data, 'plain')['model_optimum_cost'] == pytest.approx(
        _goal(data, 'plain')['per_trial'][0]['cost'])
