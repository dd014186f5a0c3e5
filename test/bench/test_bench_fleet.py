"""``paramlearn bench fleet`` end to end, small: two robots on a throwaway PostgreSQL, one goal
each per phase, the database stopped for 3 s mid-phase: every
acknowledged task is a row, none twice, none left pending; and the store phase on 200
synthetic tasks of a database of its own, with the lag of another store's writes."""

import json

import pytest

from paramlearn_ros.cli import main as cli
from ros_fixtures import ros_environment

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.bench]

OFFSET = 4  # this module's ROS domain offset (modules run one after the other)


def test_bench_fleet_loses_and_duplicates_nothing_over_an_outage(tmp_path):
    report_path = tmp_path / 'fleet.json'
    with ros_environment(OFFSET):
        code = cli.main(['bench', 'fleet', '--robots', '2', '--goals', '1', '--outage-s', '3',
                         '--outage-after', '1', '--outage-goals', '1', '--store-size', '200',
                         '--queries', '50', '--lag-writes', '5', '--json', str(report_path),
                         '--log-dir', str(tmp_path / 'logs')])
    assert code == 0
    report = json.loads(report_path.read_text())
    assert report['cold']['converged'] == 1
    assert report['carry_over']['trials']['count'] == 1
    assert report['queries']['tasks'] == 2
    assert report['queries']['in_process_ms']['count'] == 40
    outage = report['outage']
    assert outage['restarted_at_s'] - outage['stopped_at_s'] >= 3.0
    integrity = report['integrity']
    assert integrity['lost'] == integrity['duplicated'] == integrity['pending_in_outboxes'] == 0
    assert outage['goals'] == 2
    assert integrity['acknowledged'] == integrity['rows'] == 4
    store = report['store']
    assert store['tasks'] == 200 and store['ros_service_ms']['count'] == 50
    assert store['in_process_ms']['count'] == 50
    assert set(store['met']) == {'ready_s', 'query_p99_ms'}
    assert store['listening']  # its queries made no round trip to the server
    for lag in store['notify_lag_ms'].values():  # another store's writes all answered
        assert lag['count'] == 5
