"""``paramlearn bench goals`` on two planar4 goals (one on the model, one under ``mild``).

The executed trajectories are checked against closed forms: the planar forward
kinematics of the recorded final joints, and on the model the monomial feedforward
u_i(t) = theta_i0 + theta_i1 t + theta_i2 t^2 that computed torque turns into qdd.
"""

import argparse
import json

import numpy as np
import pytest

from core_fixtures import paper_setup, planar_fk
from paramlearn_ros import bench_goals
from ros_fixtures import ros_environment

TOLERANCE = 1e-4  # endpoint_tolerance of config/planar4.yaml [m]
GOALS_CSV = 'x,y,scenario\n2.0,1.5,\n1.7,1.6,mild\n'


def _run(tmp_path, csv_text, config='planar4.yaml'):
    goals = tmp_path / 'goals.csv'
    goals.write_text(csv_text)
    parser = argparse.ArgumentParser()
    bench_goals.add_arguments(parser)
    args = parser.parse_args(['--config', config, '--goals', str(goals), '--json',
                              str(tmp_path / 'goals.json'), '--log-dir',
                              str(tmp_path / 'logs'), '--settle', '0'])
    return bench_goals.run(args), tmp_path / 'goals.json'


@pytest.fixture(scope='module')
def report(tmp_path_factory):
    with ros_environment(2):
        code, path = _run(tmp_path_factory.mktemp('bench_goals'), GOALS_CSV)
    assert code == 0
    return json.loads(path.read_text())


def _monomial_feedforward(theta, t, joints, size):
    """u(t) per joint from theta ordered joint by joint (DESIGN.md §1, eqn 6)."""
    coefficients = np.asarray(theta).reshape(joints, size)
    return np.stack([np.polynomial.polynomial.polyval(t, c) for c in coefficients], axis=1)


def test_every_goal_in_file_order_with_the_required_fields(report):
    assert [g['goal'] for g in report['goals']] == [[2.0, 1.5], [1.7, 1.6]]
    assert [g['scenario'] for g in report['goals']] == ['', 'mild']
    for entry in report['goals']:
        for key in ('goal', 'state', 'trials', 'model_iterations', 'compute_s', 'cost',
                    'endpoint_error', 'theta', 't', 'q', 'qdd', 'joint_names'):
            assert key in entry, key
        assert entry['state'] == 'converged'
        assert entry['trials'] == entry['feedforwards'] >= 1
        assert entry['model_iterations'] > 0 and entry['compute_s'] > 0
        assert entry['joint_names'] == list(paper_setup().robot.joint_names)


def test_the_measured_endpoint_is_the_tip_of_the_recorded_final_joints(report):
    for entry in report['goals']:
        q = np.array(entry['q'])
        np.testing.assert_allclose(planar_fk(q[-1]), entry['endpoint'], atol=1e-9)
        error = np.linalg.norm(np.array(entry['endpoint']) - entry['goal'])
        assert entry['endpoint_error'] == pytest.approx(error) and error < TOLERANCE


def test_trajectories_every_millisecond_from_the_initial_state(report):
    setup = paper_setup()
    for entry in report['goals']:
        t, q, qdd = (np.array(entry[k]) for k in ('t', 'q', 'qdd'))
        np.testing.assert_allclose(t, np.linspace(0.0, setup.structure.T, 1001), atol=1e-9)
        assert q.shape == qdd.shape == (1001, setup.robot.nq)
        np.testing.assert_allclose(q[0], setup.q0, atol=1e-12)


def test_on_the_model_qdd_is_the_feedforward_and_under_mild_it_is_not(report):
    setup = paper_setup()
    s = setup.structure
    for entry in report['goals']:
        t, qdd = np.array(entry['t']), np.array(entry['qdd'])
        # the torque of step k is held over [t_k, t_k + 1 ms]: compare at mid-step
        u = _monomial_feedforward(entry['theta'], t[:-1] + 0.5e-3, setup.robot.nq, s.size)
        deviation = np.max(np.abs(qdd[:-1] - u)) / np.max(np.abs(u))
        if entry['scenario'] == '':
            assert deviation < 1e-6
        else:
            assert deviation > 1e-2  # heavier links, a payload and friction


def test_summary_counts_and_statistics(report):
    summary = report['summary']
    assert summary['all']['goals'] == summary['all']['converged'] == 2
    assert summary['all']['trials']['count'] == 2
    assert summary['all']['trials']['max'] == max(g['trials'] for g in report['goals'])
    assert set(summary['scenarios']) == {'config', 'mild'}
    assert summary['scenarios']['mild']['goals'] == 1


@pytest.mark.parametrize('csv_text, message', [
    ('x,scenario\n1.0,\n', "no column ['y']"),
    ('x,y,z\n1.0,1.0,0.5\n', 'not a task axis'),
    ('x,y,colour\n1.0,1.0,red\n', 'unknown columns'),
    ('x,y\n1.0,nan\n', 'finite'),
    ('x,y\n', 'no goals'),
])
def test_goal_files_that_do_not_fit_the_configuration_are_refused(tmp_path, csv_text,
                                                                  message):
    path = tmp_path / 'goals.csv'
    path.write_text(csv_text)
    with pytest.raises(ValueError, match=message.replace('[', r'\[').replace(']', r'\]')):
        bench_goals.read_goals(path, ('x', 'y'))


def test_an_unknown_scenario_fails_before_any_node_starts(tmp_path):
    with pytest.raises(ValueError, match='unknown scenario'):
        _run(tmp_path, 'x,y,scenario\n1.0,1.0,stormy\n')
    assert not (tmp_path / 'logs').exists()
