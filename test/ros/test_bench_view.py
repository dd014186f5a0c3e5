"""``paramlearn bench view`` in a reduced form: one goal learned first, then a block without
the view and a block with the page open in headless Chromium, 4 s each.

The report's structure is asserted, and that its frame rate, draw latency and round-trip
figures are measured (finite, positive); the targets themselves are the bench's to judge
(a shared 2-core machine renders the page in software)."""

import json
import math

import pytest

from paramlearn_ros.bench import view as bench_view
from ros_fixtures import ros_environment

pytestmark = [pytest.mark.ros, pytest.mark.slow, pytest.mark.bench]

OFFSET = 2  # this module's ROS domain offset
BLOCK_S = 4.0  # [s] a block: a few trials at 1 trial/s


def _positive(value):
    return isinstance(value, float) and math.isfinite(value) and value > 0.0


@pytest.fixture(scope='module')
def report(tmp_path_factory):
    files = tmp_path_factory.mktemp('bench_view')
    with ros_environment(OFFSET):
        report = bench_view.measure(conditions=('without', 'page'), rounds=1,
                                    block_seconds=BLOCK_S, warm_up=1, work_dir=files)
    path = files / 'report.json'
    assert bench_view.finish(report, path, bench_view.print_summary) in (0, 1)
    return json.loads(path.read_text()), files


def test_report_structure(report):
    report, files = report
    assert report['conditions'] == ['without', 'page']
    assert [b['condition'] for b in report['blocks']] == ['without', 'page']
    for block in report['blocks']:
        assert block['wall_s'] >= BLOCK_S
        assert block['trials'] == sum(g['trials'] for g in block['goals']) >= 1
        assert len(block['trial_ms']) == block['trials']  # one time per trial
        assert all(g['state'] == 'converged' for g in block['goals'])
    page = report['blocks'][1]
    assert page['frames'] >= 1 and len(page['fps_windows']) >= int(BLOCK_S) - 1
    assert set(page['cpu_share']) == {'view', 'browser'}
    assert len(page['draw_ms']) >= 1  # the trials of the block drawn by the view
    assert set(report['targets']) == {'fps_median', 'draw_latency_max_ms',
                                      'round_trip_median_change_page'}
    for check in report['targets'].values():
        assert set(check) == {'measured', 'target', 'met'}
    assert (files / 'view_2.log').is_file() and (files / 'up.log').is_file()


def test_figures_measured(report):
    report, _ = report
    fps = report['fps']
    assert _positive(fps['mean'])
    assert math.isfinite(fps['median']) and fps['median'] >= 0.0
    assert 0.0 <= fps['worst_window'] <= fps['median']
    draw = report['draw_latency_ms']
    assert _positive(draw['median']) and draw['max'] >= draw['median']
    for name in ('without', 'page'):
        trip = report['round_trip'][name]
        assert _positive(trip['trial_ms']['median'])
        assert trip['trial_ms']['p90'] >= trip['trial_ms']['median']
        assert _positive(trip['trial_rate'])
    assert math.isfinite(report['round_trip']['difference']['page_trial_median_ms'])
