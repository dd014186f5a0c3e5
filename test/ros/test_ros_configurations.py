"""Configurations beyond the default, end to end through the nodes: the Panda and the UR5,
and the paper's own method on planar4."""

import numpy as np
import pytest

from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.cli.commands import System
from paramlearn_ros.core.learning.results import ModelExecutor
from paramlearn_ros.core.learning.paper import find_feasible, optimize_projection
from paramlearn_ros.core.config import build_setup, node_parameters

from ros_fixtures import SimulatorStatus, ros_environment

pytestmark = pytest.mark.ros

GOAL_OFFSETS = {'panda.yaml': (0.1, 0.2, -0.1), 'ur5.yaml': (-0.1, -0.25, 0.1)}  # [m]


@pytest.mark.slow
@pytest.mark.parametrize('config', sorted(GOAL_OFFSETS))
def test_spatial_goal_converges_inside_the_limits(config, tmp_path):
    setup = build_setup(node_parameters(config, 'learner'))
    goal = setup.robot.fk(setup.q0) + np.array(GOAL_OFFSETS[config])
    overrides = {'knowledge_store': {'database': ':memory:'}}
    with ros_environment(5):
        with System(config, overrides, log_dir=tmp_path), LearnerClient() as client:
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


@pytest.mark.slow
def test_paper_method_over_ros_reproduces_the_offline_learning_curve(tmp_path):
    """method: paper (gradient feasibility, gradient projection) from theta0 at the paper's
    tolerance: the trials, cost and steps of the same algorithm run offline."""
    setup = build_setup(node_parameters('planar4.yaml', 'learner'))
    theta0 = np.array(node_parameters('planar4.yaml', 'learner')['initial_theta'])
    goal = np.array([2.0, 1.5])
    problem = setup.problem(goal)
    criterion = setup.criterion(problem)
    executor = ModelExecutor(problem)
    feasible = find_feasible(problem, criterion, executor, theta0, 'gradient', 1e-4)
    offline = optimize_projection(problem, criterion, executor, feasible.theta, 1e-4,
                                  measured=feasible.last)
    overrides = {'knowledge_store': {'database': ':memory:'},
                 'learner': {'method': 'paper', 'cold_start': 'initial_theta',
                             'endpoint_tolerance': 0.01, 'max_trials': 300}}
    with ros_environment(5):
        with System('planar4.yaml', overrides, log_dir=tmp_path), LearnerClient() as client:
            client.wait_for_system(timeout=60.0)
            status = client.send_goal(goal, timeout=120.0)
    assert status['state'] == 'converged', status['reason']
    assert status['trials'] == executor.count
    assert status['cost'] == pytest.approx(offline.cost, rel=1e-3)
    assert status['model_iterations'] == offline.model_iterations
    assert status['endpoint_error'] < 0.01
