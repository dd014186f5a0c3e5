"""Physically consistent identification: exact and noisy records of
perturbed planar4 and Panda arms, Coulomb friction, and validation before use."""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from scipy.signal import savgol_filter

from core_fixtures import THETA0, numeric_jacobian, paper_setup, spatial_setup
from paramlearn_ros.core.sim.closed_loop import ControllerSettings
from paramlearn_ros.core.learning.closed_loop_planning import SimulatedTrials
from paramlearn_ros.bench.identification import main, report
from paramlearn_ros.core.identification.signals import LAG_CANDIDATES, filtered_signals, lag_rates
from paramlearn_ros.core.identification.regression import (
    BODY_MARGIN, COULOMB_WIDTHS, NOMINAL_BODY, Identification)
from paramlearn_ros.core.identification.inertial import (_body_parameters, _nominal_factor,
                                                         inertial_from_pseudo, is_physical,
                                                         pseudo_inertia)
from paramlearn_ros.core.identification import validation as validation_module
from paramlearn_ros.core.identification.validation import validate
from paramlearn_ros.core.learning.results import ModelExecutor
from paramlearn_ros.core.learning.planning import learn_optimal
from paramlearn_ros.core.model.robot import COULOMB_VELOCITY
from paramlearn_ros.core.sim.simulation import TrialRecord
from paramlearn_ros.core.sim.true_robot import TrueRobot

NOISE = {'encoder_noise': 1e-4, 'torque_noise': 0.01}  # a noisy robot
MILD = {'mass_scale': 1.1, 'tip_payload': 0.2, 'viscous_friction': 0.05}


@dataclasses.dataclass(frozen=True)
class Arm:
    """A task on an arm: its problem, controller settings, model optimum and a second,
    different theta (two trials excite more than one)."""

    problem: object
    settings: ControllerSettings
    thetas: tuple

    @property
    def robot(self):
        return self.settings.controller

    def trials(self, true_robot, thetas=None, record_every=1):
        """(problem, TrialResult) pairs of ``thetas`` (default: both) on ``true_robot``, its
        record every ``record_every`` steps."""
        execute = SimulatedTrials(self.problem, self.settings, true_robot, record_every)
        return [(self.problem, execute(theta)) for theta in thetas or self.thetas]


def _arm(setup, goal, kp, kd, other=None):
    problem = setup.problem(goal)
    optimum = learn_optimal(problem, setup.criterion(problem), ModelExecutor(problem)).theta
    other = np.ones_like(optimum) if other is None else other
    return Arm(problem, ControllerSettings(setup.robot, kp=kp, kd=kd),
               (optimum, 0.8 * optimum + 0.2 * other))


@pytest.fixture(scope='module')
def planar():
    return _arm(paper_setup(), (2.0, 1.5), 0.0, 0.0, THETA0)


@pytest.fixture(scope='module')
def panda():
    setup, values = spatial_setup('panda.yaml')
    start = setup.problem(np.zeros(3))
    goal = setup.robot.fk(start.q0) + np.array([0.1, 0.2, -0.1])
    return _arm(setup, goal, float(values['kp']), float(values['kd']))


def identified(arm, true_robot, record_every=1, **options):
    identification = Identification(arm.robot, period=arm.settings.dt, **options)
    trials = arm.trials(true_robot, record_every=record_every)
    for _, trial in trials:
        identification.add(trial.record)
    return identification, trials


def torque_error(model, plant, record):
    """Per-joint RMS error of model's inverse dynamics against plant's along a record,
    relative to the plant's RMS torque."""
    samples = list(zip(record.q[:-1], record.qd[:-1], record.qdd[:-1]))
    truth = np.array([plant.inverse_dynamics(*sample) for sample in samples])
    predicted = np.array([model.inverse_dynamics(*sample) for sample in samples])
    return np.sqrt(np.mean((predicted - truth) ** 2, axis=0) / np.mean(truth ** 2, axis=0))


def held_out_theta(arm):
    return 1.2 * arm.thetas[0] - 0.1 * arm.thetas[1]


def endpoint_prediction_errors(arm, true_robot, model):
    """|predicted - true| endpoint [m] of a held-out theta, by ``model`` and the nominal."""
    theta = held_out_theta(arm)
    truth = arm.settings.run(arm.problem, true_robot, theta).true_endpoint
    return [np.linalg.norm(arm.settings.run(arm.problem, plant, theta).endpoint - truth)
            for plant in (model, arm.robot)]


def assert_physical(model, record):
    parameters = model.inertial_parameters()
    assert is_physical(parameters)
    assert np.all(parameters[::10] > 0)  # masses
    assert np.all(model.viscous_friction >= 0) and np.all(model.coulomb_friction >= 0)
    for q in record.q[::50]:
        assert np.linalg.eigvalsh(model.inertia(q))[0] > 0


# ------------------------------------------------------------ pseudo-inertia
def test_pseudo_inertia_is_the_second_moment_of_the_mass():
    """J = sum m_i [r r^T, r; r^T, 1] over point masses, against Pinocchio's parameters of
    the same points (inertia about the frame origin, Pinocchio's order)."""
    rng = np.random.default_rng(1)
    points, masses = rng.normal(size=(6, 3)), rng.uniform(0.1, 1.0, 6)
    inertia = sum((pin.Inertia(m, p, np.zeros((3, 3))) for m, p in zip(masses, points)),
                  pin.Inertia.Zero())
    homogeneous = np.hstack([points, np.ones((6, 1))])
    reference = (homogeneous.T * masses) @ homogeneous
    parameters = inertia.toDynamicParameters()
    assert np.allclose(pseudo_inertia(parameters), reference, atol=1e-12)
    assert np.allclose(inertial_from_pseudo(reference), parameters, atol=1e-12)


def test_physical_means_a_real_mass_distribution():
    rod = paper_setup().robot.inertial_parameters()
    assert is_physical(rod)
    negative_mass = rod.copy()
    negative_mass[0] = -1.0
    triangle = rod.copy()
    triangle[4] = triangle[6] + triangle[9] + 0.01  # Ixx > Iyy + Izz: no body has it
    assert np.all(np.linalg.eigvalsh(pseudo_inertia(triangle[:10])) > -1)  # not far off
    assert not is_physical(negative_mass) and not is_physical(triangle)
    with pytest.raises(ValueError):
        is_physical(rod[:7])


def test_log_cholesky_coordinates_are_zero_at_the_nominal_and_differentiated_exactly():
    rod = paper_setup().robot.inertial_parameters()[:10]
    factor = _nominal_factor(rod)
    parameters, gradient = _body_parameters(factor, np.zeros(10))
    assert np.allclose(parameters, rod, atol=1e-12)
    theta = np.random.default_rng(2).normal(scale=0.3, size=10)
    reference = numeric_jacobian(lambda z: _body_parameters(factor, z)[0], theta)
    assert np.allclose(_body_parameters(factor, theta)[1], reference, atol=1e-8)
    assert is_physical(_body_parameters(factor, 5 * theta)[0])  # any theta is a body


# ------------------------------------------------------------ regressor and signals
def test_rows_reproduce_the_plant_torques_with_coulomb_friction():
    """The rows give M qdd + n + b qd + c tanh(qd / v) + r qdd: the plant's torque with its
    Coulomb friction and the armature r (Pinocchio's RNEA of a model with that armature;
    none on joint 1, which the fixed base carries: its link's inertia takes it)."""
    robot = paper_setup().robot
    coulomb = np.array([0.5, 1.0, 0.0, 2.0])
    armature = np.array([0.0, 0.01, 0.02, 0.05])
    plant, without = (model.with_inertial_parameters(model.inertial_parameters(),
                                                     armature=armature)
                      for model in (robot.perturbed(1.2, 0.5, [0.1, 0.2, 0.3, 0.4], coulomb),
                                    robot.perturbed(1.2, 0.5, [0.1, 0.2, 0.3, 0.4])))
    identification = Identification(robot, period=1e-3)
    truth = np.concatenate([plant.inertial_parameters(), plant.viscous_friction,
                            plant.coulomb_friction, armature])
    rng = np.random.default_rng(3)
    for _ in range(5):
        q, qd, qdd = rng.normal(size=(3, robot.nq)) * [[1], [0.02], [10]]
        rows = identification.rows(q, qd, qdd)
        assert np.allclose(rows @ truth, without.inverse_dynamics(q, qd, qdd)
                           + coulomb * np.tanh(qd / COULOMB_VELOCITY), atol=1e-10)
        assert np.allclose(rows @ truth, plant.inverse_dynamics(q, qd, qdd), atol=1e-10)


def test_rows_take_each_coulomb_width():
    """A law's Coulomb column is c tanh(qd / v) with its width v: the nominal's first, then
    each of COULOMB_WIDTHS, for every joint."""
    robot = paper_setup().robot
    identification = Identification(robot)
    laws = identification.coulomb_laws
    assert np.array_equal(laws[0], robot.coulomb_velocity)
    assert sorted(laws[1:, 0]) == sorted(COULOMB_WIDTHS) and np.all(laws == laws[:, :1])
    coulomb = np.array([0.5, 1.0, 0.2, 2.0])
    truth = np.concatenate([robot.inertial_parameters(), np.zeros(4), coulomb, np.zeros(4)])
    rng = np.random.default_rng(4)
    for law, velocity in enumerate(laws):
        for _ in range(3):
            q, qd, qdd = rng.normal(size=(3, robot.nq)) * [[1], [1e-3], [1e-2]]
            assert np.allclose(identification.rows(q, qd, qdd, law) @ truth,
                               robot.inverse_dynamics(q, qd, qdd)
                               + coulomb * np.tanh(qd / velocity), atol=1e-10)


def test_filter_differentiates_a_cubic_exactly_and_reports_its_noise_gain():
    t = np.arange(0.0, 1.0005, 1e-3)
    a = np.array([[0.3, -1.0], [2.0, 0.5], [-1.5, 1.0], [0.7, -0.4]])  # q = sum a_k t^k
    powers = np.vander(t, 4, increasing=True)
    q, qd = powers @ a, powers[:, :3] @ (a[1:] * [[1], [2], [3]])
    qdd = powers[:, :2] @ (a[2:] * [[2], [6]])
    tau = np.sin(3 * t)[:, None] * [1.0, 2.0]
    held = np.array([0.5, -0.2])
    q_s, qd_s, qdd_s, tau_s, rates, gain = filtered_signals(
        TrialRecord(t, q, np.zeros_like(q), np.zeros_like(q), tau), held, smoothing=0.05)
    kept = slice(25, len(t) - 1 - 25)  # half of the 51-sample window off each end
    assert np.allclose(q_s, q[kept], atol=1e-10) and np.allclose(qd_s, qd[kept], atol=1e-8)
    assert np.allclose(qdd_s, qdd[kept], atol=1e-6)
    assert np.allclose(tau_s, savgol_filter(tau[:-1], 51, 3, axis=0)[kept], atol=1e-12)
    lag = LAG_CANDIDATES[5]
    exact = savgol_filter(lagged_sine_rate(t, lag, held)[:-1], 51, 3, axis=0)[kept]
    assert np.allclose(rates[..., 5], exact, atol=1e-6 * np.max(np.abs(exact)))
    noise = np.random.default_rng(0).normal(size=20000)
    assert gain == pytest.approx(np.var(savgol_filter(noise, 51, 3)), rel=0.05)


def lagged_sine_rate(t, lag, held, w=3.0, amplitude=(1.0, 2.0)):
    """(tau - tau_a) / lag of tau = a sin(w t) through the continuous first-order lag from
    tau_a(0) = held: the closed form."""
    steady = np.outer((np.sin(w * t) - w * lag * np.cos(w * t)) / (1 + (w * lag) ** 2),
                      amplitude)
    applied = steady + np.outer(np.exp(-t / lag), held - steady[0])
    return (np.outer(np.sin(w * t), amplitude) - applied) / lag


def test_lag_rates_follow_the_continuous_lag():
    """The lag column against the closed form of a sine through the continuous lag (10 ms
    samples), and against a naive loop integrating L tau_a' + tau_a = tau by explicit Euler
    at 10 us on a command known at every instant but sampled every 10 ms."""
    t, held = np.arange(0.0, 1.0005, 1e-2), np.array([0.5, -0.2])
    tau = np.outer(np.sin(3.0 * t), [1.0, 2.0])
    rates = lag_rates(t, tau, held)
    for k, lag in enumerate(LAG_CANDIDATES):
        exact = lagged_sine_rate(t, lag, held)
        assert np.allclose(rates[..., k], exact, atol=1e-5 * np.max(np.abs(exact)))
    lag, fine_step = 0.01, 1e-5
    fine = np.arange(0.0, 1.0 + fine_step / 2, fine_step)
    command = np.outer(np.cos(2.0 * fine) + 0.3 * fine ** 2, [1.0, -0.5])
    applied, expected = held.copy(), []
    for k, row in enumerate(command):
        if k % 1000 == 0:
            expected.append((row - applied) / lag)
        applied = applied + fine_step / lag * (row - applied)
    rate = lag_rates(fine[::1000], command[::1000], held, [lag])[..., 0]
    assert np.allclose(rate, expected, atol=1e-3 * np.max(np.abs(expected)))


@pytest.mark.parametrize('record', [
    TrialRecord(np.array([0.0, 1.0, 0.5]), *np.zeros((4, 3, 4))),
    TrialRecord(np.arange(3.0), *np.zeros((3, 3, 4)), np.zeros((3, 3))),
    TrialRecord(np.arange(3.0), *np.zeros((3, 3, 4)), np.full((3, 4), np.nan)),
    TrialRecord(np.arange(1.0), *np.zeros((4, 1, 4))),
    TrialRecord(np.arange(3.0), *np.zeros((4, 3, 3)))])
def test_malformed_records_are_a_value_error(record):
    identification = Identification(paper_setup().robot)
    with pytest.raises(ValueError):
        identification.add(record)
    with pytest.raises(ValueError, match='no data'):
        identification.estimate()


def test_the_data_of_another_prior_are_taken_back_and_of_another_filter_refused(planar):
    """The normal equations do not depend on the prior: an identification with another
    prior scale takes them back (same fingerprint) and estimates from them with its own."""
    identification, _ = identified(planar, planar.robot.perturbed(**MILD), 10)
    other = Identification(planar.robot, prior_scale=1.0, period=planar.settings.dt)
    assert other.fingerprint() == identification.fingerprint()
    other.restore(identification.state())
    assert other.samples == identification.samples and not other.estimate().reason
    smoother = Identification(planar.robot, smoothing=0.3, period=planar.settings.dt)
    assert smoother.fingerprint() != identification.fingerprint()


def test_settings_are_checked():
    robot = paper_setup().robot
    for options in ({'prior_scale': 0.0}, {'smoothing': -0.1}, {'prior_scale': np.nan},
                    {'period': -1e-3}, {'period': np.inf}, {'coulomb_widths': (0.0,)}):
        with pytest.raises(ValueError):
            Identification(robot, **options)
    with pytest.raises(ValueError):
        Identification('planar4')


# ------------------------------------------------------------ exact records
@pytest.mark.slow
@pytest.mark.parametrize('record_every', [1, 10])
def test_exact_records_of_planar4_recover_the_plant(planar, record_every):
    plant = planar.robot.perturbed(**MILD)
    identification, _ = identified(planar, plant, record_every)
    estimate, model = identification.estimate(), identification.model()
    assert estimate.signals == 'raw' and not estimate.reason
    assert np.allclose(estimate.viscous, 0.05, rtol=2e-3)
    assert np.all(estimate.coulomb < 1e-4) and np.all(estimate.armature < 1e-4)  # none
    assert np.all(estimate.coulomb_velocity == COULOMB_VELOCITY)
    assert np.all(model.coulomb_velocity == COULOMB_VELOCITY)
    assert estimate.torque_lag < 0.1 * planar.settings.dt  # none: the torque is applied
    held_out = planar.settings.run(planar.problem, plant, held_out_theta(planar)).record
    assert np.max(torque_error(planar.robot, plant, held_out)) > 0.05  # mismatch visible
    assert np.max(torque_error(model, plant, held_out)) < 1e-6
    for q in held_out.q[::100]:
        assert np.allclose(model.inertia(q), plant.inertia(q), rtol=1e-6, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize('record_every', [1, 10])
def test_coulomb_friction_of_the_simulators_step_is_identified_closely(planar, record_every):
    """The simulator's plant takes its Coulomb friction implicitly, at the velocity its 1 ms
    step ends with: where a joint reverses, that is no law of a continuous arm (an added
    inertia c h / v in tanh's linear zone, 0.2 kg m^2 on the light wrist with 2 N m).
    The identification is then close, not exact: the friction of the joints that move
    through their reversals to 5 %, the held-out torques 50 times and the held-out endpoint
    300 times closer than the nominal model's."""
    coulomb = np.array([0.5, 1.0, 0.2, 2.0])
    plant = planar.robot.perturbed(**MILD, coulomb_friction=coulomb)
    identification, trials = identified(planar, plant, record_every)
    estimate = identification.estimate()
    assert not estimate.reason
    assert np.allclose(estimate.coulomb[:3], coulomb[:3], rtol=0.05)
    held_out = planar.settings.run(planar.problem, plant, held_out_theta(planar)).record
    nominal_torque = np.max(torque_error(planar.robot, plant, held_out))
    assert np.max(torque_error(identification.model(), plant, held_out)) < nominal_torque / 50
    check = identification.validated_model(planar.settings, trials)
    predicted, nominal = endpoint_prediction_errors(planar, plant, check.plant)
    assert predicted < nominal / 300


def test_exact_records_of_a_plant_with_armature_recover_it(planar):
    """Rotor inertia (armature) is identified: the plant's torques and M(q) are recovered;
    the armature of joint 1 is not separable from link 1's inertia about its axis (both are
    r qdd_1 on joint 1 alone), the others are."""
    armature = np.array([0.05, 0.02, 0.01, 0.005])  # [kg m^2]
    plant = planar.robot.perturbed(**MILD)
    plant = plant.with_inertial_parameters(plant.inertial_parameters(), armature=armature)
    identification, _ = identified(planar, plant, 10)
    estimate, model = identification.estimate(), identification.model()
    assert estimate.armature[0] < 1e-9  # link 1's inertia has it (its prior: none)
    assert np.allclose(estimate.armature[1:], armature[1:], rtol=1e-3)
    held_out = planar.settings.run(planar.problem, plant, held_out_theta(planar)).record
    assert np.max(torque_error(model, plant, held_out)) < 1e-6
    for q in held_out.q[::100]:  # to 1e-8 of entries of ~1: the MAP ends within a few per
        # cent of a posterior sigma (posterior.DECREASE), of which 1e-8 here
        assert np.allclose(model.inertia(q), plant.inertia(q), rtol=1e-5, atol=1e-8)


def test_a_sharper_dry_friction_is_identified_with_its_width(planar):
    """A plant whose Coulomb friction is smoothed at 1e-3 rad/s (a sharper dry friction than
    the scenarios'): that width's regression fits, and the identified plant has it."""
    sharp = 1e-3
    assert sharp in COULOMB_WIDTHS
    plant = planar.robot.perturbed(**MILD, coulomb_friction=[0.5, 1.0, 0.2, 2.0])
    plant = plant.with_friction(coulomb_velocity=sharp)
    identification, _ = identified(planar, plant, 10)
    estimate, model = identification.estimate(), identification.model()
    assert np.all(estimate.coulomb_velocity == sharp)
    assert np.all(model.coulomb_velocity == sharp)
    assert np.allclose(estimate.coulomb, [0.5, 1.0, 0.2, 2.0], rtol=0.03)
    held_out = planar.settings.run(planar.problem, plant, held_out_theta(planar)).record
    nominal = np.max(torque_error(planar.robot, plant, held_out))
    assert np.max(torque_error(model, plant, held_out)) < nominal / 300


def test_a_record_of_an_arm_held_by_dry_friction_keeps_the_nominal_inertias(planar):
    """2 N m of Coulomb friction on every joint of the nominal planar4 (bench robust's
    coulomb_2): the nominal plan's trial barely moves the arm, three of its joints creeping
    below 0.05 rad/s. Such a record tells the friction, not the inertias: the nominal
    rigid body predicts its held-out torques better (BODY_MARGIN), so the inertias stay the
    nominal's and the friction is identified to 1 %. An arm whose inertias differ (MILD)
    has them estimated."""
    plant = planar.robot.perturbed(coulomb_friction=2.0)
    identification = Identification(planar.robot, period=planar.settings.dt)
    (_, trial), = planar.trials(plant, thetas=[planar.thetas[0]], record_every=10)
    speeds = np.max(np.abs(trial.record.qd), axis=0)  # [rad/s]
    assert np.sum(speeds < 0.05) == 3  # all joints but one creep
    identification.add(trial.record)
    estimate = identification.estimate()
    assert not estimate.reason and not estimate.rigid_body
    treatment = estimate.signals + ('_moving' if estimate.away_from_rest else '')
    scores = estimate.held_out
    assert scores[treatment] > (1.0 - BODY_MARGIN) ** 2 * scores[treatment + NOMINAL_BODY]
    assert np.allclose(estimate.inertial, planar.robot.inertial_parameters(), rtol=0, atol=1e-12)
    assert np.allclose(estimate.armature, planar.robot.model.armature, rtol=0, atol=1e-12)
    assert np.allclose(estimate.coulomb, 2.0, rtol=0.01)
    moving, _ = identified(planar, planar.robot.perturbed(**MILD), 10)
    assert moving.estimate().rigid_body


@pytest.mark.slow
def test_records_of_panda_with_coulomb_friction_identify_it_closely(panda):
    # Coulomb friction on the wrist too (the plant's implicit step does not chatter), but not
    # on joint 7: it hardly moves in this task (|qd| < COULOMB_VELOCITY nearly throughout),
    # where c tanh(qd / v) is a damping c / v that the data cannot tell from viscous b. The
    # friction taken at the step's end velocity makes the fit close, not exact (as planar4's).
    coulomb = [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.0]
    plant = panda.robot.perturbed(**MILD, coulomb_friction=coulomb)
    identification, _ = identified(panda, plant)
    estimate = identification.estimate()
    assert not estimate.reason
    assert np.allclose(estimate.coulomb, coulomb, atol=0.015)
    held_out = panda.settings.run(panda.problem, plant, held_out_theta(panda)).record
    nominal = np.max(torque_error(panda.robot, plant, held_out))
    assert nominal > 0.05
    assert np.max(torque_error(identification.model(), plant, held_out)) < nominal / 300


@pytest.mark.slow
@pytest.mark.parametrize('frictionloss', [0.1, 0.3])
def test_mujocos_friction_loss_is_identified_as_coulomb_friction(planar, frictionloss):
    """MuJoCo's friction loss (a soft constraint: a sticking joint's velocity removed with a
    9.5 ms time constant, its force depending on the acceleration) is no law of the velocity
    alone; its size is identified as the Coulomb friction, and the validated predictor
    forecasts a held-out endpoint far better than the nominal model."""
    true_robot = TrueRobot.from_scenario(planar.robot, {
        'engine': 'mujoco', 'damping': 0.05, 'armature': 0.01, 'frictionloss': frictionloss})
    identification, trials = identified(planar, true_robot, 10)
    estimate = identification.estimate()
    assert not estimate.reason
    assert np.allclose(estimate.coulomb, frictionloss, rtol=0.1)
    check = identification.validated_model(planar.settings, trials)
    predicted, nominal = endpoint_prediction_errors(planar, true_robot, check.plant)
    assert predicted < 0.05 * nominal


@pytest.mark.slow
@pytest.mark.parametrize('scenario', [{}, {'damping': 0.05, 'armature': 0.01}])
def test_a_continuous_arm_is_identified_at_the_steps_midpoint_and_predicted_by_rk4(
        planar, scenario):
    """MuJoCo integrates the arm continuously under the held torque (RK4): its records fit
    the dynamics at each step's midpoint with the step's mean acceleration, and the
    predictor validated on them is the identified plant integrated by RK4, which predicts a
    held-out endpoint to 10 um (the 'euler' step and the nominal model to over 1 mm)."""
    true_robot = TrueRobot.from_scenario(planar.robot, {**scenario, 'engine': 'mujoco'})
    identification, trials = identified(planar, true_robot)
    assert identification.estimate().signals == 'midpoint'
    check = identification.validated_model(planar.settings, trials)
    assert check.plant is not None and check.plant.integrator == 'rk4'
    predicted, nominal = endpoint_prediction_errors(planar, true_robot, check.plant)
    euler, _ = endpoint_prediction_errors(planar, true_robot, identification.predictor())
    assert predicted < 1e-5 and euler > 1e-3 and nominal > 1e-3


@pytest.mark.slow
@pytest.mark.parametrize('record_every', [1, 10])
def test_a_torque_lag_is_identified_and_predicted(planar, record_every):
    """A first-order actuator lag: the command leads the applied torque by its rate times
    the lag. The simulator's lag takes a fraction of each command at once (the continuous
    lag advanced by its 1 ms step: 9 ms to first order), and that is what is identified
    (to 2 %); the predictor simulates it as the step's lag of one step more, and predicts
    the lagging robot's trials far better than the same plant without the lag, and a
    held-out trial's endpoint 500 times better than the nominal model."""
    true_robot = TrueRobot.from_scenario(planar.robot, dict(MILD, torque_lag=0.01))
    identification, trials = identified(planar, true_robot, record_every)
    estimate = identification.estimate()
    step = planar.settings.dt
    assert not estimate.reason
    assert estimate.torque_lag == pytest.approx(0.01 - step, rel=0.02)
    predictor = identification.predictor()
    assert isinstance(predictor, TrueRobot)
    assert predictor.scenario['torque_lag'] == pytest.approx(estimate.torque_lag + step)
    check = identification.validated_model(planar.settings, trials)
    assert check.plant is not None and check.identified_error < 0.1 * check.nominal_error
    without = validate(planar.settings, identification.model(), trials)
    assert check.identified_error < 0.2 * without.identified_error
    predicted, nominal = endpoint_prediction_errors(planar, true_robot, predictor)
    assert predicted < nominal / 500


# ------------------------------------------------------------ noisy records
@pytest.mark.slow
@pytest.mark.parametrize('scenario', [
    dict(MILD, **NOISE), dict(MILD, coulomb_friction=0.5, **NOISE)])
def test_noisy_planar4_identification_is_physical_and_predicts_better(planar, scenario):
    true_robot = TrueRobot.from_scenario(planar.robot, scenario)
    identification, trials = identified(planar, true_robot)
    estimate, model = identification.estimate(), identification.model()
    assert estimate.signals == 'filtered' and not estimate.reason
    assert_physical(model, trials[0][1].record)
    identified_error, nominal_error = endpoint_prediction_errors(planar, true_robot, model)
    assert identified_error < 0.2 * nominal_error
    check = identification.validated_model(planar.settings, trials)
    assert check.plant is not None and check.identified_error < check.nominal_error
    if scenario.get('coulomb_friction'):
        assert np.allclose(estimate.coulomb, 0.5, atol=0.15)


@pytest.mark.slow
@pytest.mark.parametrize('noise, signals', [
    ({'torque_noise': 0.001}, 'raw'), ({'encoder_noise': 1e-8}, 'filtered')])
def test_the_signals_are_filtered_only_when_the_encoder_is_noisy(planar, noise, signals):
    """Torque noise alone is no reason to filter (the residual is referred to unfiltered
    samples); encoder noise, even 1e-8 rad, is (finite-difference qdd)."""
    identification, _ = identified(planar, TrueRobot.from_scenario(planar.robot,
                                                                   dict(MILD, **noise)))
    assert identification.estimate().signals == signals


@pytest.mark.slow
def test_noisy_panda_identification_is_physical_and_predicts_better(panda):
    true_robot = TrueRobot.from_scenario(panda.robot, dict(MILD, **NOISE))
    identification, trials = identified(panda, true_robot)
    estimate, model = identification.estimate(), identification.model()
    assert estimate.signals == 'filtered' and not estimate.reason
    assert_physical(model, trials[0][1].record)
    identified_error, nominal_error = endpoint_prediction_errors(panda, true_robot, model)
    assert identified_error < 0.2 * nominal_error
    assert identification.validated_model(panda.settings, trials).plant is not None


# ------------------------------------------------------------ validation
@pytest.mark.slow
def test_validation_rejects_what_the_data_does_not_support(planar):
    """Records of a heavy robot identify a heavy plant: the trials of a robot that is the
    nominal one refute it, and the plant is not used; the heavy robot's trials accept it."""
    heavy = planar.robot.perturbed(mass_scale=1.3, viscous_friction=0.3)
    identification, heavy_trials = identified(planar, heavy)
    accepted = identification.validated_model(planar.settings, heavy_trials)
    assert accepted.plant is not None and accepted.reason == ''
    assert accepted.identified_error < 1e-3 * accepted.nominal_error
    rejected = identification.validated_model(planar.settings, planar.trials(planar.robot))
    assert rejected.plant is None and 'no better than the nominal' in rejected.reason
    assert rejected.identified_error > rejected.nominal_error
    with pytest.raises(ValueError):
        validate(planar.settings, planar.robot, [])
    with pytest.raises(ValueError, match='record'):
        validate(planar.settings, planar.robot,
                 [(planar.problem, dataclasses.replace(heavy_trials[0][1], record=None))])


def test_a_plant_that_cannot_predict_best_is_not_run_on_every_trial(planar, monkeypatch):
    """validate runs a plant only until its squared path errors exceed the best plant's
    sum: a far heavier plant stops after one trial of three; the plant chosen and its RMS
    error [rad] are those of every plant run on every trial (a naive loop), in either
    order of the plants."""
    heavy = planar.robot.perturbed(mass_scale=1.3, viscous_friction=0.3)
    heavier = planar.robot.perturbed(mass_scale=3.0, viscous_friction=0.3)
    trials = planar.trials(heavy, planar.thetas + (held_out_theta(planar),))

    def rms(plant):
        squares = []
        for problem, trial in trials:
            run = planar.settings.run(problem, plant, trial.theta)
            predicted = np.column_stack([np.interp(trial.record.t, run.record.t, column)
                                         for column in run.record.q.T])
            squares.append(((predicted - trial.record.q) ** 2).ravel())
        return float(np.sqrt(np.mean(np.concatenate(squares))))

    runs = {}
    original = validation_module._path_error

    def counted(settings, problem, plant, trial):
        runs[id(plant)] = runs.get(id(plant), 0) + 1
        return original(settings, problem, plant, trial)
    monkeypatch.setattr(validation_module, '_path_error', counted)
    for plants in ([heavy, heavier], [heavier, heavy]):
        runs.clear()
        check = validate(planar.settings, plants, trials)
        assert check.plant is heavy
        assert check.identified_error == pytest.approx(rms(heavy), rel=1e-12)
        assert check.identified_error < 0.01 * rms(heavier)
        assert runs[id(heavy)] == 3
        assert runs[id(heavier)] == (1 if plants[0] is heavy else 3)


def test_numerical_failure_gives_the_nominal_model_with_a_reason(planar):
    trial = planar.trials(planar.robot, planar.thetas[:1])[0][1]
    record = trial.record
    huge = TrialRecord(record.t, record.q, record.qd, record.qdd, 1e300 * record.tau)
    identification = Identification(planar.robot)
    with np.errstate(all='ignore'):
        identification.add(huge)
        estimate = identification.estimate()
    assert 'identification failed' in estimate.reason
    assert np.array_equal(identification.model().inertial_parameters(),
                          planar.robot.inertial_parameters())
    check = identification.validated_model(planar.settings, [(planar.problem, trial)])
    assert check.plant is None and check.reason == estimate.reason


@pytest.mark.bench
def test_bench_rows_measure_identified_against_nominal(capsys):
    main(['--only', 'lag_10ms'])  # a lag: identified with the plant, and used
    printed = capsys.readouterr().out.splitlines()
    rows = {row['scenario']: row for row in report('planar4', {
        'mild': MILD, 'mujoco': {'engine': 'mujoco', 'damping': 0.05}})}
    mild, mujoco = rows['mild'], rows['mujoco']
    assert mild['accepted'] and mild['signals'] == 'raw'
    assert mild['torque'][0] < 1e-6 < 0.05 < mild['torque'][1]
    assert mild['endpoint'][0] < 1e-6 < 0.1 < mild['endpoint'][1]
    assert mujoco['torque'] is None and mujoco['endpoint'][0] < mujoco['endpoint'][1]
    assert printed[1].split()[:2] == ['planar4', 'lag_10ms'] and printed[1].endswith(' yes')
