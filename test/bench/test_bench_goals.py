"""``paramlearn bench goals`` on three planar4 goals (one on the model, one under ``mild``,
one on the model with a noisy endpoint sensor), scenarios from a ``--scenarios`` file.

The executed trajectories are checked against closed forms: the planar forward
kinematics of the recorded final joints, and on the model the monomial feedforward
u_i(t) = theta_i0 + theta_i1 t + theta_i2 t^2 that computed torque turns into qdd.
"""

import argparse
import json

import numpy as np
import pytest

from core_fixtures import paper_setup, planar_fk
from paramlearn_ros.bench import goals as bench_goals
from paramlearn_ros.cli.commands import System
from ros_fixtures import ros_environment

pytestmark = [pytest.mark.bench, pytest.mark.ros]

TOLERANCE = 1e-4  # endpoint_tolerance of config/planar4.yaml [m]
GOALS_CSV = 'x,y,scenario\n2.0,1.5,\n1.7,1.6,mild\n1.5,1.2,sensed\n'
SENSOR_SIGMA = 2e-5  # [m] endpoint noise per axis of the scenario 'sensed'
SCENARIOS_YAML = f"""
mild: {{mass_scale: 1.1, tip_payload: 0.2, viscous_friction: 0.05}}
sensed: {{endpoint_noise: {SENSOR_SIGMA:.1e}, noise_seed: 5}}
"""


def _run(tmp_path, csv_text, config='planar4.yaml', scenarios=SCENARIOS_YAML, method='ours'):
    goals = tmp_path / 'goals.csv'
    goals.write_text(csv_text)
    scenarios_file = tmp_path / 'scenarios.yaml'
    scenarios_file.write_text(scenarios)
    parser = argparse.ArgumentParser()
    bench_goals.add_arguments(parser)
    args = parser.parse_args(['--config', config, '--goals', str(goals), '--json',
                              str(tmp_path / 'goals.json'), '--log-dir',
                              str(tmp_path / 'logs'), '--settle', '0',
                              '--scenarios', str(scenarios_file), '--method', method])
    return bench_goals.run(args), tmp_path / 'goals.json'


@pytest.fixture(scope='module')
def report(tmp_path_factory):
    with ros_environment(2):
        code, path = _run(tmp_path_factory.mktemp('bench_goals'), GOALS_CSV)
    assert code == 0
    return json.loads(path.read_text())


def _exactly_sensed(report):
    """The entries whose sensors are exact (every scenario but 'sensed')."""
    return [entry for entry in report['goals'] if entry['scenario'] != 'sensed']


def _monomial_feedforward(theta, t, joints, size):
    """u(t) per joint from theta ordered joint by joint (the paper's eqn 6)."""
    coefficients = np.asarray(theta).reshape(joints, size)
    return np.stack([np.polynomial.polynomial.polyval(t, c) for c in coefficients], axis=1)


@pytest.mark.slow
def test_every_goal_in_file_order_with_the_required_fields(report):
    assert [g['goal'] for g in report['goals']] == [[2.0, 1.5], [1.7, 1.6], [1.5, 1.2]]
    assert [g['scenario'] for g in report['goals']] == ['', 'mild', 'sensed']
    assert report['method'] == 'ours' and report['scenarios_file'].endswith('scenarios.yaml')
    for entry in report['goals']:
        for key in ('goal', 'state', 'trials', 'model_iterations', 'compute_s', 'cost',
                    'endpoint_error', 'true_endpoint_error', 'history', 'theta', 't', 'q',
                    'qdd', 'joint_names'):
            assert key in entry, key
        assert entry['state'] == 'converged'
        assert entry['trials'] == entry['feedforwards'] >= 1
        assert entry['model_iterations'] > 0 and entry['compute_s'] > 0
        assert entry['joint_names'] == list(paper_setup().robot.joint_names)


def test_the_measured_endpoint_is_the_tip_of_the_recorded_final_joints(report):
    for entry in _exactly_sensed(report):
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
        if entry['scenario'] in ('', 'sensed'):  # the model's dynamics
            assert deviation < 1e-6
        else:
            assert deviation > 1e-2  # heavier links, a payload and friction


def test_history_has_the_measured_and_true_error_and_cost_of_every_trial(report):
    setup = paper_setup()
    for entry in report['goals']:
        history = entry['history']
        assert [h['trial'] for h in history] == list(range(1, entry['trials'] + 1))
        assert history[-1]['endpoint_error'] == entry['endpoint_error']
        assert history[-1]['true_endpoint_error'] == entry['true_endpoint_error']
        problem = setup.problem(entry['goal'])
        assert history[-1]['cost'] == pytest.approx(
            setup.criterion(problem).value(np.array(entry['theta'])), rel=1e-9)
        true_error = np.linalg.norm(np.array(entry['true_endpoint']) - entry['goal'])
        assert entry['true_endpoint_error'] == pytest.approx(true_error)
    for entry in _exactly_sensed(report):  # exact sensors: the truth is what was measured
        for trial in entry['history']:
            assert trial['true_endpoint_error'] == pytest.approx(trial['endpoint_error'],
                                                                 abs=1e-12)


def test_a_noisy_endpoint_sensor_is_measured_apart_from_the_truth(report):
    sensed = next(entry for entry in report['goals'] if entry['scenario'] == 'sensed')
    gap = np.linalg.norm(np.array(sensed['endpoint']) - sensed['true_endpoint'])
    assert 1e-7 < gap < 6 * SENSOR_SIGMA


def test_summary_counts_and_statistics(report):
    summary = report['summary']
    assert summary['all']['goals'] == summary['all']['converged'] == 3
    assert summary['all']['trials']['count'] == 3
    assert summary['all']['trials']['max'] == max(g['trials'] for g in report['goals'])
    assert set(summary['scenarios']) == {'config', 'mild', 'sensed'}
    assert summary['scenarios']['mild']['goals'] == 1
    assert summary['all']['true_endpoint_error']['count'] == 3


def test_overrides_carry_the_scenario_and_the_method():
    scenario = {'coulomb_friction': [0.5, 0.5, 0.5, 0.5], 'engine': 'mujoco'}
    overrides = bench_goals.system_overrides(scenario, 'plain')
    assert overrides['simulator'] == {**scenario, 'record_period': bench_goals.RECORD_PERIOD}
    assert overrides['learner'] == {'method': 'plain'}
    assert 'learner' not in bench_goals.system_overrides({})


def test_a_system_tells_the_learner_its_endpoint_sensor_sigma_unless_set():
    sensed = bench_goals.system_overrides({'endpoint_noise': 1e-4}, 'ours')
    assert System('planar4.yaml', sensed).overrides['learner'] == {'method': 'ours',
                                                                   'endpoint_noise': 1e-4}
    chosen = {**sensed, 'learner': {'endpoint_noise': 3e-4}}
    assert System('planar4.yaml', chosen).overrides['learner'] == {'endpoint_noise': 3e-4}
    exact = System('planar4.yaml', bench_goals.system_overrides({'mass_scale': 1.1}))
    assert 'learner' not in exact.overrides
    assert exact.overrides['knowledge_store']['goal_radius'] == 0.0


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


@pytest.mark.parametrize('scenarios, message', [
    (SCENARIOS_YAML, 'unknown scenario'), ('stormy: {wind: 3.0}\n', 'unknown keys'),
    ('stormy: {encoder_noise: -1.0}\n', 'encoder_noise must be >= 0')])
def test_an_unknown_or_bad_scenario_fails_before_any_node_starts(tmp_path, scenarios, message):
    with pytest.raises(ValueError, match=message):
        _run(tmp_path, 'x,y,scenario\n1.0,1.0,stormy\n', scenarios=scenarios)
    assert not (tmp_path / 'logs').exists()


REAL_ROBOT_YAML = """
real: {coulomb_friction: 0.5, link_scale: 1.02, encoder_noise: 1.0e-5,
       endpoint_noise: 2.0e-5, torque_noise: 0.01, noise_seed: 7}
"""


@pytest.mark.slow
def test_ours_learns_a_robot_with_coulomb_friction_a_link_error_and_noisy_sensors(tmp_path):
    """Through the nodes, judged by the simulator's ground truth (the learner sees only its
    noisy measurements): effects outside the model's own span."""
    with ros_environment(2):
        code, path = _run(tmp_path, 'x,y,scenario\n1.5,1.2,real\n', scenarios=REAL_ROBOT_YAML)
    entry = json.loads(path.read_text())['goals'][0]
    assert code == 0 and entry['state'] == 'converged', entry['reason']
    assert entry['true_endpoint_error'] < 3 * TOLERANCE
    assert entry['trials'] <= 6


class _Arrivals:
    """What bench_goals._run_goal reads of bench_ros.Arrivals: messages by kind and key."""

    def __init__(self):
        self.messages = {kind: {} for kind in ('feedforward', 'record', 'endpoint', 'truth')}

    def have(self, key, kinds):
        return all(key in self.messages[kind] for kind in kinds)

    def forget(self, key):
        for messages in self.messages.values():
            messages.pop(key, None)


class _Client:
    """A learner client whose goal ran two trials, the first one's endpoint reply lost."""

    def __init__(self, arrivals, names):
        self.arrivals, self.names = arrivals, names

    def send_goal(self, goal, timeout, on_status):
        from builtin_interfaces.msg import Time
        from paramlearn_ros.nodes.ros_common import trajectory_message
        from paramlearn_ros.nodes.ros_messages import point_message
        zeros = np.zeros((2, len(self.names)))
        for k, key in enumerate(('1.000000001', '1.000000002')):
            stamp = Time(sec=1, nanosec=k + 1)
            self.arrivals.messages['feedforward'][key] = None
            self.arrivals.messages['truth'][key] = point_message([2.0, 1.5 + k * 1e-5], '',
                                                                 stamp)
            if k:  # the first trial's endpoint and record never arrived
                self.arrivals.messages['endpoint'][key] = point_message([2.0, 1.5], '', stamp)
                self.arrivals.messages['record'][key] = trajectory_message(
                    self.names, [0.0, 1.0], zeros, zeros, zeros, stamp, effort=zeros)
        return {'state': 'converged', 'trials': 2, 'cost': 1.0}

    def spin_until(self, condition, timeout):
        return condition()


def test_a_lost_reply_is_counted_and_its_errors_are_nan_not_a_crash():
    names = paper_setup().robot.joint_names
    arrivals = _Arrivals()
    entry = bench_goals._run_goal(_Client(arrivals, names), arrivals, [2.0, 1.5], names,
                                  ('x', 'y'), 5.0)
    assert entry['lost_replies'] == 1 and entry['state'] == 'converged'
    first, second = entry['history']
    assert np.isnan(first['endpoint_error']) and first['true_endpoint_error'] == 0.0
    assert second['endpoint_error'] == 0.0
    assert entry['true_endpoint_error'] == pytest.approx(1e-5)
    summary = bench_goals.summarize([entry, dict(entry, true_endpoint_error=float('nan'))])
    assert summary['lost_replies'] == 2 and summary['true_endpoint_error']['count'] == 1
