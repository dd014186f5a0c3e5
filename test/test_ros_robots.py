"""Spatial arms end to end through the nodes: Panda and UR5 goals learned over ROS."""

import numpy as np
import pytest

from paramlearn_ros.commands import Client, System
from paramlearn_ros.setup_config import build_setup, node_parameters

from ros_fixtures import SimulatorStatus, ros_environment

GOAL_OFFSETS = {'panda.yaml': (0.1, 0.2, -0.1), 'ur5.yaml': (-0.1, -0.25, 0.1)}  # [m]


@pytest.mark.parametrize('config', sorted(GOAL_OFFSETS))
def test_spatial_goal_converges_inside_the_limits(config, tmp_path):
    setup = build_setup(node_parameters(config, 'learner'))
    goal = setup.robot.fk(setup.q0) + np.array(GOAL_OFFSETS[config])
    overrides = {'knowledge_store': {'database': ':memory:'}}
    with ros_environment(5):
        with System(config, overrides, log_dir=tmp_path), Client() as client:
            simulator = SimulatorStatus(client.node)
            client.wait_for_system(timeout=60.0)
            status = client.send_goal(goal, timeout=120.0)
            client.spin_until(lambda: len(simulator.messages) >= status['trials'], 5.0)
    assert status['state'] == 'converged', status['reason']
    assert status['endpoint_error'] < 1e-3
    assert 1 <= status['trials'] <= 3
    assert len(status['theta']) == setup.structure.dim
    texts = [message.status[0].message for message in simulator.messages.values()]
    assert texts and all(text == 'executed' for text in texts), texts
    problem = setup.problem(goal)
    assert problem.path_violation(np.array(status['theta'])) == 0.0
    assert np.linalg.norm(problem.endpoint(np.array(status['theta'])) - goal) < 1e-3
