"""jtc_arm's plant (ArmPlant) without ROS: its physics step against closed forms.

From rest under a constant torque for a short time t, q - q0 = M^-1 tau t^2 / 2 and
qd = M^-1 tau t to O(t^3) (planar4 lies in a horizontal plane: no gravity), on both
engines; the position interface reaches the command each update; a noisy encoder's
velocity estimate follows the true velocity.
"""

import numpy as np
import pytest

from core_fixtures import paper_setup
from paramlearn_ros.core.sim.true_robot import TrueRobot
from paramlearn_ros.nodes.jtc_arm_node import (ARM_PARAMETERS, GAIN_DEFAULTS, GAIN_NAMES,
                                               ArmPlant, arm_config)

TAU = np.array([0.5, -0.2, 0.1, 0.05])  # [N m]


def config(**values):
    setup = paper_setup()
    joints = list(setup.robot.joint_names)
    defaults = {name: default for name, (default, _) in ARM_PARAMETERS.items()}
    defaults['initial_positions'] = []
    for joint in joints:
        defaults[f'constraints.{joint}.trajectory'] = defaults[f'constraints.{joint}.goal'] = 0.0
        for gain in GAIN_NAMES:
            defaults[f'gains.{joint}.{gain}'] = GAIN_DEFAULTS.get(gain, 1.0 if gain == 'p'
                                                                  else 0.0)
    defaults.update(values)
    return setup, arm_config(defaults, joints, setup.q0)


def plant(engine, **scenario):
    setup, arm = config(command_interface='effort', update_rate=250.0)
    true_robot = TrueRobot.from_scenario(setup.robot, dict(engine=engine, **scenario))
    return setup, ArmPlant(true_robot, setup.robot, arm, {})


@pytest.mark.parametrize('engine', ['mujoco', 'pinocchio'])
def test_a_constant_torque_from_rest(engine):
    setup, arm = plant(engine)
    steps = 20  # 20 ms
    for _ in range(steps):
        arm.step_effort(TAU)
    t = steps * arm.h
    qdd = np.linalg.solve(setup.robot.inertia(setup.q0), TAU)
    assert np.isclose(arm.h, 1e-3)
    assert np.allclose(arm.qd, qdd * t, rtol=0.02, atol=1e-6)
    assert np.allclose(arm.q - setup.q0, 0.5 * qdd * t ** 2, rtol=0.02, atol=1e-8)
    assert np.allclose(arm.efforts(), TAU)  # no gravity to compensate in the plane


def test_the_position_interface_reaches_the_command_each_update():
    setup, arm_values = config(command_interface='position', update_rate=250.0)
    arm = ArmPlant(TrueRobot.from_scenario(setup.robot, {}), setup.robot, arm_values, {})
    start, command = arm.q.copy(), setup.q0 + 0.01
    for k in range(arm_values.substeps):
        arm.step_position(start, command, (k + 1) / arm_values.substeps)
    assert np.allclose(arm.q, command, atol=1e-15)
    assert np.allclose(arm.qd, 0.01 / 0.004)  # 0.01 rad in the 4 ms update period


def test_a_noisy_encoder_velocity_follows_the_true_velocity():
    setup, arm = plant('mujoco', encoder_noise=1e-6)
    for _ in range(100):
        arm.step_effort(TAU)
    assert np.all(np.abs(arm.q_meas - arm.q) < 6e-6)
    # the 50 Hz filter lags 2 / (2 pi 50) s = 6.4 ms behind a velocity growing linearly
    lagged = arm.qd - np.linalg.solve(setup.robot.inertia(arm.q), TAU) * 2 / (2 * np.pi * 50)
    assert np.allclose(arm.qd_meas, lagged, rtol=0.02, atol=1.5e-3)
    assert not np.allclose(arm.qd_meas, arm.qd, rtol=0.02, atol=1.5e-3)  # it does lag


def test_stiff_coulomb_friction_holds_the_arm_stably():
    # c / v = 500 N m s/rad: an explicit step (h c / (v M) ~ 2.3 on joint4) flips the
    # velocity's sign every step, chattering at about v = 0.01 rad/s; held by |tau| < c,
    # the joints creep at about v atanh(tau / c) (0.1 mrad/s for joint1's 0.5 N m)
    _, arm = plant('mujoco', coulomb_friction=5.0)
    speeds = []
    for _ in range(200):
        arm.step_effort(TAU)
        speeds.append(np.max(np.abs(arm.qd)))
    assert np.all(np.isfinite(speeds)) and max(speeds[50:]) < 2e-3
