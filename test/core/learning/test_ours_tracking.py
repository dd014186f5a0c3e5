"""'ours' on an arm that reports joint states, not torques (a joint_trajectory_controller):
it learns the arm's error at rest from the trials and plans later goals on it, in fewer
trials than 'plain'; core only, the arm a PD on a gravity compensation 5 % off."""

import numpy as np

from core_fixtures import spatial_setup
from paramlearn_ros.bench.robust import SPATIAL_OFFSETS
from paramlearn_ros.core.learning.memory import RobotMemory
from paramlearn_ros.core.learning.methods import run_method
from paramlearn_ros.core.learning.results import TrialResult
from paramlearn_ros.core.learning.tracking import TrackingRecord
from paramlearn_ros.core.sim.closed_loop import ControllerSettings

KP = np.array([900, 2350, 1540, 1500, 250, 150, 50], float)  # [N m/rad] the arm's PD


class GravityErrorArm:
    """Settled trials of an arm whose joints rest at the reference plus 0.05 g(q) / kp,
    each with its TrackingRecord (no torques)."""

    def __init__(self, problem):
        self.problem, self.n = problem, problem.robot.nq
        self.start = problem.q0 + self.rest_error(problem.q0)

    def rest_error(self, q):
        zero = np.zeros(self.n)
        return 0.05 * self.problem.robot.inverse_dynamics(q, zero, zero) / KP

    def __call__(self, theta):
        p = self.problem
        q_end = p.final_joints(theta) + self.rest_error(p.final_joints(theta))
        t = np.linspace(-0.05, p.structure.T, 20)
        record = TrackingRecord(t, np.tile(q_end, (20, 1)), np.zeros((20, self.n)),
                                self.start, np.zeros(self.n), q_end, False)
        return TrialResult(np.asarray(theta, float).copy(), p.robot.fk(q_end), q_end,
                           np.zeros(self.n), record)


def test_ours_plans_later_goals_on_the_learned_error_at_rest():
    setup, _ = spatial_setup('panda_jtc.yaml')
    settings = ControllerSettings(setup.robot, 1e-3, 0.0, 0.0, 0.01)
    trials = {}
    for method in ('ours', 'plain'):
        memory = RobotMemory(settings)
        for offset in SPATIAL_OFFSETS[:2]:
            problem = setup.problem(setup.robot.fk(setup.q0) + np.array(offset))
            result = run_method(method, problem, setup.criterion(problem),
                                GravityErrorArm(problem), settings=settings, memory=memory,
                                tolerance=1e-4, max_trials=10, random_starts=4)
            assert result.converged, result.reason
            trials.setdefault(method, []).append(result.trials)
        if method == 'ours':
            assert memory.closed_loop is not None and 'gravity' in memory.closed_loop.form
            assert 'closed loop learned' in result.reason
    assert trials['ours'][0] == trials['plain'][0] == 2  # nothing known on the first goal
    assert trials['ours'][1] == 1 < trials['plain'][1]


class ScaledTracker(GravityErrorArm):
    """An ideal position interface (the joints follow the reference) seen by a tracker whose
    scale is 2 % off: the endpoint's residual grows with every aim correction."""

    def rest_error(self, q):
        return np.zeros(self.n)

    def __call__(self, theta):
        result = super().__call__(theta)
        result.endpoint = 1.02 * result.endpoint
        return result


def test_ours_carries_the_residuals_gain_to_the_next_goal():
    setup, _ = spatial_setup('panda_jtc.yaml')
    settings = ControllerSettings(setup.robot, 1e-3, 0.0, 0.0, 0.01)
    memory, trials, first = RobotMemory(settings), [], None
    for offset in SPATIAL_OFFSETS[:2]:
        problem = setup.problem(setup.robot.fk(setup.q0) + np.array(offset))
        result = run_method('ours', problem, setup.criterion(problem), ScaledTracker(problem),
                            settings=settings, memory=memory, tolerance=1e-4, max_trials=10,
                            random_starts=4)
        assert result.converged, result.reason
        trials.append(result.trials)
        first = memory.aim_gain if first is None else first
    assert memory.closed_loop is None  # the joints tell nothing: e = 0
    np.testing.assert_allclose(first, 1.02 * np.eye(3), atol=1e-3)  # the scale, learned
    assert trials == [3, 2]  # the second goal's second trial lands on the scaled tracker


def test_a_first_plan_that_needs_more_than_the_learned_effect_is_not_taken(monkeypatch):
    """The second goal's first trial is planned on the error learned at rest, whose
    correction is of the size of the effect the model was validated on; where the plan
    needs more than TRUST_EFFECT times that effect, trial 1 is the nominal optimum and the
    reason says why."""
    from paramlearn_ros.core.learning import ours
    setup, _ = spatial_setup('panda_jtc.yaml')
    settings = ControllerSettings(setup.robot, 1e-3, 0.0, 0.0, 0.01)
    problems = [setup.problem(setup.robot.fk(setup.q0) + np.array(offset))
                for offset in SPATIAL_OFFSETS[:2]]

    def learn(memory, problem):
        return run_method('ours', problem, setup.criterion(problem), GravityErrorArm(problem),
                          settings=settings, memory=memory, tolerance=1e-4, max_trials=10,
                          random_starts=4)
    memory = RobotMemory(settings)
    assert learn(memory, problems[0]).converged
    memory.refresh()
    model = memory.closed_loop
    assert model is not None
    theta = problems[1].structure.check_theta(np.zeros(problems[1].structure.dim))
    correction = np.linalg.norm(memory.predict(problems[1], theta) - problems[1].endpoint(theta))
    assert 0 < correction <= ours.TRUST_EFFECT * model.nominal_score  # the effect's size
    assert ours._within_learned_effect(problems[1], memory, theta)
    monkeypatch.setattr(ours, 'TRUST_EFFECT', 1e-3 * correction / model.nominal_score)
    assert not ours._within_learned_effect(problems[1], memory, theta)
    result = learn(memory, problems[1])
    assert result.converged and result.trials == 2  # as on the nominal model (plain's 2)
    assert 'trial 1 is the nominal optimum' in result.reason
    assert 'validated on' in result.reason
