"""The simulator's true robot over ROS: scenario parameters checked at start,
measured replies and the ground truth on ``simulator/ground_truth``, which no learner
reads. Nodes in process on a private context, as in test_ros_nodes."""

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import PointStamped
from rclpy.parameter import Parameter
from trajectory_msgs.msg import JointTrajectory

from core_fixtures import THETA0, paper_setup
from paramlearn_ros.nodes.learner_node import LearnerNode
from paramlearn_ros.nodes.ros_common import StampSequence, stamp_id, trajectory_message
from paramlearn_ros.core.sim.simulation import reference_from_theta
from paramlearn_ros.nodes.simulator_node import SimulatorNode
from paramlearn_ros.core.sim.true_robot import TrueRobot
from ros_fixtures import ByStamp, private_context, spinning, wait_for

pytestmark = pytest.mark.ros

OFFSET = 6  # this module's ROS domain offset
TIMEOUT = 10.0
SCENARIO = {'coulomb_friction': [0.5, 0.4, 0.3, 0.2], 'link_scale': 1.02,
            'endpoint_noise': 1e-3, 'encoder_noise': 1e-5, 'noise_seed': 3}


@pytest.fixture(scope='module')
def ros():
    """A context with a simulator on the SCENARIO true robot, a learner and a probe."""
    with private_context(OFFSET) as context:
        simulator = SimulatorNode(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in SCENARIO.items()])
        learner = LearnerNode(context=context, parameter_overrides=[
            Parameter('random_starts', value=2)])
        probe = rclpy.create_node('probe', context=context)
        nodes = {'simulator': simulator, 'learner': learner, 'probe': probe}
        with spinning(context, nodes, threads=3):
            yield {'context': context, 'probe': probe, 'simulator': simulator}


def test_the_simulator_publishes_the_measured_endpoint_and_the_ground_truth(ros):
    probe = ros['probe']
    endpoints = ByStamp(probe, PointStamped, 'endpoint')
    truths = ByStamp(probe, PointStamped, 'simulator/ground_truth')
    feedforward = probe.create_publisher(JointTrajectory, 'feedforward', 10)
    assert wait_for(lambda: feedforward.get_subscription_count() > 0
                    and probe.count_publishers('simulator/ground_truth') > 0)
    setup = paper_setup()
    problem = setup.problem((2.0, 1.5))
    reference = reference_from_theta(problem, THETA0, 0.01)
    stamp = StampSequence(probe.get_clock()).next()
    feedforward.publish(trajectory_message(setup.robot.joint_names, reference.t, reference.q,
                                           reference.qd, reference.qdd, stamp))
    trial = stamp_id(stamp)
    assert wait_for(lambda: trial in endpoints.messages and trial in truths.messages)

    def xyz(message):
        return np.array([message.point.x, message.point.y, message.point.z])
    measured, truth = xyz(endpoints.messages[trial]), xyz(truths.messages[trial])
    assert truths.messages[trial].header.frame_id == setup.base_frame
    # the simulator's first trial is trial_index 0 of the scenario's noise
    expected = TrueRobot.from_scenario(setup.robot, SCENARIO).run(
        setup.robot, reference, problem.q0, problem.qd0, trial_index=0)
    np.testing.assert_allclose(truth, expected.true_tip, atol=1e-12)
    np.testing.assert_allclose(measured, expected.tip, atol=1e-12)
    assert 1e-5 < np.linalg.norm(measured - truth) < 5e-3  # endpoint sigma 1 mm per axis
    assert np.linalg.norm(truth - np.append(problem.endpoint(THETA0), 0.0)) > 0.01


def test_the_learner_never_subscribes_to_the_ground_truth(ros):
    probe = ros['probe']
    assert wait_for(lambda: 'learner' in probe.get_node_names())
    assert wait_for(lambda: '/endpoint' in dict(
        probe.get_subscriber_names_and_types_by_node('learner', '/')))
    learner_topics = dict(probe.get_subscriber_names_and_types_by_node('learner', '/'))
    assert '/simulator/ground_truth' not in learner_topics
    readers = probe.get_subscriptions_info_by_topic('/simulator/ground_truth')
    assert 'learner' not in {reader.node_name for reader in readers}


@pytest.mark.parametrize('name, value, message', [
    ('encoder_noise', -1e-4, 'encoder_noise must be >= 0'),
    ('endpoint_noise', float('nan'), 'endpoint_noise must be finite'),
    ('coulomb_friction', [0.5, 0.5], 'coulomb_friction must be a scalar or 4 values'),
    ('link_scale', 'long', 'link_scale must be a number'),
    ('engine', 'bullet', 'engine must be one of'),
    ('damping', 0.1, 'apply to engine mujoco only')])
def test_the_simulator_refuses_bad_scenario_parameters(ros, name, value, message):
    with pytest.raises(ValueError, match=message):
        SimulatorNode(context=ros['context'], parameter_overrides=[
            Parameter(name, value=value)])
