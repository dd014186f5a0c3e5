"""Store-side trust checks of learned tasks (check_task) and the P_AB cache.

References are independent: the planar arm's closed-form forward kinematics and the
double integral of the monomial basis written out, and J_c = 1/2 theta^T S_Q theta by
quadrature of u(t)^T Q u(t).
"""

import numpy as np
import pytest

from paramlearn_ros.core.knowledge import store as store_module
from core_fixtures import THETA0, paper_setup, planar_fk
from paramlearn_ros.core.structure.basis import Structure
from paramlearn_ros.core.knowledge.store import KnowledgeStore
from paramlearn_ros.core.knowledge.tasks import LearnedTask, TaskChecks, check_task

SETUP = paper_setup()
Q = np.array([4.0, 3.0, 2.0, 1.0])


def theta0_endpoint():
    """q_T = q0 + (t^2/2, t^3/6, t^4/12) theta_i at T = 1 (eqn 18), then planar FK."""
    coefficients = THETA0.reshape(4, 3) @ np.array([1 / 2, 1 / 6, 1 / 12])
    return planar_fk(SETUP.q0 + coefficients)


def theta0_cost():
    t = np.linspace(0.0, 1.0, 20001)
    u = THETA0.reshape(4, 3) @ np.vstack([np.ones_like(t), t, t ** 2])
    return 0.5 * np.trapezoid(Q @ u ** 2, t)


def task(goal=None, theta=THETA0, cost=None, trials=3, structure=None):
    return LearnedTask(SETUP.knowledge_key, structure or SETUP.structure, SETUP.q0, SETUP.qd0,
                       theta0_endpoint() if goal is None else goal, theta,
                       theta0_cost() if cost is None else cost, trials)


def check(candidate, **bounds):
    check_task(candidate, SETUP.robot, SETUP.weights, TaskChecks(**bounds))


def test_a_task_whose_theta_reaches_its_goal_at_its_cost_is_accepted():
    check(task())
    check(task(goal=theta0_endpoint() + [0.2, 0.0]))  # within goal_radius 0.25 m


@pytest.mark.parametrize('make, reason', [
    (lambda: task(goal=[0.8, 1.9]), 'from its goal'),  # theta learned elsewhere
    (lambda: task(goal=[1e308, 1e308]), 'm away'),
    (lambda: task(cost=0.5), 'disagrees with J_c'),
    (lambda: task(cost=-1e9), 'not a finite non-negative'),
    (lambda: task(theta=np.full(12, 1e300)), 'max_theta'),
    (lambda: task(trials=10 ** 7), 'trials'),
    (lambda: task(structure=Structure('laguerre', 17, 1.0, 4), theta=np.zeros(68), cost=0.0),
     'max_structure_size'),
])
def test_an_implausible_task_is_refused_with_its_reason(make, reason):
    with pytest.raises(ValueError, match=reason):
        check(make())


def test_the_bounds_are_parameters():
    check(task(goal=[0.8, 1.9]), goal_radius=10.0)
    check(task(goal=[0.8, 1.9]), goal_radius=0.0)  # 0: a true robot unlike the model
    with pytest.raises(ValueError, match='m away'):
        check(task(goal=[2e3, 0.0]), goal_radius=0.0)
    with pytest.raises(ValueError, match='from its goal'):
        check(task(goal=theta0_endpoint() + [0.2, 0.0]), goal_radius=0.1)
    with pytest.raises(ValueError, match='goal_radius >= 0'):
        TaskChecks(goal_radius=-1.0)


def test_transforms_are_computed_once_per_structure_pair(monkeypatch):
    calls = []

    def counted(source, target):
        calls.append((source, target))
        return original(source, target)
    original = store_module.transform
    monkeypatch.setattr(store_module, 'transform', counted)
    store = KnowledgeStore()
    quadratic = Structure('monomial', 2, 1.0, 4)
    rng = np.random.default_rng(3)
    for _ in range(5):
        store.add(LearnedTask('arm', quadratic, SETUP.q0, SETUP.qd0, rng.uniform(0, 2, 2),
                              rng.normal(size=8), 1.0, 1))
        found = store.query('arm', SETUP.structure, SETUP.q0, SETUP.qd0, [1.0, 1.0])
        assert found is not None and found.residual < 1e-9  # degree 1 -> 2 is exact
    assert calls == [(quadratic, SETUP.structure)]


def test_stored_tasks_beyond_max_structure_size_are_not_indexed(tmp_path):
    """A row stored before the checks (or by another tool) survives in the file, unused."""
    database = tmp_path / 'knowledge.db'
    huge = Structure('laguerre', 40, 1.0, 4)
    with_huge = KnowledgeStore(database)
    with_huge.add(LearnedTask('arm', huge, SETUP.q0, SETUP.qd0, [1.0, 1.0], np.ones(160),
                              1.0, 1))
    with_huge.add(LearnedTask('arm', SETUP.structure, SETUP.q0, SETUP.qd0, [1.5, 1.0],
                              np.ones(12), 1.0, 1))
    with_huge.close()
    store = KnowledgeStore(database, max_structure_size=16)
    assert (store.count(), store.unindexed) == (1, 1)
    found = store.query('arm', SETUP.structure, SETUP.q0, SETUP.qd0, [1.0, 1.0])
    assert found.residual == 0.0 and len(found.task_ids) == 1
    store.close()
