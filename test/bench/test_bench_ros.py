"""``paramlearn bench ros`` on a small scale: the report's structure and its consistency.

The figures themselves are the benchmark's business; here the synthetic store is checked
against the closed-form endpoint of the monomial structure, and the report against itself.
"""

import argparse
import json

import numpy as np
import pytest

from core_fixtures import paper_setup, planar_fk
from paramlearn_ros.bench import ros as bench_ros
from ros_fixtures import ros_environment

pytestmark = [pytest.mark.bench, pytest.mark.ros]

STORE_SIZE = 300


def test_synthetic_tasks_reach_their_goals_on_the_model():
    setup = paper_setup()
    T, n = setup.structure.T, setup.robot.nq
    tasks = list(bench_ros.synthetic_tasks(setup, 20, seed=4))
    for task in tasks:
        theta = task.theta.reshape(n, setup.structure.size)
        # q_T = q0 + int int (th0 + th1 t + th2 t^2) = q0 + th0 T^2/2 + th1 T^3/6 + th2 T^4/12
        q_final = setup.q0 + theta @ np.array([T ** 2 / 2, T ** 3 / 6, T ** 4 / 12])
        np.testing.assert_allclose(planar_fk(q_final), task.goal, atol=1e-9)
        assert task.trials == 0 and task.cost >= 0  # the first: the zero-effort posture
    assert len({tuple(t.goal) for t in tasks}) == len(tasks)


def test_statistics_against_numpy():
    values = [3.0, 1.0, 2.0, 10.0]
    stats = bench_ros.statistics(values)
    assert stats == {'median': 2.5, 'p90': pytest.approx(np.percentile(values, 90)),
                     'p99': pytest.approx(np.percentile(values, 99)), 'mean': 4.0, 'min': 1.0,
                     'max': 10.0, 'count': 4}
    assert bench_ros.statistics([]) == {'count': 0}


@pytest.fixture(scope='module')
def report(tmp_path_factory):
    directory = tmp_path_factory.mktemp('bench_ros')
    parser = argparse.ArgumentParser()
    bench_ros.add_arguments(parser)
    args = parser.parse_args(['--json', str(directory / 'ros.json'), '--parts',
                              'round_trip,query', '--trials', '5', '--store-size',
                              str(STORE_SIZE), '--queries', '10', '--work-dir',
                              str(directory / 'work')])
    with ros_environment(4):
        assert bench_ros.run(args) == 0
    return json.loads((directory / 'ros.json').read_text())


@pytest.mark.slow
@pytest.mark.parametrize('part, scenario',
                         [('round_trip', 'model'), ('round_trip_mujoco', 'mujoco')])
def test_round_trip_report_is_consistent(report, part, scenario):
    trip = report[part]
    assert trip['scenario'] == scenario
    assert trip['round_trip_ms']['count'] == 5
    assert trip['knots'] == 101 and trip['record_points'] == 101  # 10 ms knots and record
    assert trip['round_trip_ms']['p90'] >= trip['round_trip_ms']['median'] > 0
    # every part of a round trip is inside it
    assert trip['round_trip_ms']['min'] >= trip['simulate_ms']['min'] > 0
    assert trip['real_time_factor']['max'] == pytest.approx(
        1e3 * trip['T_s'] / trip['simulate_ms']['min'])
    side = trip.get('beside_rollout')  # MuJoCo's own loop on the same model, same run
    assert (side is not None) == (scenario == 'mujoco')
    if side:
        assert side['trials'] == 5 and side['scenario'] == 'mujoco'
        assert side['final_q_difference_rad'] < 1e-9


def test_query_report_counts_the_store_and_its_index(report):
    query = report['query']
    assert query['tasks'] == STORE_SIZE
    # the index: goals (2), thetas (12) and ids, float64 / int64, per task
    assert query['index_bytes'] == STORE_SIZE * 8 * (2 + paper_setup().structure.dim + 1)
    assert query['rss_kB'] > query['index_bytes'] / 1024
    assert query['query_ms']['count'] == 10


def test_targets_name_what_was_measured(report):
    targets = report['targets']
    assert set(targets) == {'round_trip_median_ms', 'real_time_factor_median',
                            'round_trip_mujoco_median_ms', 'real_time_factor_mujoco_median',
                            'trial_mujoco_over_rollout', 'round_trip_mujoco_beyond_rollout_ms',
                            'query_median_ms', 'query_p99_ms', 'store_rss_MiB', 'store_ready_s'}
    assert targets['store_rss_MiB']['measured'] == report['query']['rss_kB'] / 1024
    assert targets['real_time_factor_mujoco_median']['measured'] == \
        report['round_trip_mujoco']['real_time_factor']['median']
    mujoco = report['round_trip_mujoco']
    assert targets['round_trip_mujoco_beyond_rollout_ms']['measured'] == pytest.approx(
        mujoco['round_trip_ms']['median'] - mujoco['beside_rollout']['rollout_ms'])
    for name, check in targets.items():
        assert check['met'] == (check['measured'] >= check['target']
                                if name.startswith('real_time_factor')
                                else check['measured'] <= check['target'])


@pytest.mark.slow
def test_cli_part_times_each_command_against_its_targets(tmp_path):
    parser = argparse.ArgumentParser()
    bench_ros.add_arguments(parser)
    args = parser.parse_args(['--json', str(tmp_path / 'cli.json'), '--parts', 'cli',
                              '--cli-runs', '2', '--work-dir', str(tmp_path / 'work')])
    with ros_environment(4):
        assert bench_ros.run(args) == 0
    report = json.loads((tmp_path / 'cli.json').read_text())
    for part in ('goal_wait', 'query', 'help'):
        timing = report['cli'][part]
        assert len(timing['runs']) == 2 and timing['min_s'] <= timing['median_s'] \
            <= timing['max_s']
    assert set(report['targets']) == {'cli_goal_wait_median_s', 'cli_goal_wait_max_s',
                                      'cli_query_median_s', 'cli_query_max_s'}
    check = report['targets']['cli_query_max_s']
    assert check['measured'] == report['cli']['query']['max_s'] and check['target'] == 1.0


@pytest.mark.slow
def test_load_part_reports_one_final_status_per_goal_and_every_query(tmp_path):
    parser = argparse.ArgumentParser()
    bench_ros.add_arguments(parser)
    args = parser.parse_args(['--json', str(tmp_path / 'load.json'), '--parts', 'load',
                              '--burst', '40', '--load-rate', '20', '--load-seconds', '1',
                              '--work-dir', str(tmp_path / 'work')])
    with ros_environment(4):
        assert bench_ros.run(args) == 0
    report = json.loads((tmp_path / 'load.json').read_text())
    load = report['load']
    for name, goals in (('burst', 40), ('stream', 20)):
        assert load[name]['goals'] == goals == sum(load[name]['states'].values())
        assert load[name]['without_one_final_status'] == 0
        assert set(load[name]['states']) <= {'converged', 'rejected'}
    assert load['queries']['queries'] == 20 and load['queries']['unanswered'] == 0
    assert load['queries']['latency_ms']['count'] == 20
    targets = report['targets']
    assert targets['burst_goals_without_one_final_status'] == {'measured': 0, 'target': 0,
                                                               'met': True}
    assert targets['load_query_p99_ms']['measured'] == load['queries']['p99_ms']


@pytest.mark.slow
def test_store_sizes_run_the_query_part_at_each_size_and_plot_them(tmp_path):
    parser = argparse.ArgumentParser()
    bench_ros.add_arguments(parser)
    args = parser.parse_args(['--json', str(tmp_path / 'ros.json'), '--parts', 'query',
                              '--store-sizes', '200,50', '--queries', '5', '--plots',
                              str(tmp_path / 'plots'), '--work-dir', str(tmp_path / 'work')])
    with ros_environment(4):
        assert bench_ros.run(args) == 0
    report = json.loads((tmp_path / 'ros.json').read_text())
    scaling = report['store_scaling']
    assert scaling['empty']['tasks'] == 0 and scaling['empty']['query_ms'] == {'count': 0}
    assert [run['tasks'] for run in scaling['sizes']] == [50, 200]
    for run in scaling['sizes']:
        assert run['memory_per_task_B'] == pytest.approx(
            1024 * (run['rss_kB'] - scaling['empty']['rss_kB']) / run['tasks'])
        assert run['index_bytes_per_task'] == 8 * (2 + paper_setup().structure.dim + 1)
        assert run['query_ms']['count'] == 5
    assert report['query'] == scaling['sizes'][-1]  # the targets are judged at the largest
    assert report['targets']['store_ready_s']['measured'] == \
        scaling['sizes'][-1]['start_to_ready_s']
    plot = tmp_path / 'plots' / 'store_scaling.png'
    assert scaling['plot'] == str(plot) and plot.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
