"""``paramlearn up`` with a joint_trajectory configuration, as a user runs it.

Without ``--arm`` the store and the learner start, no simulator (the arm is a running
joint_trajectory_controller); with ``--arm jtc`` our ``jtc_arm`` starts too, from the
``--arm-config`` given (here planar4_jtc_arm.yaml at a real-time factor above 1, so the store
and the learner follow its ``/clock``), and a goal is learned through it. Every wait has a
timeout; ``up`` and every node it started are killed whatever happens.
"""

import time

import pytest
import yaml

from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.cli.commands import System, default_arm_config
from paramlearn_ros.core.config import config_path
from ros_fixtures import UpProcess, alive, ros_environment, wait_for

OFFSET = 6  # shared with test_joint_trajectory_channel (modules run one after the other)
REAL_TIME_FACTOR = 4.0  # of the test's jtc_arm: a trial of T = 1 s takes about 0.25 s
START_TIMEOUT = 30.0  # [s] for up to print its nodes and for the system to be discovered
GOAL_TIMEOUT = 90.0  # [s] for the goal to end (cold start with the global plan)
GOAL = (2.0, 1.5)
TOLERANCE = 1e-4  # the learner's endpoint_tolerance in config/planar4_jtc.yaml [m]


@pytest.fixture
def domain():
    with ros_environment(OFFSET) as domain_id:
        yield domain_id


def test_a_joint_trajectory_config_starts_the_store_and_the_learner_only():
    system = System('planar4_jtc.yaml')
    assert system.nodes == ('knowledge_store', 'learner')
    assert System('planar4.yaml').nodes == ('knowledge_store', 'simulator', 'learner')


def test_with_an_arm_config_jtc_arm_starts_first_and_a_fast_arm_sets_sim_time():
    arm = System('planar4_jtc.yaml', {'jtc_arm': {'real_time_factor': 3.0}},
                 arm_config='planar4_jtc_arm.yaml')
    assert arm.nodes == ('jtc_arm', 'knowledge_store', 'learner')
    assert arm.overrides['learner']['use_sim_time'] is True
    assert arm.overrides['knowledge_store']['use_sim_time'] is True
    arm._overlay = 'overlay.yaml'
    command = arm.command('jtc_arm')
    files = [command[i + 1] for i, word in enumerate(command) if word == '--params-file']
    assert files == [str(config_path('planar4_jtc.yaml')),
                     str(config_path('planar4_jtc_arm.yaml')), 'overlay.yaml']
    real_time = System('planar4_jtc.yaml', arm_config='planar4_jtc_arm.yaml')
    assert 'use_sim_time' not in real_time.overrides.get('learner', {})
    assert default_arm_config('planar4_jtc.yaml') == 'planar4_jtc_arm.yaml'
    assert default_arm_config('panda_jtc.yaml') == 'panda_jtc_arm.yaml'


def test_a_scenario_or_an_arm_that_cannot_apply_is_refused():
    with pytest.raises(ValueError, match='jtc_arm'):
        System('planar4_jtc.yaml', {'simulator': {'link_scale': 1.02}})
    with pytest.raises(ValueError, match='joint_trajectory'):
        System('planar4.yaml', arm_config='planar4_jtc_arm.yaml')


def test_a_scenario_goes_to_jtc_arm_and_the_tracker_noise_to_the_learner():
    system = System('planar4_jtc.yaml', {'jtc_arm': {'endpoint_noise': 1e-4},
                                         'learner': {'endpoint_source': 'endpoint_topic',
                                                     'endpoint_topic': '/jtc_arm/tracker'}},
                    arm_config='planar4_jtc_arm.yaml')
    assert system.overrides['learner']['endpoint_noise'] == 1e-4
    assert system.overrides['knowledge_store']['goal_radius'] == 0.0


@pytest.mark.ros
@pytest.mark.slow
def test_up_without_arm_starts_two_nodes(domain, tmp_path):
    up = UpProcess(['--config', 'planar4_jtc.yaml', '--database', str(tmp_path / 'knowledge.db')])
    try:
        assert wait_for(lambda: len(up.pids) == 2, START_TIMEOUT), up.lines
        assert sorted(up.pids) == ['knowledge_store', 'learner']
        time.sleep(1.0)  # they stay up without an arm
        assert all(alive(pid) for pid in up.pids.values()), up.lines
    finally:
        up.stop()


@pytest.mark.ros
@pytest.mark.slow
def test_up_with_arm_jtc_learns_a_goal_on_jtc_arm(domain, tmp_path):
    document = yaml.safe_load(config_path('planar4_jtc_arm.yaml').read_text())
    document['/**/jtc_arm']['ros__parameters']['real_time_factor'] = REAL_TIME_FACTOR
    arm_config = tmp_path / 'fast_arm.yaml'
    arm_config.write_text(yaml.safe_dump(document))
    up = UpProcess(['--arm', 'jtc', '--config', 'planar4_jtc.yaml', '--arm-config',
                    str(arm_config), '--database', str(tmp_path / 'knowledge.db'),
                    '--log-dir', str(tmp_path / 'logs')])
    try:
        assert wait_for(lambda: len(up.pids) == 3, START_TIMEOUT), up.lines
        assert sorted(up.pids) == ['jtc_arm', 'knowledge_store', 'learner']
        with LearnerClient(name='test_up_jtc') as client:
            client.wait_for_system(timeout=START_TIMEOUT, topics=('goal',))
            status = client.send_goal(GOAL, timeout=GOAL_TIMEOUT)
        logs = {path.name: path.read_text()[-2000:] for path in (tmp_path / 'logs').glob('*')}
        assert status['state'] == 'converged', (status, logs)
        assert status['endpoint_error'] < TOLERANCE
        assert 1 <= status['trials'] <= 3
    finally:
        up.stop()
