"""The robot memory keeps the closed loop learned from joint states across goals and
restarts (core.learning.memory with core.learning.tracking): save and load round trip."""

import numpy as np

from paramlearn_ros.core.config import build_setup, node_parameters
from paramlearn_ros.core.learning.memory import RobotMemory
from paramlearn_ros.core.learning.results import TrialResult
from paramlearn_ros.core.learning.tracking import RIGID_FORM, TrackingModel, TrackingRecord
from paramlearn_ros.core.sim.closed_loop import ControllerSettings

OFFSET = np.array([3e-4, -2e-4, 1e-4, -1e-4])  # [rad] a constant error at rest


def trial(problem, theta):
    """A settled trial of an arm that stops OFFSET from every rest point."""
    n = problem.robot.nq
    q_end = problem.final_joints(theta) + OFFSET
    t = np.linspace(-0.05, problem.structure.T, 30)
    record = TrackingRecord(t, np.tile(q_end, (30, 1)), np.zeros((30, n)),
                            problem.q0 + OFFSET, np.zeros(n), q_end, False)
    return TrialResult(theta, problem.robot.fk(q_end), q_end, np.zeros(n), record)


def test_the_learned_closed_loop_survives_a_restart(tmp_path):
    setup = build_setup(node_parameters('planar4_jtc.yaml', 'learner'))
    settings = ControllerSettings(setup.robot, 1e-3, 0.0, 0.0, 0.01)
    problem = setup.problem(np.array([2.0, 1.5]))
    memory = RobotMemory(settings)
    rng = np.random.default_rng(1)
    thetas = [rng.normal(0.0, 1.0, problem.structure.dim) for _ in range(3)]
    for theta in thetas:
        memory.observe(problem, trial(problem, theta))
    assert memory.closed_loop is not None and memory.closed_loop.kind == 'static'
    assert 'closed loop learned' in memory.note
    new = rng.normal(0.0, 1.0, problem.structure.dim)
    expected = problem.robot.fk(problem.final_joints(new) + OFFSET)
    np.testing.assert_allclose(memory.predict(problem, new), expected, atol=1e-12)
    memory.remember(problem, expected, np.zeros(2), new)
    memory.keep_aim_gain(np.diag([1.02, 1.03]))  # the residual's gain where the goal ended
    path = tmp_path / 'memory.npz'
    memory.save(path)
    loaded = RobotMemory.load(path, settings, setup.problem(np.array([1.0, 1.0])))
    assert loaded.closed_loop is not None and loaded.closed_loop.form == memory.closed_loop.form
    np.testing.assert_allclose(loaded.predict(problem, new), memory.predict(problem, new),
                               atol=1e-15)
    assert len(loaded.tracked) == 3 and len(loaded.learned) == 1
    np.testing.assert_array_equal(loaded.aim_gain, np.diag([1.02, 1.03]))
    loaded.keep_aim_gain(np.diag([1.0, 100.0]))  # too ill-conditioned to carry: not kept
    np.testing.assert_array_equal(loaded.aim_gain, np.diag([1.02, 1.03]))
    for (_, theta, record), (_, theta2, record2) in zip(memory.tracked, loaded.tracked):
        np.testing.assert_array_equal(theta, theta2)
        np.testing.assert_array_equal(record.q, record2.q)
        assert record.at_final_time == record2.at_final_time
    # a trial without a record (a dry run) leaves the nominal model
    loaded.observe(problem, TrialResult(new, expected, np.zeros(4), np.zeros(4)))
    assert loaded.closed_loop is None and 'closed loop not used' in loaded.note


def test_the_offsets_on_a_rigid_body_loop_are_its_predictions_one_at_a_time():
    setup = build_setup(node_parameters('planar4_jtc.yaml', 'learner'))
    settings = ControllerSettings(setup.robot, 1e-3, 0.0, 0.0, 0.01)
    memory = RobotMemory(settings)
    # a PD of about 6 Hz per joint with Coulomb friction and rotor inertia (p, d, a, c, m)
    coefficients = tuple(np.array(row) for row in (
        (2600.0, 137.0, 0.0, -0.5, 0.05), (1700.0, 90.0, 0.0, -0.4, 0.0),
        (1000.0, 54.0, 0.0, -0.3, 0.02), (470.0, 25.0, 0.0, -0.2, 0.01)))
    model = TrackingModel('rigid', RIGID_FORM, coefficients, np.full(4, 1e-4), 1e-5, 1e-2, 6)
    memory.closed_loop = model
    rng = np.random.default_rng(4)
    goals = [np.array(goal) for goal in ((2.0, 1.5), (2.0, 1.0), (1.5, 1.2), (1.0, 1.5))]
    for goal in goals:
        problem = setup.problem(goal)
        theta = rng.normal(0.0, 2.0, problem.structure.dim)
        memory.remember(problem, goal + rng.normal(0.0, 1e-3, 2), np.zeros(2), theta)
    offset = memory.offset(np.array([1.6, 1.4]))  # every learned goal's run side by side
    assert len(model.runs) == len(goals)
    alone = TrackingModel('rigid', RIGID_FORM, coefficients, np.full(4, 1e-4), 1e-5, 1e-2, 6)
    for index, learned in enumerate(memory.learned):
        expected = alone.endpoint_map(learned.problem, learned.theta)(learned.theta)
        np.testing.assert_allclose(memory.current_offset(index),
                                   setup.robot.fk(expected) - learned.reached, atol=1e-12)
    assert np.all(np.isfinite(offset)) and np.linalg.norm(offset) > 1e-4  # the lag at T
