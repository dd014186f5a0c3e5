"""The compiled step loop (_rollout.cpp) against the plain Python loop it replaced
(reference_simulation): the same trials to 1e-12 on the Pinocchio and MuJoCo engines, with
every effect; its input checks; the message when it is not built."""

import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from core_fixtures import THETA0, paper_setup, spatial_setup
from reference_simulation import reference_loop
from paramlearn_ros.core.sim import _rollout, simulation
from paramlearn_ros.core.model.robot import INTEGRATORS
from paramlearn_ros.core.config import node_parameters
from paramlearn_ros.core.sim.simulation import reference_from_theta, simulate
from paramlearn_ros.core.sim.true_robot import TrueRobot, load_scenarios

FIELDS = ('t', 'q', 'qd', 'qdd', 'tau')


def assert_same_trial(compiled, reference, atol=1e-12):
    for name in FIELDS:
        np.testing.assert_allclose(getattr(compiled.record, name),
                                   getattr(reference.record, name), rtol=0, atol=atol,
                                   err_msg=name)
    for name in ('q_final', 'qd_final', 'endpoint', 'tip', 'true_q_final', 'true_qd_final',
                 'true_endpoint', 'true_tip'):
        np.testing.assert_allclose(getattr(compiled, name), getattr(reference, name),
                                   rtol=0, atol=atol, err_msg=name)
    assert compiled.limit_violations == reference.limit_violations


def both(function):
    """(function() with the compiled loop, function() with the Python reference loop)."""
    compiled = function()
    with reference_loop():
        reference = function()
    return compiled, reference


@pytest.fixture(scope='module')
def planar4():
    setup = paper_setup()
    problem = setup.problem((2.0, 1.5))
    return setup.robot, problem, reference_from_theta(problem, THETA0, 0.01)


@pytest.mark.parametrize('name', sorted(load_scenarios()))
@pytest.mark.parametrize('gains', [(0.0, 0.0), (100.0, 20.0)])
def test_every_scenario_runs_as_the_python_loop(planar4, name, gains):
    robot, problem, reference = planar4
    true_robot = TrueRobot.from_scenario(robot, load_scenarios()[name])
    compiled, python = both(lambda: true_robot.run(robot, reference, problem.q0, problem.qd0,
                                                   kp=gains[0], kd=gains[1], trial_index=3))
    assert_same_trial(compiled, python)
    assert np.all(np.isfinite(compiled.record.q))


@pytest.mark.parametrize('scenario', [
    {'torque_delay': 0.003}, {'torque_delay': 0.002, 'torque_lag': 0.005},
    {'encoder_noise': 1e-4, 'velocity_filter': 0.0}, {'encoder_noise': 1e-5, 'noise_seed': 9},
    {'engine': 'mujoco', 'coulomb_friction': 0.3, 'viscous_friction': 0.1,
     'link_scale': 1.02, 'tip_payload': 0.1}])
def test_delays_raw_velocities_and_mujoco_friction_run_as_the_python_loop(planar4, scenario):
    robot, problem, reference = planar4
    true_robot = TrueRobot.from_scenario(robot, scenario)
    compiled, python = both(lambda: true_robot.run(robot, reference, problem.q0, problem.qd0,
                                                   kp=50.0, kd=10.0, record_every=7))
    assert_same_trial(compiled, python)


@pytest.mark.parametrize('scale, violations', [
    (8.0, ['joint1: effort', 'joint2: effort']),  # beyond the 500 N m limits
    (12.0, ['joint1: effort', 'joint2: effort', 'joint3: effort', 'joint4: effort',
            'joint1: position'])])  # and outside +-2 pi
def test_a_controller_that_knows_the_friction_and_saturates_runs_as_the_python_loop(
        planar4, scale, violations):
    robot, problem, _ = planar4
    knowing = robot.with_friction([0.1, 0.2, 0.0, 0.3], [0.5, 0.0, 1.0, 0.2])
    plant = knowing.perturbed(1.1, 0.2, 0.05, 0.3)
    violent = reference_from_theta(problem, scale * THETA0, 0.01)
    compiled, python = both(lambda: simulate(knowing, plant, violent, problem.q0, problem.qd0,
                                             kp=10.0, kd=5.0))
    assert [' '.join(line.split()[:2]) for line in compiled.limit_violations] == violations
    assert_same_trial(compiled, python)
    unchecked = simulate(knowing, plant, violent, problem.q0, problem.qd0, kp=10.0, kd=5.0,
                         check_limits=False)
    assert unchecked.limit_violations == []
    assert np.max(np.abs(unchecked.record.tau)) > 500.0  # not saturated


@pytest.mark.parametrize('integrator', INTEGRATORS)
@pytest.mark.parametrize('lead, saturated', [(0.0, False), (0.01, False),
                                             (0.01, [True, False, True, True])])
def test_a_plant_with_its_own_coulomb_law_and_armature_runs_as_the_python_loop(
        planar4, integrator, lead, saturated):
    """The plant's Coulomb friction is smoothed by its own velocity, acts at its own lead
    and has its own shape (an identified plant's), the controller's its own; both loops take
    each from its model."""
    robot, problem, _ = planar4
    knowing = robot.with_friction(coulomb_friction=0.2, coulomb_saturated=saturated)
    plant = robot.perturbed(1.1, 0.2, 0.05, 0.5).with_friction(
        coulomb_velocity=[1e-3, 1e-3, 2e-3, 5e-4], coulomb_lead=lead,
        coulomb_saturated=saturated).with_integrator(integrator)
    plant = plant.with_inertial_parameters(plant.inertial_parameters(),
                                           armature=[0.0, 0.02, 0.01, 0.005])
    reference = reference_from_theta(problem, THETA0, 0.01)
    compiled, python = both(lambda: simulate(knowing, plant, reference, problem.q0,
                                             problem.qd0))
    assert_same_trial(compiled, python)
    for other in ({'coulomb_velocity': 1e-2}, {'coulomb_lead': lead + 0.005},
                  {'coulomb_saturated': np.logical_not(saturated)}):
        changed = simulate(knowing, plant.with_friction(**other), reference, problem.q0,
                           problem.qd0)
        assert np.max(np.abs(changed.q_final - compiled.q_final)) > 1e-6  # each counts


@pytest.mark.parametrize('friction', [(0.0, 0.0), (0.05, 0.0), (0.05, 0.5)])
@pytest.mark.parametrize('lag', [0.0, 0.01])
def test_a_runge_kutta_plant_runs_as_the_python_loop(planar4, friction, lag):
    """A plant integrated by RK4 (viscous friction in its stages, Coulomb friction held from
    the Coulomb step), alone and behind an actuator lag, as the Python loop."""
    robot, problem, reference = planar4
    plant = robot.perturbed(1.1, 0.2, *friction).with_integrator('rk4')
    true_robot = TrueRobot(plant, {'torque_lag': lag})
    compiled, python = both(lambda: true_robot.run(robot, reference, problem.q0, problem.qd0,
                                                   kp=100.0, kd=20.0))
    assert_same_trial(compiled, python)
    euler = TrueRobot(plant.with_integrator('euler'), {'torque_lag': lag}).run(
        robot, reference, problem.q0, problem.qd0, kp=100.0, kd=20.0)
    assert np.linalg.norm(euler.true_endpoint - compiled.true_endpoint) > 1e-4


@pytest.mark.parametrize('scenario', [{}, {'mass_scale': 1.1, 'coulomb_friction': 0.5}])
def test_the_panda_runs_as_the_python_loop(scenario):
    setup, _ = spatial_setup('panda.yaml')
    simulator = node_parameters('panda.yaml', 'simulator')
    problem = setup.problem(setup.robot.fk(setup.q0) + np.array([0.1, 0.2, -0.1]))
    theta = np.random.default_rng(1).normal(scale=0.3, size=problem.structure.size * 7)
    reference = reference_from_theta(problem, theta, 0.01)
    true_robot = TrueRobot.from_scenario(setup.robot, scenario)
    compiled, python = both(lambda: true_robot.run(
        setup.robot, reference, problem.q0, problem.qd0, kp=float(simulator['kp']),
        kd=float(simulator['kd'])))
    assert_same_trial(compiled, python)


def test_coulomb_friction_and_a_noisy_encoder_on_the_panda_run_as_the_python_loop():
    """The measured velocities and accelerations are backward differences of the noisy
    encoder over 1 ms: they would amplify a one-ulp difference of the state by 1 / h^2 (with
    the C library's tanh, not numpy's, 4e-10 rad/s^2 here)."""
    setup, _ = spatial_setup('panda.yaml')
    scenario = load_scenarios()['severe_everything']
    problem = setup.problem(setup.robot.fk(setup.q0) + np.array([0.1, 0.2, -0.1]))
    theta = np.random.default_rng(1).normal(scale=0.3, size=problem.structure.size * 7)
    reference = reference_from_theta(problem, theta, 0.01)
    true_robot = TrueRobot.from_scenario(setup.robot, scenario)
    compiled, python = both(lambda: true_robot.run(
        setup.robot, reference, problem.q0, problem.qd0, kp=100.0, kd=20.0))
    assert_same_trial(compiled, python)


def test_trials_in_threads_are_those_run_alone(planar4):
    robot, problem, reference = planar4
    plants = [robot.perturbed(1.0 + 0.05 * i, coulomb_friction=0.2 * i) for i in range(4)]
    alone = [simulate(robot, plant, reference, problem.q0, problem.qd0) for plant in plants]
    results = [None] * len(plants)

    def work(index):
        results[index] = simulate(robot, plants[index], reference, problem.q0, problem.qd0)
    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(plants))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    for result, expected in zip(results, alone):
        np.testing.assert_array_equal(result.record.q, expected.record.q)


def spec_of(planar4, **changes):
    """A valid spec of a 10-step planar4 trial, with ``changes``."""
    robot, _, _ = planar4
    steps, n = 10, robot.nq
    q = np.zeros((steps + 1, n))
    spec = {'steps': steps, 'n': n, 'h': np.full(steps, 1e-3),
            'feedforward': np.zeros((steps, n)), 'q_ref': np.zeros((steps + 1, n)),
            'qd_ref': np.zeros((steps + 1, n)), 'kp': 0.0, 'kd': 0.0, 'feedback': False,
            'effort': np.full(n, np.inf), 'saturate': False, 'lower': robot.lower,
            'upper': robot.upper, 'beyond': np.zeros((2, n)), 'controller': robot.model,
            'coulomb_velocity': np.full(n, 0.01), 'plant_coulomb_velocity': np.full(n, 0.01),
            'plant_coulomb_lead': np.zeros(n), 'coulomb_saturated': np.zeros(n),
            'plant_coulomb_saturated': np.zeros(n),
            'c_viscous': np.zeros(n), 'c_coulomb': np.zeros(n),
            'tanh': simulation._TANH,
            'q': q, 'qd': np.zeros_like(q), 'qdd': np.zeros((steps, n)),
            'tau': np.zeros((steps, n)),
            'encoder_noise': None, 'filter_omega': 0.0, 'lag': None, 'delay': 0,
            'held': np.zeros(n), 'plant': robot.model, 'mujoco': None, 'plant_rk4': False,
            'p_viscous': np.zeros(n), 'p_coulomb': np.zeros(n)}
    spec.update(changes)
    return spec


def test_the_loop_checks_its_arrays_and_models(planar4):
    robot, _, _ = planar4
    _rollout.run(spec_of(planar4))  # valid: gravity pulls the arm from rest
    bad = [({'h': np.full(9, 1e-3)}, 'h: expected a float64 array of shape \\(10\\)'),
           ({'q': np.zeros((11, 4), dtype=np.float32)}, 'q: expected a float64'),
           ({'tau': np.zeros((4, 10)).T}, 'contiguous'),
           ({'controller': 'planar4'}, 'controller: expected a pinocchio.Model'),
           ({'p_coulomb': np.full(4, -0.1)}, '>= 0'),
           ({'plant_coulomb_velocity': np.zeros(4)}, 'Coulomb velocities must be > 0'),
           ({'plant_coulomb_lead': np.full(4, -1e-3)}, 'Coulomb leads must be finite and >= 0'),
           ({'steps': 0}, 'steps and n')]
    for changes, message in bad:
        with pytest.raises((ValueError, BufferError), match=message):
            _rollout.run(spec_of(planar4, **changes))
    readonly = spec_of(planar4)
    readonly['qdd'].setflags(write=False)
    with pytest.raises((ValueError, BufferError)):
        _rollout.run(readonly)


def test_without_the_compiled_loop_the_import_says_to_run_make(tmp_path):
    block = ('import sys\n'
             'class Block:\n'
             '    def find_spec(self, name, path=None, target=None):\n'
             "        if name == 'paramlearn_ros.core.sim._rollout':\n"
             "            raise ImportError('blocked for the test')\n"
             'sys.meta_path.insert(0, Block())\n'
             'import paramlearn_ros.core.sim.simulation\n')
    result = subprocess.run([sys.executable, '-c', block], cwd=tmp_path, env=dict(os.environ),
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert 'run `make`' in result.stderr and 'blocked for the test' in result.stderr


def test_numpy_gains_and_flags_are_taken(planar4):
    robot, problem, reference = planar4
    plain = simulate(robot, robot, reference, problem.q0, problem.qd0, kp=10.0, kd=5.0)
    numpy = simulate(robot, robot, reference, problem.q0, problem.qd0, kp=np.float64(10.0),
                     kd=np.float32(5.0), check_limits=np.True_)
    np.testing.assert_array_equal(numpy.record.q, plain.record.q)
