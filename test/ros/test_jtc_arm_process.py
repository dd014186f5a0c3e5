"""jtc_arm as a user starts it: a child process from the params files, driven by a client.

The arm reads config/planar4.yaml and config/planar4_jtc_arm.yaml through rcl (the nested
``gains:`` and ``constraints:`` sections), serves one goal on the effort interface, and
stops on SIGINT with status 0; a configuration it cannot run exits with status 1 and says
why. Every wait has a timeout.
"""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from action_msgs.msg import GoalStatus
from rclpy.action import ActionClient
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import JointState

from control_msgs.action import FollowJointTrajectory
from paramlearn_ros.core.config import config_path
from paramlearn_ros.nodes.supervision import CONFIGURATION_EXIT
from ros_fixtures import domain_id, ros_environment
from test_jtc_arm import rest_to_rest

pytestmark = [pytest.mark.ros, pytest.mark.slow]

OFFSET = 5  # shared with test_jtc_arm (modules run one after the other)
TIMEOUT = 30.0  # [s] of every wait (a child process starts in a few seconds)
COMMAND = [sys.executable, '-m', 'paramlearn_ros.nodes.jtc_arm_node', '--ros-args',
           '--params-file', str(config_path('planar4.yaml'))]


def spin_until(executor, predicate, timeout=TIMEOUT):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=0.01)
    return predicate()


def test_the_executable_serves_a_goal_and_stops_on_sigint(tmp_path):
    log = open(tmp_path / 'jtc_arm.log', 'w')
    with ros_environment(OFFSET), log:
        arm = subprocess.Popen(
            COMMAND + ['--params-file', str(config_path('planar4_jtc_arm.yaml')),
                       '-p', 'command_interface:=effort', '-p', 'real_time_factor:=4.0',
                       '-p', 'update_rate:=250.0', '-p', 'joint_states_rate:=100.0',
                       '-p', 'state_publish_rate:=50.0'],
            stdout=log, stderr=subprocess.STDOUT, text=True)
        context = Context()
        rclpy.init(context=context, domain_id=domain_id(OFFSET))
        node = rclpy.create_node('jtc_process_client', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        try:
            states = []
            node.create_subscription(JointState, '/joint_states', states.append, 10)
            client = ActionClient(node, FollowJointTrajectory,
                                  'arm_controller/follow_joint_trajectory')
            assert spin_until(executor, lambda: client.server_is_ready() and states)
            message = states[-1]
            joints = list(message.name)
            start = np.array(message.position)
            end = start + np.array([0.2, -0.1, 0.1, 0.2])
            sent = client.send_goal_async(rest_to_rest(joints, start, end, 1.0))
            assert spin_until(executor, sent.done)
            handle = sent.result()
            assert handle.accepted
            result = handle.get_result_async()
            assert spin_until(executor, result.done)
            assert result.result().status == GoalStatus.STATUS_SUCCEEDED
            count = len(states)
            assert spin_until(executor, lambda: len(states) > count + 100)  # 1 s later
            assert np.allclose(states[-1].position, end, atol=1e-5)
            arm.send_signal(signal.SIGINT)
            assert arm.wait(timeout=TIMEOUT) == 0
        finally:
            if arm.poll() is None:
                arm.kill()
                arm.wait(timeout=TIMEOUT)
            executor.shutdown()
            node.destroy_node()
            rclpy.try_shutdown(context=context)


def test_an_effort_arm_without_gains_exits_with_the_configuration_status():
    with ros_environment(OFFSET):
        run = subprocess.run(COMMAND + ['-p', 'command_interface:=effort'],
                             capture_output=True, text=True, timeout=TIMEOUT)
    assert run.returncode == CONFIGURATION_EXIT  # paramlearn up does not restart it
    assert 'gains.<joint>.p > 0' in run.stderr
