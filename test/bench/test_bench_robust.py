"""bench robust: its runs measure the true error, its summary and table follow the runs."""

import numpy as np
import pytest

from core_fixtures import paper_setup
from paramlearn_ros.core.sim.closed_loop import ControllerSettings
from paramlearn_ros.bench.robust import (NOISY_TOLERANCE, TOLERANCE, case_tolerance,
                                         format_summary, optimum_note, plot_trials, run_method,
                                         summarize)
from paramlearn_ros.core.sim.true_robot import TrueRobot

pytestmark = pytest.mark.bench


@pytest.mark.slow
def test_runs_count_trials_to_the_true_error():
    setup = paper_setup()
    settings = ControllerSettings(setup.robot)
    true_robot = TrueRobot.from_scenario(setup.robot, {'link_scale': 1.02})
    problem = setup.problem((2.0, 1.0))
    for method in ('ours', 'plain'):
        run = run_method(method, problem, setup.criterion(problem), settings, true_robot)
        assert run['crash'] is None and run['converged']
        assert len(run['true_errors']) == run['trials'] > 1  # the links fool trial 1
        first = [k + 1 for k, e in enumerate(run['true_errors']) if e < 1e-4][0]
        assert run['trials_to_0.0001'] == first and run['true_error'] < 1e-4
        assert run['trials_to_0.001'] <= first
        assert run['tolerance'] == 1e-4 and run['trials_to_tolerance'] == first
        # the measured endpoint is the true one here (no sensor noise)
        assert np.isclose(run['measured_error'], run['true_error'])


def test_the_true_optimum_is_said_not_computable_where_it_is_not():
    assert optimum_note({'coulomb_friction': 0.5, 'link_scale': 1.02}) == ''
    assert optimum_note({'torque_lag': 0.01}) == ''  # the sensitivity models a lag
    assert 'torque_delay' in optimum_note({'torque_delay': 0.01})
    assert 'MuJoCo' in optimum_note({'engine': 'mujoco'})


def test_a_noisy_sensor_sets_the_tolerance_in_sigmas():
    assert case_tolerance({}) == TOLERANCE
    assert case_tolerance({'endpoint_noise': 1e-6}) == TOLERANCE
    assert case_tolerance({'endpoint_noise': 1e-4}) == NOISY_TOLERANCE * 1e-4


def _run(trials_to, converged=True):
    return {'converged': converged, 'crash': None, 'trials': trials_to or 40,
            'tolerance': 1e-4, 'trials_to_tolerance': trials_to,
            'true_error': 5e-5 if trials_to else 2e-3}


def test_summary_and_table(tmp_path):
    rows = [{'robot': 'planar4', 'case': 'mild', 'goal': [2.0, 1.5], 'cost_gap': 0.01,
             'true_optimum_note': '', 'runs': {'ours': _run(2), 'plain': _run(5)}},
            {'robot': 'planar4', 'case': 'mild', 'goal': [2.0, 1.0], 'cost_gap': -0.001,
             'true_optimum_note': '', 'runs': {'ours': _run(None, False), 'plain': _run(7)}}]
    summary = summarize(rows)
    assert len(summary) == 1
    entry = summary[0]
    assert entry['ours']['converged'] == 1 and entry['ours']['reached_tolerance'] == 1
    assert entry['ours']['median_trials_to_tolerance'] == 2
    assert entry['plain']['max_trials_to_tolerance'] == 7
    assert entry['ours']['median_trials'] == 21 and entry['tolerance'] == 1e-4
    assert entry['ours_more_trials_than_plain'] == [[2.0, 1.0]]  # never reached: more
    assert entry['max_cost_gap'] == 0.01
    report = {'summary': summary, 'carry_over': [], 'skipped': [], 'wall_s': 1.0,
              'cases': ['mild']}
    table = format_summary(report)
    assert 'planar4  mild' in table and '+1.00 %' in table
    assert plot_trials(report, tmp_path / 'trials.png').stat().st_size > 1000
