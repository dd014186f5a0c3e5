"""bench compute: the learner's compute per goal and per trial wait, split by phase; the phase
timer it reads (exclusive time, nothing recorded by default)."""

import json

import numpy as np
import pytest

from paramlearn_ros.bench.compute import OTHER, format_summary
from paramlearn_ros.bench.engine import engine_ratio
from paramlearn_ros.cli.main import main
from paramlearn_ros.core.learning.timing import NO_TIMES, PHASES, GoalTimes, PhaseTimes
from ros_fixtures import ros_environment

pytestmark = pytest.mark.bench


class _Clock:
    """A clock that advances only when told [s]."""

    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def test_phases_are_exclusive_and_nothing_is_recorded_by_default():
    clock = _Clock()
    times = PhaseTimes(clock)
    with times.phase('global_plan'):
        clock.now += 1.0
        with times.phase('sensitivity'):
            clock.now += 2.0
        clock.now += 0.5
        with pytest.raises(ZeroDivisionError):  # an exception leaves the phase and passes
            with times.phase('polish'):
                clock.now += 0.25
                1 / 0
    clock.now += 10.0  # outside every phase
    assert times.seconds == {'global_plan': 1.5, 'sensitivity': 2.0, 'polish': 0.25}
    assert times.calls == {'global_plan': 1, 'sensitivity': 1, 'polish': 1}
    assert times.total() == 3.75 and not times._open
    with NO_TIMES.phase('global_plan') as untimed:
        assert not hasattr(untimed, 'times')


def test_a_goals_compute_is_its_time_less_its_trials():
    """GoalTimes: the trials of the executor it wraps are timed (a trial that raises too)
    with the phase times at their start; compute_s is the goal's time less theirs."""
    clock = _Clock()
    times = GoalTimes(clock, started=-1.0)

    def trial(theta):
        clock.now += 3.0
        if theta is None:
            raise RuntimeError('the arm refused')
        return theta
    execute = times.trials(trial)
    with times.phase('global_plan'):
        clock.now += 0.5
    assert execute(1.0) == 1.0
    with pytest.raises(RuntimeError):
        execute(None)
    clock.now += 0.25
    assert times.spans == [(0.5, 3.5), (3.5, 6.5)]
    assert times.phases == [{'global_plan': 0.5}] * 2
    assert times.in_trials() == 6.0 and times.compute_s() == 1.0 + 0.5 + 0.25
    assert GoalTimes(clock).started == clock.now


def test_quick_bench_splits_each_goals_compute_by_phase(tmp_path, capsys):
    path = tmp_path / 'compute.json'
    assert main(['bench', 'compute', '--quick', '--json', str(path), '--plots',
                 str(tmp_path)]) == 0
    assert (tmp_path / 'compute_phases.png').stat().st_size > 0
    report = json.loads(path.read_text())
    assert report['phases'] == list(PHASES) + [OTHER] and report['clock'] == 'wall'
    assert [(g['robot'], g['scenario'], g['method'], g['mode']) for g in report['groups']] == [
        ('planar4', 'mild', 'ours', 'warm'), ('planar4', 'mild', 'plain', 'warm')]
    for group in report['groups']:
        rows = group['rows']
        assert len(rows) == 2
        assert [row['knowledge'] for row in rows] == [False, True]  # the first goal is stored
        for row in rows:
            assert row['converged'] and row['stored'] == ''
            named = sum(row['phases'][name] for name in PHASES)
            assert 0 < named <= row['compute_s'] + 1e-9 and row['phases'][OTHER] >= -1e-9
            assert 0 < row['compute_s'] < row['total_s'] <= row['wall_s'] and row['trial_s'] > 0
            assert row['compute_s'] + row['trial_s'] == pytest.approx(row['total_s'],
                                                                      abs=1e-9)
            assert row['robot_s'] == row['trials'] * row['T'] and row['T'] == 1.0
            assert row['method_compute_s'] <= row['compute_s']
            assert len(row['waits']) == row['trials'] + 1  # before each trial, after the last
            assert [w['before_trial'] for w in row['waits']] == list(
                range(1, row['trials'] + 1)) + [None]
            assert sum(w['compute_s'] for w in row['waits']) == pytest.approx(
                row['compute_s'], abs=1e-9)
            for name in report['phases']:
                assert sum(w['phases'][name] for w in row['waits']) == pytest.approx(
                    row['phases'][name], abs=1e-9)
                assert all(w['phases'][name] >= -1e-9 for w in row['waits'])
            assert row['phases']['knowledge_query'] > 0 and row['phases']['store'] > 0
            assert row['phases']['global_plan'] > 0
        ours = group['method'] == 'ours'
        for name in ('identification', 'validation', 'sensitivity'):  # plain identifies nothing
            assert (rows[0]['phases'][name] > 0) == ours
    assert len(report['summary']) == len(report['groups'])
    for entry, group in zip(report['summary'], report['groups']):
        goal = entry['per_goal']
        assert entry['goals'] == entry['converged'] == 2
        compute = [row['compute_s'] for row in group['rows']]
        assert goal['compute_s']['median'] == pytest.approx(np.median(compute))
        assert goal['compute_s']['median'] <= goal['compute_s']['p90'] <= max(compute)
        waits = sum(row['trials'] + 1 for row in group['rows'])
        assert entry['per_trial']['compute_s']['n'] == waits
        # the machine's speed before and after the group: a rollout takes milliseconds
        assert len(group['calibration_ms']) == 2 and entry['calibration_ms']['n'] == 2
        assert all(0.1 < ms < 100.0 for ms in group['calibration_ms'])
        assert entry['calibration_ms']['median'] == pytest.approx(
            np.median(group['calibration_ms']))
        rollouts = [c / (1e-3 * entry['calibration_ms']['median']) for c in compute]
        assert goal['compute_rollouts']['median'] == pytest.approx(np.median(rollouts))
        for part in ('per_goal', 'per_trial'):
            for name in report['phases']:
                stats = entry[part]['phases'][name]
                assert stats['median'] <= stats['p90'] + 1e-12
    table = format_summary(report)
    assert capsys.readouterr().out.count('planar4  mild') == 4  # two tables of two groups
    assert 'per trial' in table and 'ident' in table and 'calib [ms]' in table
    [engine] = report['engine']  # the MuJoCo engine beside mujoco.rollout, 3 trials
    assert engine['robot'] == 'planar4' and engine['trials'] == 3 and engine['steps'] == 1000
    assert engine['trial_ms'] > 0 and engine['rollout_ms'] > 0
    assert engine['ratio'] == pytest.approx(engine['trial_ms'] / engine['rollout_ms'])
    assert engine['final_q_difference_rad'] < 1e-9  # the same forces on the same model
    assert 'mujoco.rollout' in table


def test_the_engine_comparison_refuses_a_scenario_whose_forces_it_cannot_replay():
    with pytest.raises(ValueError, match='torque_noise'):
        engine_ratio('planar4.yaml', 'noisy_heavy', trials=1)
    with pytest.raises(ValueError, match='does not run on MuJoCo'):
        engine_ratio('planar4.yaml', 'mild', trials=1)


@pytest.mark.ros
@pytest.mark.slow
def test_the_jtc_arm_rows_are_the_learners_compute_over_ros_from_its_statuses(tmp_path):
    """planar4 on jtc_arm through the ROS system (bench arm's effort_friction), two goals in
    turn: each goal's compute is the learner's own (its time less its trials', from its
    statuses), split by the phases its statuses carry; the waits before each trial and
    after the last split that again."""
    path = tmp_path / 'compute.json'
    with ros_environment(2):
        assert main(['bench', 'compute', '--scenarios', 'jtc_arm', '--robots', 'planar4.yaml',
                     '--goals', '2', '--methods', 'ours', '--modes', 'warm',
                     '--engine-trials', '0', '--clock', 'cpu', '--json', str(path)]) == 0
    report = json.loads(path.read_text())
    group, = report['groups']
    assert (group['robot'], group['scenario'], group['method'], group['mode']) == (
        'planar4', 'jtc_arm', 'ours', 'warm')
    assert len(group['rows']) == 2
    for row in group['rows']:
        phases = row['phases']
        assert row['converged'] and row['trials'] >= 1 and row['robot_s'] == row['trials']
        # the method's compute, the query and the store, and the learner's bookkeeping
        assert row['compute_s'] >= (row['method_compute_s'] + phases['knowledge_query']
                                    + phases['store'])
        assert sum(w['compute_s'] for w in row['waits']) == pytest.approx(row['compute_s'])
        named = sum(phases[name] for name in PHASES)
        assert 0 < named <= row['compute_s'] + 1e-9
        assert phases['knowledge_query'] > 0 and phases['store'] > 0
        assert phases['global_plan'] > 0
        assert len(row['waits']) == row['trials'] + 1
        for name in PHASES:
            assert sum(w['phases'][name] for w in row['waits']) == pytest.approx(
                phases[name], abs=1e-9)
            assert all(w['phases'][name] >= -1e-9 for w in row['waits'])
        assert all(w['compute_s'] >= 0 for w in row['waits'])
        assert 0 < row['trial_s'] < row['total_s']
