"""The learner's compute made faster, its results the same to the bit: closed_loop_sensitivity
linearises the run it is given as one it simulates itself (its compiled pass against the pass
in numpy: test_tangent.py); plan_closed_loop linearises only the iterates it plans from; a
noiseless run repeated is the one kept, and so are a plan's path extrema; inertia_diagonal
reads CRBA's diagonal without filling in the matrix."""

import numpy as np
import pytest

from core_fixtures import paper_setup, spatial_setup
from paramlearn_ros.core.learning import closed_loop_planning, ours, planning
from paramlearn_ros.core.learning.cold_start import feedback_theta
from paramlearn_ros.core.learning.closed_loop_planning import plan_closed_loop
from paramlearn_ros.core.learning.memory import RobotMemory
from paramlearn_ros.core.sim import closed_loop
from paramlearn_ros.core.sim.closed_loop import (ControllerSettings, closed_loop_run,
                                                 closed_loop_sensitivity)
from paramlearn_ros.core.model.problem import PointToPoint
from paramlearn_ros.core.sim.true_robot import TrueRobot
from paramlearn_ros.core.structure.basis import Structure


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


def test_a_noiseless_run_repeated_is_the_one_kept(monkeypatch):
    """The same theta on the same plant is simulated once: the repeat is a copy of the kept
    run, equal to the bit to a fresh simulation; what a caller does to it does not reach the
    kept one; a plant changed in place, or a noisy one, is simulated again."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    settings = ControllerSettings(setup.robot)
    plant = setup.robot.perturbed(coulomb_friction=0.5)
    theta = feedback_theta(problem)
    simulated, run = [], TrueRobot.run
    monkeypatch.setattr(TrueRobot, 'run', lambda self, *args, **kwargs: (
        simulated.append(1), run(self, *args, **kwargs))[1])
    first = settings.run(problem, plant, theta)
    first.record.q[:] = 0.0
    first.q_final[:] = 0.0
    again = settings.run(problem.with_goal((1.0, 1.0)), plant, theta)
    assert len(simulated) == 1
    closed_loop._RUNS.clear()
    fresh = settings.run(problem, plant, theta)
    assert len(simulated) == 2
    assert np.array_equal(again.record.q, fresh.record.q)
    assert np.array_equal(again.q_final, fresh.q_final) and again.q_final is not fresh.q_final
    plant.coulomb_friction[0] = 0.4
    changed = settings.run(problem, plant, theta)
    assert len(simulated) == 3 and not np.array_equal(changed.q_final, fresh.q_final)
    noisy = TrueRobot(plant, {'encoder_noise': 1e-4})
    runs = [settings.run(problem, noisy, theta, trial_index=k) for k in (0, 1)]
    assert len(simulated) == 5 and not np.array_equal(runs[0].q_final, runs[1].q_final)


def test_the_plan_linearises_only_the_iterates_it_steps_from(monkeypatch):
    """Coulomb friction: full steps of the closed-loop plan overshoot and are back-tracked
    (its test in test_adaptation); each iterate is simulated once, and linearised (once)
    only when a step is taken from it: a J_c re-plan, or a correction of the miss once
    J_c is settled."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    criterion = setup.criterion(problem)
    settings = ControllerSettings(setup.robot)
    plant = setup.robot.perturbed(coulomb_friction=0.5)
    planned, linearised, simulated = [], [], []
    plan = closed_loop_planning.plan_optimal
    sensitivity = closed_loop_planning.closed_loop_sensitivity
    run = closed_loop_planning.closed_loop_run

    def counted(*args, **kwargs):
        planned.append(1)
        return plan(*args, **kwargs)

    def linearise(problem, settings, plant, theta, run=None):
        linearised.append(np.array(theta).tobytes())
        if run is None:
            simulated.append(np.array(theta).tobytes())
        return sensitivity(problem, settings, plant, theta, run)

    def simulate(problem, settings, plant, theta):
        simulated.append(np.array(theta).tobytes())
        return run(problem, settings, plant, theta)

    monkeypatch.setattr(closed_loop_planning, 'plan_optimal', counted)
    monkeypatch.setattr(closed_loop_planning, 'closed_loop_sensitivity', linearise)
    monkeypatch.setattr(closed_loop_planning, 'closed_loop_run', simulate)
    start = feedback_theta(problem)
    theta, _, reason = plan_closed_loop(problem, criterion, settings, plant, start,
                                        [problem.final_joints(start)], accept_error=1e-4)
    assert theta is not None, reason
    assert len(set(simulated)) == len(simulated) and len(set(linearised)) == len(linearised)
    assert set(linearised) <= set(simulated) and len(linearised) < len(simulated)
    assert 0 < len(planned) <= len(linearised)


def test_the_local_plan_linearises_only_the_iterates_it_steps_from(monkeypatch):
    """ours._local_plan on a plant with Coulomb friction: each iterate is simulated once,
    and linearised (from that simulation) only when a Gauss-Newton step is taken from it;
    the iterate that meets the aim is not linearised."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    criterion = setup.criterion(problem)
    settings = ControllerSettings(setup.robot)
    memory = RobotMemory(settings)
    memory.plant = setup.robot.perturbed(coulomb_friction=0.5)
    linearised, simulated = [], []
    sensitivity, run = ours.closed_loop_sensitivity, ours.closed_loop_run

    def linearise(problem, settings, plant, theta, run=None):
        assert run is not None  # the iterate's simulation, not another
        linearised.append(np.array(theta).tobytes())
        return sensitivity(problem, settings, plant, theta, run)

    def simulate(problem, settings, plant, theta):
        simulated.append(np.array(theta).tobytes())
        return run(problem, settings, plant, theta)

    monkeypatch.setattr(ours, 'closed_loop_sensitivity', linearise)
    monkeypatch.setattr(ours, 'closed_loop_run', simulate)
    start = feedback_theta(problem)
    aim = problem.robot.fk(settings.run(problem, memory.plant, start).q_final) + np.array(
        [2e-3, -1e-3])
    theta, iterations = ours._local_plan(problem, criterion, memory, start, aim, 1e-4)
    assert theta is not None and iterations >= 3
    assert len(simulated) == iterations and len(set(simulated)) == len(simulated)
    assert linearised == simulated[:-1]


@pytest.mark.parametrize('config', ['planar4.yaml', 'panda.yaml'])
def test_the_inertia_diagonal_is_the_inertias(config):
    robot = paper_setup().robot if config == 'planar4.yaml' else spatial_setup(config)[0].robot
    rng = np.random.default_rng(3)
    for q in rng.uniform(robot.lower, robot.upper, size=(20, robot.nq)):
        assert np.array_equal(robot.inertia_diagonal(q), np.diag(robot.inertia(q)))


def test_a_path_checked_again_is_not_computed_again(monkeypatch):
    """A plan's path extrema, asked for again (its polish starts from the theta just
    checked), are the ones kept: copies, equal to the bit; another theta is computed."""
    setup = paper_setup()
    problem = setup.problem((1.5, 1.2))
    endpoint_map = planning.LinearEndpoint.nominal(problem)
    computed, exact = [], planning._exact_extrema
    monkeypatch.setattr(planning, '_exact_extrema', lambda *args: (
        computed.append(1), exact(*args))[1])
    theta = feedback_theta(problem)
    first = planning._path_extrema(problem, endpoint_map, theta, planning.PATH_SAMPLES)
    first[1][:] = 0.0
    again = planning._path_extrema(problem, endpoint_map, theta.copy(), planning.PATH_SAMPLES)
    assert len(computed) == 1
    for kept, fresh in zip(again, exact(problem, endpoint_map, theta, planning.PATH_SAMPLES)):
        assert np.array_equal(kept, fresh)
    planning._path_extrema(problem, endpoint_map, 1.01 * theta, planning.PATH_SAMPLES)
    assert len(computed) == 2


@pytest.mark.parametrize('family', ('monomial', 'minjerk', 'resttorest'))
def test_polynomial_path_extrema_are_the_basis_ones(monkeypatch, family):
    """The extrema of a polynomial structure's path, from its power series by Horner's rule
    and Illinois steps, are those from its basis values by bisection (the times where the
    path is not flat, the values to rounding)."""
    setup, _ = spatial_setup('panda.yaml')
    rng = np.random.default_rng(3)
    structure = Structure(family, 4, 1.0, setup.robot.nq)
    problem = PointToPoint(setup.robot, structure, setup.q0, setup.qd0,
                           setup.robot.fk(setup.q0))
    endpoint_map = planning.LinearEndpoint.nominal(problem)
    thetas = [3.0 * rng.standard_normal(structure.dim) for _ in range(5)]
    fast = [planning._exact_extrema(problem, endpoint_map, th, 41) for th in thetas]
    monkeypatch.setattr(Structure, 'power_series', lambda self, order=0: None)
    slow = [planning._exact_extrema(problem, endpoint_map, th, 41) for th in thetas]
    for a, b in zip(fast, slow):
        assert np.allclose(a[1], b[1], rtol=0, atol=1e-14)
        assert np.allclose(a[3], b[3], rtol=0, atol=1e-14)
        assert np.mean(np.isclose(a[0], b[0], rtol=0, atol=1e-12)) > 0.8
