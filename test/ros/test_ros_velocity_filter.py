"""The simulator node's ``velocity_filter`` parameter: declared with its description and
default, refused below 0 or, with a noisy encoder, at the Nyquist frequency of the step
(fail fast at start)."""

import pytest
from rclpy.parameter import Parameter

from paramlearn_ros.core.sim.simulation import VELOCITY_FILTER
from paramlearn_ros.nodes.simulator_node import SimulatorNode
from ros_fixtures import private_context

pytestmark = pytest.mark.ros

OFFSET = 6  # shared with test_ros_truth (modules run one after the other)


@pytest.fixture(scope='module')
def context():
    with private_context(OFFSET) as context:
        yield context


def test_the_simulator_declares_the_velocity_filter(context):
    node = SimulatorNode(context=context, parameter_overrides=[
        Parameter('encoder_noise', value=1e-4)])
    try:
        assert node.get_parameter('velocity_filter').value == VELOCITY_FILTER
        described = node.describe_parameter('velocity_filter').description
        assert 'velocity' in described and '[Hz]' in described
        assert node.true_robot.scenario['velocity_filter'] == VELOCITY_FILTER
    finally:
        node.destroy_node()


@pytest.mark.parametrize('overrides, message', [
    ({'velocity_filter': -1.0}, 'velocity_filter must be >= 0'),
    ({'velocity_filter': 500.0, 'encoder_noise': 1e-4}, 'Nyquist frequency 500 Hz'),
    ({'step': 0.01, 'encoder_noise': 1e-4}, 'Nyquist frequency 50 Hz')])
def test_the_simulator_refuses_a_bad_velocity_filter(context, overrides, message):
    with pytest.raises(ValueError, match=message):
        SimulatorNode(context=context, parameter_overrides=[
            Parameter(name, value=value) for name, value in overrides.items()])


def test_without_encoder_noise_the_filter_is_not_used_nor_checked(context):
    node = SimulatorNode(context=context, parameter_overrides=[Parameter('step', value=0.01)])
    node.destroy_node()
