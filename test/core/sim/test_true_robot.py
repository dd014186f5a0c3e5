"""The simulator's true robot: scenario keys, link lengths, actuators, sensor
noise and the MuJoCo engine, against closed forms and an independent re-integration."""

import array

import numpy as np
import pytest

from core_fixtures import (THETA0, paper_setup, planar4_urdf, planar_fk, planar_rod_inertia,
                           spatial_setup, urdf_links_and_joints)
from reference_simulation import VelocityFilter  # the compiled loop's (test_rollout)
from paramlearn_ros.core.sim.closed_loop import ControllerSettings
from paramlearn_ros.core.learning.closed_loop_planning import SimulatedTrials
from paramlearn_ros.core.sim.simulation import reference_from_theta, simulate
from paramlearn_ros.core.sim.true_robot import (SCENARIO_KEYS, TrueRobot, check_scenario,
                                                load_scenarios)

GOAL = (2.0, 1.5)
SCALES = np.array([1.1, 0.9, 1.2, 1.05])


@pytest.fixture(scope='module')
def trial():
    """(robot, problem, reference) of the paper's theta0 on planar4."""
    setup = paper_setup()
    problem = setup.problem(GOAL)
    return setup.robot, problem, reference_from_theta(problem, THETA0, 0.01)


def run(robot, problem, reference, scenario, **options):
    return TrueRobot.from_scenario(robot, scenario).run(robot, reference, problem.q0,
                                                        problem.qd0, **options)


# ------------------------------------------------------------------ scenario keys
@pytest.mark.parametrize('scenario', [
    {'mass_scale': 1.2}, {'tip_payload': 0.3}, {'viscous_friction': [0.1, 0.2, 0.0, 0.3]},
    {'coulomb_friction': 2}, {'link_scale': [1.0, 1.02, 0.98, 1.0]}, {'torque_lag': 0.01},
    {'torque_delay': 0.003}, {'encoder_noise': 1e-4}, {'endpoint_noise': 1e-4},
    {'torque_noise': 0.01}, {'noise_seed': 7}, {'velocity_filter': 80.0},
    {'engine': 'mujoco', 'damping': 0.05, 'armature': [0.01] * 4, 'frictionloss': 0.1},
    {'engine': 'mujoco', 'stiffness': [10.0, 5.0, 0.0, 2.0]}])
def test_each_key_takes_good_values(trial, scenario):
    robot, _, _ = trial
    assert check_scenario(scenario, robot.nq) == {
        key: [float(v) for v in value] if isinstance(value, list) else value
        for key, value in scenario.items()}
    true_robot = TrueRobot.from_scenario(robot, scenario)
    assert set(true_robot.scenario) == set(SCENARIO_KEYS)
    for key, value in scenario.items():
        assert (value if key == 'engine' else key) in true_robot.describe()


@pytest.mark.parametrize('scenario, message', [
    ({'encoder_noise': -1e-4}, '>= 0'), ({'endpoint_noise': float('nan')}, 'finite'),
    ({'torque_noise': '0.01'}, 'number'), ({'mass_scale': 0.0}, '> 0'),
    ({'tip_payload': -0.1}, '>= 0'), ({'coulomb_friction': [0.5, 0.5]}, '4 values'),
    ({'link_scale': [1.0, 1.0, 1.0, -1.0]}, '> 0'), ({'viscous_friction': []}, 'values'),
    ({'torque_lag': float('inf')}, 'finite'), ({'torque_delay': -0.01}, '>= 0'),
    ({'noise_seed': 1.5}, 'integer'), ({'noise_seed': True}, 'integer'),
    ({'engine': 'bullet'}, 'engine'), ({'damping': 0.1}, 'mujoco only'),
    ({'stiffness': 10.0}, 'mujoco only'), ({'engine': 'mujoco', 'stiffness': -1.0}, '>= 0'),
    ({'engine': 'mujoco', 'armature': -0.01}, '>= 0'), ({'mass_scal': 1.1}, 'unknown keys'),
    ({'velocity_filter': -1.0}, '>= 0')])
def test_bad_values_and_unknown_keys_are_refused(trial, scenario, message):
    robot, _, _ = trial
    with pytest.raises(ValueError, match=message):
        TrueRobot.from_scenario(robot, scenario)


def test_ros_arrays_and_integers_are_values_too():
    # rclpy gives array parameters as array.array, YAML gives 2 for 2.0
    checked = check_scenario({'coulomb_friction': array.array('d', [0.5, 1.0, 0.5, 1.0]),
                              'link_scale': 1, 'noise_seed': np.int64(3)}, 4)
    assert checked == {'coulomb_friction': [0.5, 1.0, 0.5, 1.0], 'link_scale': 1.0,
                       'noise_seed': 3}
    with pytest.raises(ValueError, match='number'):
        check_scenario({'link_scale': [True] * 4}, 4)  # a ROS bool array


def test_scenarios_file_has_the_issue_cases(tmp_path):
    scenarios = load_scenarios()
    assert {'nominal', 'mild', 'severe', 'coulomb_0.5', 'coulomb_2', 'links_2pct',
            'lag_10ms', 'mild_noisy', 'mild_encoder_1e-6', 'severe_everything',
            'mujoco'} <= set(scenarios)
    assert scenarios['severe_everything']['link_scale'] == 1.02
    bad = tmp_path / 'bad.yaml'
    bad.write_text('noisy:\n  encoder_noise: -1.0e-4\n')
    with pytest.raises(ValueError, match="scenario 'noisy': encoder_noise"):
        load_scenarios(str(bad))


def test_without_effects_a_trial_is_exactly_simulate(trial):
    robot, problem, reference = trial
    plant = robot.perturbed(1.1, 0.2, 0.05)
    expected = simulate(robot, plant, reference, problem.q0, problem.qd0, kp=10.0, kd=5.0,
                        record_every=10)
    result = run(robot, problem, reference, {'mass_scale': 1.1, 'tip_payload': 0.2,
                                             'viscous_friction': 0.05},
                 kp=10.0, kd=5.0, record_every=10, trial_index=3)
    for name in ('t', 'q', 'qd', 'qdd', 'tau'):
        np.testing.assert_array_equal(getattr(result.record, name),
                                      getattr(expected.record, name))
    np.testing.assert_array_equal(result.endpoint, expected.endpoint)
    np.testing.assert_array_equal(result.true_endpoint, expected.endpoint)
    np.testing.assert_array_equal(result.q_final, result.true_q_final)


# ------------------------------------------------------------------ link lengths
def test_scaled_links_have_the_closed_form_tip_and_inertia(trial):
    robot, _, _ = trial
    scaled = TrueRobot.from_scenario(robot, {'link_scale': SCALES.tolist()}).plant
    masses, izz, com = (np.array([value[i] for value in
                                  urdf_links_and_joints(planar4_urdf())[0].values()])
                        for i in range(3))
    rng = np.random.default_rng(5)
    for q in rng.uniform(-np.pi, np.pi, size=(3, 4)):
        np.testing.assert_allclose(scaled.fk(q), planar_fk(q, SCALES), atol=1e-12)
        np.testing.assert_allclose(
            scaled.inertia(q),
            planar_rod_inertia(q, masses, SCALES ** 2 * izz, SCALES * com, SCALES),
            atol=1e-10)


# ------------------------------------------------------------------ actuators
def reintegrated(robot, problem, commands, dt, delay=0, lag=0.0):
    """The true final joints [rad] re-integrated from the commanded torques: delayed by
    ``delay`` steps and lagged (first order, ``lag`` [s]), then the explicit step."""
    q, qd = problem.q0.copy(), problem.qd0.copy()
    held = robot.inverse_dynamics(q, qd, np.zeros(4))
    applied, alpha = held, np.exp(-dt / lag) if lag else 0.0
    for k in range(len(commands)):
        target = commands[k - delay] if k >= delay else held
        applied = alpha * applied + (1 - alpha) * target
        qdd = robot.forward_dynamics(q, qd, applied)
        q, qd = q + dt * qd + 0.5 * dt * dt * qdd, qd + dt * qdd
    return q


@pytest.mark.parametrize('scenario, delay, lag', [
    ({'torque_delay': 0.005}, 5, 0.0), ({'torque_lag': 0.01}, 0, 0.01),
    ({'torque_delay': 0.002, 'torque_lag': 0.02}, 2, 0.02)])
def test_lag_and_delay_apply_the_command_late(trial, scenario, delay, lag):
    robot, problem, reference = trial
    result = run(robot, problem, reference, scenario, kp=50.0, kd=10.0)
    commands = result.record.tau[:-1]  # one row per step; the last repeats
    np.testing.assert_allclose(result.true_q_final,
                               reintegrated(robot, problem, commands, 1e-3, delay, lag),
                               atol=1e-9)
    ideal = run(robot, problem, reference, {}, kp=50.0, kd=10.0)
    assert np.linalg.norm(result.true_endpoint - ideal.true_endpoint) > 1e-4


def test_a_longer_lag_misses_further(trial):
    robot, problem, reference = trial
    errors = [np.linalg.norm(run(robot, problem, reference, {'torque_lag': lag}).endpoint
                             - problem.endpoint(THETA0)) for lag in (0.0, 0.005, 0.02)]
    assert errors[0] < 1e-5 < errors[1] < errors[2]


# ------------------------------------------------------------------ sensors
def test_noise_has_its_sigma_and_is_deterministic(trial):
    robot, problem, _ = trial
    coarse = reference_from_theta(problem, THETA0, 0.05)
    sigmas = {'encoder_noise': 2e-4, 'endpoint_noise': 1e-3, 'torque_noise': 0.02}
    true_robot = TrueRobot.from_scenario(robot, {**sigmas, 'noise_seed': 4,
                                                 'velocity_filter': 20.0})  # < 50 Hz Nyquist
    exact = simulate(robot, robot, coarse, problem.q0, problem.qd0, dt=0.01)
    tip, joints, torque = [], [], []
    for index in range(120):
        result = true_robot.run(robot, coarse, problem.q0, problem.qd0, dt=0.01,
                                trial_index=index)
        tip.append(result.tip - result.true_tip)
        joints.append(result.q_final - result.true_q_final)
        torque.append(result.record.tau[0] / exact.record.tau[0] - 1)  # q0 is exact
    for values, sigma in ((tip, 1e-3), (joints, 2e-4), (torque, 0.02)):
        values = np.array(values)
        assert np.all(np.abs(np.std(values, axis=0) / sigma - 1) < 0.25)
        assert np.all(np.abs(np.mean(values, axis=0)) < 0.35 * sigma)
    again = true_robot.run(robot, coarse, problem.q0, problem.qd0, dt=0.01, trial_index=119)
    np.testing.assert_array_equal(again.tip - again.true_tip, tip[-1])
    np.testing.assert_array_equal(again.record.q, result.record.q)


def test_encoder_noise_reaches_the_controller_and_the_record(trial):
    robot, problem, reference = trial
    result = run(robot, problem, reference, {'encoder_noise': 1e-4}, kp=100.0, kd=20.0)
    ideal = run(robot, problem, reference, {}, kp=100.0, kd=20.0)
    # backward differences of the encoder: qd noise ~ sqrt(2) sigma / h = 0.14 rad/s
    assert 0.08 < np.std(result.record.qd - ideal.record.qd) < 0.25
    np.testing.assert_allclose(result.record.qd[1:],
                               np.diff(result.record.q, axis=0) / 1e-3, atol=1e-9)
    assert 1e-6 < np.linalg.norm(result.true_q_final - ideal.true_q_final) < 1e-2


@pytest.mark.parametrize('h', [1e-3, 4e-4])
def test_velocity_filter_has_the_critically_damped_step_and_frequency_response(h):
    cutoff = 60.0
    a = np.exp(-2 * np.pi * cutoff * h)
    smooth = VelocityFilter(cutoff, [0.0, 2.0])
    step = np.array([smooth(np.array([1.0, 2.0]), h) for _ in range(400)])
    m = np.arange(1, 401)
    np.testing.assert_allclose(step[:, 0], 1 - a ** m - m * (1 - a) * a ** m, atol=1e-12)
    np.testing.assert_array_equal(step[:, 1], 2.0)  # at rest stays at rest
    # the continuous w^2 / (s + w)^2 it samples: 1 - exp(-w t) (1 + w t), to O(w h)
    w_t = 2 * np.pi * cutoff * h * m
    assert np.max(np.abs(step[:, 0] - (1 - np.exp(-w_t) * (1 + w_t)))) < 0.4 * w_t[0]
    for frequency in (10.0, cutoff, 150.0):
        smooth = VelocityFilter(cutoff, 0.0)
        t = h * np.arange(1, int(round(1.0 / h)) + 1)
        out = np.array([smooth(np.sin(2 * np.pi * frequency * x), h) for x in t])
        tail = t > 0.5  # steady state: fit A sin + B cos
        basis = np.column_stack([np.sin(2 * np.pi * frequency * t[tail]),
                                 np.cos(2 * np.pi * frequency * t[tail])])
        sine, cosine = np.linalg.lstsq(basis, out[tail], rcond=None)[0]
        expected = ((1 - a) / (1 - a * np.exp(-2j * np.pi * frequency * h))) ** 2
        assert abs(complex(sine, cosine) - expected) < 1e-9
    assert abs(abs(((1 - a) / (1 - a * np.exp(-2j * np.pi * cutoff * h))) ** 2) - 0.5) < 0.05


def test_the_velocity_filter_is_checked_and_only_acts_on_a_noisy_encoder(trial):
    robot, problem, reference = trial
    quiet = {'mass_scale': 1.1, 'endpoint_noise': 1e-4, 'torque_noise': 0.01}
    raw, smooth = (run(robot, problem, reference, {**quiet, 'velocity_filter': cutoff},
                       kp=10.0, kd=5.0, trial_index=2) for cutoff in (0.0, 150.0))
    for name in ('q', 'qd', 'qdd', 'tau'):
        np.testing.assert_array_equal(getattr(raw.record, name), getattr(smooth.record, name))
    np.testing.assert_array_equal(raw.true_tip, smooth.true_tip)
    with pytest.raises(ValueError, match='Nyquist'):
        run(robot, problem, reference, {'encoder_noise': 1e-4, 'velocity_filter': 500.0})


def test_the_velocity_filter_makes_a_noisy_trial_repeatable():
    """planar4 ``mild_noisy``: the same theta lands ~1 mm apart from trial to trial when the
    controller acts on raw differences of the noisy encoder, a fraction of that filtered."""
    setup = paper_setup()
    problem = setup.problem(GOAL)
    reference = reference_from_theta(problem, THETA0, 0.01)
    scenario = load_scenarios()['mild_noisy']
    spread = {}
    for cutoff in (0.0, TrueRobot(setup.robot).scenario['velocity_filter']):
        true_robot = TrueRobot.from_scenario(setup.robot, {**scenario, 'velocity_filter': cutoff})
        ends = [true_robot.run(setup.robot, reference, problem.q0, problem.qd0,
                               trial_index=index).true_endpoint for index in range(10)]
        spread[cutoff] = np.linalg.norm(np.std(ends, axis=0))
    raw, filtered = spread.values()
    assert filtered < 0.2 * raw and filtered < 1e-4


# ------------------------------------------------------------------ MuJoCo engine
def engine_gap(robot, problem, reference, scenario, dt, **options):
    """|endpoint on MuJoCo - endpoint on Pinocchio| [m] of one trial at step ``dt``."""
    mujoco = run(robot, problem, reference, {**scenario, 'engine': 'mujoco'}, dt=dt,
                 **options)
    pinocchio = run(robot, problem, reference, scenario, dt=dt, **options)
    return np.linalg.norm(mujoco.true_endpoint - pinocchio.true_endpoint)


@pytest.mark.parametrize('scenario', [
    {}, {'mass_scale': 1.1, 'tip_payload': 0.2, 'viscous_friction': 0.3,
         'coulomb_friction': 0.5, 'link_scale': [1.02, 0.98, 1.0, 1.01]}])
def test_mujoco_agrees_with_pinocchio_to_integrator_accuracy(trial, scenario):
    robot, problem, reference = trial
    gaps = [engine_gap(robot, problem, reference, scenario, dt) for dt in (1e-3, 2.5e-4)]
    # the Pinocchio engine's explicit step is first order: the gap shrinks with the step
    assert gaps[0] < 5e-3
    assert 3.0 < gaps[0] / gaps[1] < 5.0


@pytest.mark.parametrize('scenario', [
    {}, {'mass_scale': 1.1, 'tip_payload': 0.2, 'viscous_friction': 0.3,
         'link_scale': [1.02, 0.98, 1.0, 1.01]}])
def test_a_runge_kutta_plant_is_mujoco_to_rounding(trial, scenario):
    """Both integrate the continuous arm under the held torque by classical Runge-Kutta:
    an independent engine agrees with the 'rk4' plant where the 'euler' one is 1e-3 m off."""
    robot, problem, reference = trial
    mujoco = run(robot, problem, reference, {**scenario, 'engine': 'mujoco'})
    true_robot = TrueRobot.from_scenario(robot, scenario)
    rk4 = TrueRobot(true_robot.plant.with_integrator('rk4')).run(
        robot, reference, problem.q0, problem.qd0)
    assert np.linalg.norm(rk4.true_endpoint - mujoco.true_endpoint) < 1e-9
    assert np.allclose(rk4.record.qdd, mujoco.record.qdd, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match='integrator must be one of'):
        robot.with_integrator('verlet')


def test_mujoco_joint_parameters_act(trial):
    robot, problem, reference = trial
    plain = run(robot, problem, reference, {'engine': 'mujoco'})
    for key, value in (('damping', 0.3), ('armature', 0.05), ('frictionloss', 0.5)):
        changed = run(robot, problem, reference, {'engine': 'mujoco', key: value})
        assert np.linalg.norm(changed.true_endpoint - plain.true_endpoint) > 1e-3, key
    damped = run(robot, problem, reference, {'engine': 'mujoco', 'damping': 0.3}, dt=2.5e-4)
    viscous = run(robot, problem, reference, {'viscous_friction': 0.3}, dt=2.5e-4)
    assert np.linalg.norm(damped.true_endpoint - viscous.true_endpoint) < 1e-3


def test_a_mujoco_joint_spring_pulls_each_joint_to_zero_with_its_stiffness(trial):
    """At rest at q with no torque, MuJoCo's acceleration is Pinocchio's for the torque
    -k q: the spring acts on each joint with its own stiffness, about the zero position."""
    import mujoco
    robot, problem, _ = trial
    stiffness = np.array([10.0, 5.0, 0.0, 2.0])
    plant = TrueRobot.from_scenario(robot, {'engine': 'mujoco', 'stiffness': stiffness}).engine
    q = np.array([0.3, -0.5, 0.7, 0.2])
    dofs = list(plant.dofs)
    plant.data.qpos[dofs], plant.data.qvel[dofs] = q, 0.0
    plant.data.qfrc_applied[:] = 0.0
    mujoco.mj_forward(plant.model, plant.data)
    expected = robot.forward_dynamics(q, np.zeros(4), -stiffness * q)
    np.testing.assert_allclose(plant.data.qacc[dofs], expected, rtol=1e-9, atol=1e-9)
    sprung = run(robot, problem, reference_from_theta(problem, THETA0, 0.01),
                 {'engine': 'mujoco', 'stiffness': 10.0})
    free = run(robot, problem, reference_from_theta(problem, THETA0, 0.01), {'engine': 'mujoco'})
    assert np.linalg.norm(sprung.true_endpoint - free.true_endpoint) > 1e-2


def test_mujoco_runs_the_panda_with_its_fingers_locked():
    setup, values = spatial_setup('panda.yaml')
    robot, q0 = setup.robot, setup.q0
    true_robot = TrueRobot.from_scenario(robot, {'engine': 'mujoco', 'link_scale': 1.02})
    np.testing.assert_allclose(true_robot.engine.tip_position(q0),
                               true_robot.plant.tip_position(q0), atol=1e-12)
    problem = setup.problem(robot.fk(q0) + np.array([0.1, 0.1, 0.0]))
    theta = np.random.default_rng(2).normal(scale=0.3, size=problem.structure.size
                                            * robot.nq)
    reference = reference_from_theta(problem, theta, 0.01)
    gaps = [engine_gap(robot, problem, reference, {'link_scale': 1.02}, dt, kp=100.0,
                       kd=20.0) for dt in (1e-3, 2.5e-4)]
    assert gaps[0] < 1e-4 and gaps[1] < 0.4 * gaps[0]


def test_simulated_trials_report_the_measurement_and_keep_the_truth(trial):
    robot, problem, _ = trial
    true_robot = TrueRobot.from_scenario(robot, {'link_scale': 1.02, 'endpoint_noise': 1e-3})
    execute = SimulatedTrials(problem, ControllerSettings(robot), true_robot, record_every=10)
    first, second = execute(THETA0), execute(THETA0)
    assert execute.count == 2 and execute.violations == [[], []]
    np.testing.assert_array_equal(execute.true_endpoints[0], execute.true_endpoints[1])
    np.testing.assert_allclose(execute.true_endpoints[0],
                               planar_fk(execute.true_final_joints[0], 1.02), atol=1e-12)
    assert 1e-5 < np.linalg.norm(first.endpoint - second.endpoint) < 1e-2  # trials 0 and 1
    assert 1e-5 < np.linalg.norm(first.endpoint - execute.true_endpoints[0]) < 5e-3
    np.testing.assert_array_equal(first.q_final, execute.true_final_joints[0])
    assert len(first.record.t) == 101
