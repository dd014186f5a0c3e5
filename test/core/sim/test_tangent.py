"""The compiled tangent pass (_tangent.cpp) of closed_loop_sensitivity against the pass in
numpy (below, written from the step map of simulation.simulate: Pinocchio's Python bindings
for the derivatives, numpy for the rest), on planar4 and the Panda: Coulomb friction with a
lead and the saturated shape, torques held at the effort limit, a lagging actuator, PD
feedback and a plant integrated by RK4. The derivatives are the bindings' own code; the
products and the solve are Eigen's against numpy's BLAS and LAPACK: equal to rounding.
The inertia diagonals (InertiaWeight's, _tangent.inertia_diagonals) are pin.crba's to the bit,
their derivatives the RNEA derivatives' (below) to rounding."""

import subprocess
import sys
import threading

import numpy as np
import pinocchio as pin
import pytest

from core_fixtures import paper_setup, spatial_setup
from paramlearn_ros.core.config import node_parameters
from paramlearn_ros.core.learning.cold_start import feedback_theta
from paramlearn_ros.core.model.problem import InertiaWeight
from paramlearn_ros.core.sim import _tangent
from paramlearn_ros.core.sim.closed_loop import (ControllerSettings, _friction_slope,
                                                 _lagged_plant, _reference_samples,
                                                 closed_loop_sensitivity)
from paramlearn_ros.core.sim.true_robot import TrueRobot

# Relative agreement of the compiled pass with numpy's: the sums of the products and the LU
# solve round differently (about 1e-14 a step), amplified along 1000-1500 steps of a
# closed loop; 1e-10 leaves room for that and none for a wrong term (each is >= 1e-4 of
# the gain on these cases).
AGREEMENT = 1e-10


def numpy_pass(problem, settings, plant, theta, run):
    """d q_T / d theta of ``run`` by the tangent pass in numpy, step by step."""
    model, lag = _lagged_plant(plant)
    plant = model
    t, q, qd, tau = run.record.t, run.record.q, run.record.qd, run.record.tau
    qdd, lead = run.record.qdd, plant.coulomb_lead
    q_ref, qd_ref, feedforward = _reference_samples(problem, settings, theta, t)
    zero = _reference_samples(problem, settings, np.zeros_like(theta), t)
    units = [_reference_samples(problem, settings, e, t) for e in np.eye(len(theta))]
    d_q_ref, d_qd_ref, d_feedforward = (  # the reference is affine in theta
        np.stack([unit[i] - zero[i] for unit in units], axis=-1) for i in range(3))
    controller = settings.controller
    effort = np.where(plant.effort_limit > 0, plant.effort_limit, np.inf)
    n = plant.nq
    dq, dqd = np.zeros((n, len(theta))), np.zeros((n, len(theta)))
    applied, d_applied = controller.inverse_dynamics(q[0], qd[0], np.zeros(n)), 0.0
    held_steps = 0
    for k in range(len(t) - 1):
        h = t[k + 1] - t[k]
        u = feedforward[k] + settings.kp * (q_ref[k] - q[k]) + settings.kd * (qd_ref[k] - qd[k])
        du = (d_feedforward[k] + settings.kp * (d_q_ref[k] - dq)
              + settings.kd * (d_qd_ref[k] - dqd))
        tau_q, tau_v, mass = pin.computeRNEADerivatives(controller.model, controller.data,
                                                        q[k], qd[k], u)
        dtau = (tau_q @ dq + (tau_v + np.diag(_friction_slope(controller, qd[k]))) @ dqd
                + mass @ du)
        held = np.abs(tau[k]) >= effort
        dtau[held] = 0.0  # held at the effort limit
        held_steps += bool(held.any())
        torque = tau[k]
        if lag > 0:  # the actuator's first-order lag
            a = np.exp(-h / lag)
            applied = a * applied + (1.0 - a) * tau[k]
            d_applied = a * d_applied + (1.0 - a) * dtau
            torque, dtau = applied, d_applied
        # the plant's Coulomb friction at the step's end velocity and its lead, implicit
        y = (qd[k + 1] + lead * qdd[k]) / plant.coulomb_velocity
        stiffness = plant.coulomb_friction / plant.coulomb_velocity * plant.coulomb_slope(y)
        qdd_q, qdd_v, inverse_mass = pin.computeABADerivatives(
            plant.model, plant.data, q[k], qd[k],
            torque - plant.viscous_friction * qd[k]
            - plant.coulomb_friction * plant.coulomb_shape(y))
        dqdd = np.linalg.solve(
            np.eye(n) + (h + lead) * inverse_mass * stiffness,
            qdd_q @ dq + (qdd_v - inverse_mass * (plant.viscous_friction + stiffness)) @ dqd
            + inverse_mass @ dtau)
        dq = dq + h * dqd + 0.5 * h * h * dqdd
        dqd = dqd + h * dqdd
    return dq, held_steps


def assert_agrees(problem, settings, plant, theta, held):
    run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
    reference, held_steps = numpy_pass(problem, settings, plant, theta, run)
    assert (held_steps > 0) == held
    assert np.all(np.isfinite(gain)) and np.max(np.abs(reference)) > 0
    assert np.max(np.abs(gain - reference)) <= AGREEMENT * np.max(np.abs(reference))
    return gain


@pytest.mark.parametrize('coulomb, velocity, lead, saturated, lag, gains, scale, rk4', [
    (0.0, 0.01, 0.0, False, 0.0, (0.0, 0.0), 1.0, False),
    (0.5, 1e-3, 0.01, False, 0.0, (30.0, 8.0), 1.0, False),
    (0.5, 0.1, 0.01, True, 0.01, (30.0, 8.0), 1.0, False),
    (2.0, 0.01, 0.0, False, 0.01, (30.0, 8.0), 1.0, False),
    (0.5, 0.01, 0.005, False, 0.02, (0.0, 0.0), 40.0, False),  # beyond the effort limits
    (0.5, 0.01, 0.01, False, 0.01, (30.0, 8.0), 1.0, True)])
def test_the_planar4_pass_is_numpys(coulomb, velocity, lead, saturated, lag, gains, scale,
                                    rk4):
    setup = paper_setup()
    problem = setup.problem((2.0, 1.5))
    settings = ControllerSettings(setup.robot, dt=2e-3, kp=gains[0], kd=gains[1], period=0.02)
    plant = setup.robot.perturbed(mass_scale=1.2, tip_payload=0.5, viscous_friction=0.3)
    plant = plant.perturbed(coulomb_friction=coulomb).with_friction(
        coulomb_velocity=velocity, coulomb_lead=lead, coulomb_saturated=saturated)
    if rk4:
        plant = plant.with_integrator('rk4')
    if scale > 1.0:
        plant.effort_limit = np.full(plant.nq, 50.0)  # [N m]
    if lag:
        plant = TrueRobot(plant, {'torque_lag': lag})
    assert_agrees(problem, settings, plant, scale * feedback_theta(problem), scale > 1.0)


@pytest.mark.parametrize('lag, limited, rk4', [(0.01, False, False), (0.005, True, True)])
def test_the_panda_pass_is_numpys(lag, limited, rk4):
    setup, _ = spatial_setup('panda.yaml')
    simulator = node_parameters('panda.yaml', 'simulator')
    problem = setup.problem(setup.robot.fk(setup.q0) + np.array([0.1, 0.2, -0.1]))
    settings = ControllerSettings(setup.robot, kp=float(simulator['kp']),
                                  kd=float(simulator['kd']))
    plant = setup.robot.perturbed(mass_scale=1.1, tip_payload=0.5, viscous_friction=0.1,
                                  coulomb_friction=0.5).with_friction(coulomb_lead=0.01)
    if rk4:
        plant = plant.with_integrator('rk4')
    theta = np.random.default_rng(1).normal(scale=0.3, size=problem.structure.dim)
    if limited:  # the largest torques of the trial held at the limit
        free = settings.run(problem, TrueRobot(plant, {'torque_lag': lag}), theta)
        plant.effort_limit = 0.9 * np.max(np.abs(free.record.tau), axis=0)
    assert_agrees(problem, settings, TrueRobot(plant, {'torque_lag': lag}), theta, limited)


def test_passes_in_threads_are_those_run_alone():
    """The pass releases the GIL and keeps its own Pinocchio data: passes at once in threads
    give the gains of passes one after the other."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    settings = ControllerSettings(setup.robot, kp=30.0, kd=8.0)
    plants = [setup.robot.perturbed(1.0 + 0.05 * i, coulomb_friction=0.2 * i)
              for i in range(4)]
    theta = feedback_theta(problem)
    alone = [closed_loop_sensitivity(problem, settings, plant, theta)[1] for plant in plants]
    results = [None] * len(plants)

    def work(index):
        results[index] = closed_loop_sensitivity(problem, settings, plants[index], theta)[1]
    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(plants))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60.0)
    assert all(np.array_equal(result, gain) for result, gain in zip(results, alone))


def test_a_malformed_spec_is_refused():
    with pytest.raises(ValueError, match='dict'):
        _tangent.run([])
    with pytest.raises(KeyError, match='steps'):
        _tangent.run({})
    setup = paper_setup()
    spec = {'steps': 2, 'n': 4, 'd': 3, 'h': np.ones(3)}
    with pytest.raises(ValueError, match=r'h: expected a float64 array of shape \(2\)'):
        _tangent.run(spec)
    spec['h'] = np.ones(2)
    for key in ('q', 'qd', 'tau', 'u', 'slope', 'held', 'stiffness', 'viscous', 'coulomb',
                'resisting'):
        spec[key] = np.zeros((2, 4))
    spec.update(lead=np.zeros(4), applied=np.zeros(4), dq=np.zeros((4, 3)))
    for key in ('d_q_ref', 'd_qd_ref', 'd_feedforward'):
        spec[key] = np.zeros((2, 4, 3))
    spec.update(controller=setup.robot, plant=setup.robot.model, kp=0.0, kd=0.0, decay=None)
    with pytest.raises(ValueError, match='controller: expected a pinocchio.Model'):
        _tangent.run(spec)
    spec['controller'] = setup.robot.model
    _tangent.run(spec)  # at rest, a zero tangent stays zero
    assert np.array_equal(spec['dq'], np.zeros((4, 3)))


def numpy_diagonals(robot, q_nodes):
    """diag M and d M_ii / d q_j at each node by Pinocchio's Python bindings: CRBA's diagonal,
    and row i of the RNEA derivatives at (q, 0, e_i) without gravity."""
    model = robot.model.copy()
    model.gravity = pin.Motion.Zero()
    data, n = model.createData(), robot.nq
    diagonal = np.array([np.diag(pin.crba(robot.model, robot.data, q)) for q in q_nodes])
    derivative = np.empty((len(q_nodes), n, n))
    for k, q in enumerate(q_nodes):
        for i, unit in enumerate(np.eye(n)):
            derivative[k, i] = pin.computeRNEADerivatives(model, data, q, np.zeros(n), unit)[0][i]
    return diagonal, derivative


@pytest.mark.parametrize('config', ['planar4.yaml', 'panda.yaml'])
def test_the_inertia_diagonals_are_the_bindings(config):
    """The diagonals are CRBA's to the bit (the criterion's value too); their derivatives,
    from the world-frame composite inertias, the RNEA derivatives' to rounding."""
    setup = paper_setup() if config == 'planar4.yaml' else spatial_setup(config)[0]
    robot = setup.robot
    goal = (2.0, 1.5) if config == 'planar4.yaml' else robot.fk(setup.q0) + [0.1, 0.2, -0.1]
    problem = setup.problem(goal)
    criterion = InertiaWeight(problem)  # planar4's own criterion is a constant Q
    theta = np.random.default_rng(2).normal(scale=0.5, size=problem.structure.dim)
    t, w, accel_map, pos_map = criterion._nodes
    q, _, u = problem.trajectory(theta, t)
    diagonal, derivative = numpy_diagonals(robot, q)
    _, _, diag, slope = criterion._diagonals(theta, True)
    assert np.array_equal(diag, diagonal)
    assert np.max(np.abs(slope - derivative)) <= AGREEMENT * np.max(np.abs(derivative))
    assert np.array_equal(criterion._diagonals(theta, False)[2], diagonal)
    value, gradient = criterion.value_and_gradient(theta)  # InertiaWeight's sums on them
    assert value == criterion.value(theta) == 0.5 * float(w @ np.sum(diagonal * u ** 2, axis=1))
    grad_u = np.einsum('k,ki,kid->d', w, diagonal * u, accel_map)
    dq = np.einsum('k,ki,kij->kj', 0.5 * w, u ** 2, derivative)
    reference = grad_u + np.einsum('kj,kjd->d', dq, pos_map)
    assert np.max(np.abs(gradient - reference)) <= AGREEMENT * np.max(np.abs(reference))
    with pytest.raises(ValueError, match='finite'):
        criterion.value(np.full(problem.structure.dim, np.nan))


@pytest.mark.parametrize('module', ['paramlearn_ros.core.model.problem',
                                    'paramlearn_ros.core.sim.closed_loop'])
def test_without_the_built_extension_the_import_says_to_run_make(module):
    code = ("import sys; sys.modules['paramlearn_ros.core.sim._tangent'] = None; "
            f"import {module}")
    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode != 0 and 'run `make`' in done.stderr and '_tangent.so' in done.stderr
