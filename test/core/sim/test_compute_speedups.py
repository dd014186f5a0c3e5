"""The learner's compute made faster, its results the same to the bit: closed_loop_sensitivity
computes what does not depend on the tangent for every step at once (its gain is the
step-by-step tangent pass's below, the pass as it was written before, on every plant law it
differentiates); plan_closed_loop linearises only the iterates it plans from;
inertia_diagonal reads CRBA's diagonal without filling in the matrix."""

import numpy as np
import pinocchio as pin
import pytest

from core_fixtures import paper_setup, spatial_setup
from paramlearn_ros.core.learning import closed_loop_planning
from paramlearn_ros.core.learning.cold_start import feedback_theta
from paramlearn_ros.core.learning.closed_loop_planning import plan_closed_loop
from paramlearn_ros.core.learning.timing import PhaseTimes
from paramlearn_ros.core.sim.closed_loop import (ControllerSettings, _friction_slope,
                                                 _lagged_plant, _reference_samples,
                                                 closed_loop_run, closed_loop_sensitivity)
from paramlearn_ros.core.sim.true_robot import TrueRobot


def _step_by_step(problem, settings, plant, theta):
    """The tangent pass one step at a time, every quantity computed in the step."""
    theta = problem.structure.check_theta(theta)
    model, lag = _lagged_plant(plant)
    run = settings.run(problem, plant, theta)
    plant = model
    t, q, qd, tau = run.record.t, run.record.q, run.record.qd, run.record.tau
    qdd, lead = run.record.qdd, plant.coulomb_lead
    q_ref, qd_ref, feedforward = _reference_samples(problem, settings, theta, t)
    zero = _reference_samples(problem, settings, np.zeros_like(theta), t)
    units = [_reference_samples(problem, settings, e, t) for e in np.eye(len(theta))]
    d_q_ref, d_qd_ref, d_feedforward = (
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
        dtau[np.abs(tau[k]) >= effort] = 0.0
        held_steps += bool(np.any(np.abs(tau[k]) >= effort))
        torque = tau[k]
        if lag > 0:
            a = np.exp(-h / lag)
            applied = a * applied + (1.0 - a) * tau[k]
            d_applied = a * d_applied + (1.0 - a) * dtau
            torque, dtau = applied, d_applied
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
    return run, dq, held_steps


@pytest.mark.parametrize('coulomb, velocity, lead, saturated, lag, gains, scale', [
    (0.0, 0.01, 0.0, False, 0.0, (0.0, 0.0), 1.0),
    (0.5, 1e-3, 0.01, False, 0.0, (0.0, 0.0), 1.0),
    (0.5, 0.1, 0.01, True, 0.0, (30.0, 8.0), 1.0),
    (2.0, 0.01, 0.0, False, 0.01, (30.0, 8.0), 1.0),
    (0.5, 0.01, 0.0, False, 0.02, (0.0, 0.0), 40.0)])  # beyond the effort limits
def test_the_gain_is_the_step_by_step_one_to_the_bit(coulomb, velocity, lead, saturated, lag,
                                                     gains, scale):
    setup = paper_setup()
    problem = setup.problem((2.0, 1.5))
    settings = ControllerSettings(setup.robot, dt=2e-3, kp=gains[0], kd=gains[1], period=0.02)
    plant = setup.robot.perturbed(mass_scale=1.2, tip_payload=0.5, viscous_friction=0.3)
    plant = plant.perturbed(coulomb_friction=coulomb).with_friction(
        coulomb_velocity=velocity, coulomb_lead=lead, coulomb_saturated=saturated)
    if scale > 1.0:
        plant.effort_limit = np.full(plant.nq, 50.0)  # [N m]
    if lag:
        plant = TrueRobot(plant, {'torque_lag': lag})
    theta = scale * feedback_theta(problem)
    run, gain = closed_loop_sensitivity(problem, settings, plant, theta)
    reference, reference_gain, held = _step_by_step(problem, settings, plant, theta)
    assert np.all(np.isfinite(gain)) and (held > 0) == (scale > 1.0)
    assert np.array_equal(gain, reference_gain)
    assert np.array_equal(run.q_final, reference.q_final)


def test_a_run_given_is_linearised_as_one_simulated_there():
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    settings = ControllerSettings(setup.robot)
    plant = TrueRobot(setup.robot.perturbed(coulomb_friction=0.5), {'torque_lag': 0.01})
    theta = feedback_theta(problem)
    run = closed_loop_run(problem, settings, plant, theta)
    again, gain = closed_loop_sensitivity(problem, settings, plant, theta, run)
    assert again is run
    _, reference = closed_loop_sensitivity(problem, settings, plant, theta)
    assert np.array_equal(gain, reference)
    with pytest.raises(ValueError, match='at most a torque lag'):
        closed_loop_run(problem, settings, TrueRobot(setup.robot, {'torque_delay': 0.01}),
                        theta)


def test_the_plan_linearises_only_the_iterates_it_plans_from(monkeypatch):
    """Coulomb friction: full steps of the closed-loop plan overshoot and are back-tracked
    (its test in test_adaptation); each iterate is simulated, and linearised only when a
    plan is made from it: as many tangent passes as plans."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    criterion = setup.criterion(problem)
    settings = ControllerSettings(setup.robot)
    plant = setup.robot.perturbed(coulomb_friction=0.5)
    planned = []
    plan = closed_loop_planning.plan_optimal

    def counted(*args, **kwargs):
        planned.append(1)
        return plan(*args, **kwargs)

    monkeypatch.setattr(closed_loop_planning, 'plan_optimal', counted)
    timings = PhaseTimes()
    start = feedback_theta(problem)
    theta, _, reason = plan_closed_loop(problem, criterion, settings, plant, start,
                                        [problem.final_joints(start)], accept_error=1e-4,
                                        timings=timings)
    assert theta is not None, reason
    simulated = timings.calls['sensitivity'] + timings.calls['prediction']
    assert timings.calls['sensitivity'] == len(planned) < simulated


@pytest.mark.parametrize('config', ['planar4.yaml', 'panda.yaml'])
def test_the_inertia_diagonal_is_the_inertias(config):
    robot = paper_setup().robot if config == 'planar4.yaml' else spatial_setup(config)[0].robot
    rng = np.random.default_rng(3)
    for q in rng.uniform(robot.lower, robot.upper, size=(20, robot.nq)):
        assert np.array_equal(robot.inertia_diagonal(q), np.diag(robot.inertia(q)))
