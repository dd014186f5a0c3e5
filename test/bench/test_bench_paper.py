"""``paramlearn bench paper``: report structure and behaviour, against independent references.

The bench runs once (module fixture, modest random starts) through its CLI entry point.
"""

import argparse
import itertools
import json

import numpy as np
import pytest

from paramlearn_ros.bench import paper as bench_paper, plots
from paramlearn_ros.core.config import build_setup, node_parameters

pytestmark = pytest.mark.bench

REQUIRED_KEYS = ('goal', 'method', 'trials_feasible', 'trials_optimize', 'trials_total',
                 'model_iterations', 'compute_s', 'cost', 'endpoint_error', 'theta', 't',
                 'qdd', 'structure', 'T', 'q0', 'joint_names', 'paper_cost', 'reference_cost')
Q_DIAGONAL = np.array([4.0, 3.0, 2.0, 1.0])  # config/planar4.yaml cost_weights


@pytest.fixture(scope='module')
def bench_run(tmp_path_factory):
    directory = tmp_path_factory.mktemp('bench_paper')
    parser = argparse.ArgumentParser()
    bench_paper.add_arguments(parser)
    args = parser.parse_args(['--json', str(directory / 'report.json'),
                              '--plots', str(directory / 'plots'), '--random-starts', '8'])
    assert bench_paper.run(args) == 0
    return json.loads((directory / 'report.json').read_text()), directory / 'plots'


@pytest.fixture(scope='module')
def report(bench_run):
    return bench_run[0]


def _tasks(report, method):
    return [t for t in report['tasks'] if t['method'] == method]


def _planar_fk(q):
    """Closed-form tip of the planar arm with unit links."""
    angles = np.cumsum(q)
    return np.array([np.sum(np.cos(angles)), np.sum(np.sin(angles))])


def _trapezoid_cumulative(t, y):
    steps = np.diff(t)[:, None] * 0.5 * (y[1:] + y[:-1])
    return np.vstack([np.zeros((1, y.shape[1])), np.cumsum(steps, axis=0)])


@pytest.mark.slow
def test_every_goal_and_method_with_the_required_keys(report):
    pairs = {(tuple(t['goal']), t['method']) for t in report['tasks']}
    assert pairs == set(itertools.product(bench_paper.TABLE2_GOALS, bench_paper.METHODS))
    assert len(report['tasks']) == len(pairs)
    for task in report['tasks']:
        missing = [k for k in REQUIRED_KEYS if k not in task]
        assert not missing, missing
        n = len(task['joint_names'])
        t, qdd = np.array(task['t']), np.array(task['qdd'])
        assert qdd.shape == (int(round(task['T'] / 1e-3)) + 1, n)
        assert np.allclose(np.diff(t), 1e-3) and t[0] == 0 and np.isclose(t[-1], task['T'])
        assert len(task['theta']) == task['structure']['size'] * n
        assert task['trials_total'] == task['trials_feasible'] + task['trials_optimize']
        assert task['trials_total'] == len(task['learning_curve'])
        assert task['paper_cost'] > 0 and task['reference_cost'] > 0
    for key in ('theta0_endpoint', 'interpolation', 'summary', 'feasible_comparison'):
        assert key in report


def test_theta0_endpoint_matches_the_closed_form(report):
    theta0 = np.array(report['settings']['theta0']).reshape(4, 3)
    q0 = np.array(report['tasks'][0]['q0'])
    q_T = q0 + theta0 @ np.array([1 / 2, 1 / 6, 1 / 12])  # double integrals of 1, t, t^2
    assert np.allclose(report['theta0_endpoint'], _planar_fk(q_T), atol=1e-9)


def test_sampled_feedforward_integrates_to_the_measured_final_state(report):
    for task in report['tasks']:
        t, qdd = np.array(task['t']), np.array(task['qdd'])
        qd = _trapezoid_cumulative(t, qdd)
        q = np.array(task['q0']) + _trapezoid_cumulative(t, qd)
        assert np.allclose(q[-1], task['q_final'], atol=1e-5)
        assert np.allclose(_planar_fk(np.array(task['q_final'])), task['endpoint'], atol=1e-9)
        cost = 0.5 * np.trapezoid(qdd ** 2 @ Q_DIAGONAL, t)
        assert cost == pytest.approx(task['cost'], rel=1e-5)


def test_ours_meets_the_goal_and_costs_no_more_than_the_paper_method(report):
    paper = {tuple(t['goal']): t for t in _tasks(report, 'paper')}
    for method in ('ours_cold', 'ours_warm'):
        for task in _tasks(report, method):
            assert task['converged']
            assert task['endpoint_error'] < 1e-3
            assert task['cost'] <= paper[tuple(task['goal'])]['cost']
    assert report['summary']['ours_cost_le_paper_method']


def test_warm_start_needs_less_model_work_than_cold(report):
    cold = sum(t['model_iterations'] for t in _tasks(report, 'ours_cold'))
    warm = sum(t['model_iterations'] for t in _tasks(report, 'ours_warm'))
    assert warm < cold
    for task in _tasks(report, 'ours_warm'):
        others = {tuple(g) for g in task['knowledge_goals']}
        assert tuple(task['goal']) not in others and len(others) == 4


def test_paper_method_reaches_feasibility_then_projects(report):
    for task in _tasks(report, 'paper'):
        curve = task['learning_curve']
        first_feasible = next(r['trial'] for r in curve if r['J_f'] < 1e-4)
        assert task['trials_feasible'] == first_feasible
        assert curve[-1]['J_f'] < 1e-4
        assert task['model_iterations'] >= 1
        assert task['cost'] < curve[first_feasible - 1]['J_c']


def test_weighted_interpolation_beats_the_unweighted(report):
    interp = report['interpolation']
    assert interp['weighted']['error'] < interp['unweighted']['error']
    cold = _tasks(report, 'ours_cold')
    goals = np.array([t['goal'] for t in cold])
    thetas = np.array([t['theta'] for t in cold])
    alpha = 1.0 / np.sum((goals - interp['goal']) ** 2, axis=1)  # eqn (11), 1 / d^2
    assert np.allclose(interp['weighted']['theta'], alpha @ thetas / alpha.sum())
    assert np.allclose(interp['unweighted']['theta'], thetas.mean(axis=0))
    endpoint = np.array(interp['weighted']['endpoint'])
    assert np.linalg.norm(endpoint - interp['goal']) == pytest.approx(
        interp['weighted']['error'])
    for key in ('ours_from_estimate', 'ours_from_theta0'):
        assert interp[key]['converged'] and interp[key]['endpoint_error'] < 1e-3


def test_feasible_operators_compared_per_goal(report):
    rows = report['feasible_comparison']
    assert [tuple(r['goal']) for r in rows] == list(bench_paper.TABLE2_GOALS)
    paper = {tuple(t['goal']): t for t in _tasks(report, 'paper')}
    for row in rows:
        for method in ('gradient', 'pinv', 'damped'):
            assert row[method]['converged'] and row[method]['trials'] >= 1
        assert row['gradient']['trials'] == paper[tuple(row['goal'])]['trials_feasible']


def test_plots_are_written(bench_run):
    _, directory = bench_run
    names = ('fig4_learning_curve.png', 'fig3_configurations.png', 'ours_accelerations.png')
    for name in names:
        data = (directory / name).read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and len(data) > 1000


def test_table_lists_every_goal_and_the_interpolation(report):
    table = bench_paper.format_table(report)
    for goal in bench_paper.TABLE2_GOALS:
        assert f'[{goal[0]:g}, {goal[1]:g}]' in table
    assert f"({report['interpolation']['weighted']['error']:.3f})" in table


def test_chain_points_follow_the_urdf_links():
    setup = build_setup(node_parameters('planar4.yaml', 'learner'))
    q = np.array([0.3, -1.1, 0.7, 2.0])
    angles = np.cumsum(q)
    links = np.stack([np.cos(angles), np.sin(angles)], axis=1)  # unit links
    expected = np.vstack([np.zeros(2), np.cumsum(links, axis=0)])
    assert np.allclose(plots.chain_points(setup.robot, q), expected, atol=1e-12)
