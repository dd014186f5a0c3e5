"""Knowledge transfer (§3.2): the IDW estimate against a naive loop, and the SQLite store."""

import json
import shutil
import sqlite3

import numpy as np
import pytest

from core_fixtures import TABLE2_GOALS, paper_setup
from paramlearn_ros.core.knowledge import persistence, store as store_module
from paramlearn_ros.core.structure.basis import Structure, transform
from paramlearn_ros.core.knowledge.tasks import KnowledgeError, LearnedTask
from paramlearn_ros.core.knowledge.store import KnowledgeStore
from paramlearn_ros.core.knowledge.idw import distance, estimate
from paramlearn_ros.core.learning.results import ModelExecutor
from paramlearn_ros.core.learning.planning import learn_optimal

RNG = np.random.default_rng(41)
GOALS = RNG.uniform(0.5, 2.0, size=(7, 2))
THETAS = RNG.normal(size=(7, 12))
NEW_GOAL = np.array([1.3, 1.1])
MONOMIAL3 = Structure('monomial', 3, 1.0, 4)
Q0 = np.array([0.45, -0.9, 0.9, -0.9]) * np.pi
QD0 = np.zeros(4)


def naive_idw(goal, goals, thetas):
    """eqns (11)-(13) written out: a_i = 1 / |y*_N - y*_i|^2, theta = sum a_i theta_i / sum a_i."""
    numerator, denominator = np.zeros(thetas.shape[1]), 0.0
    for goal_i, theta_i in zip(goals, thetas):
        d = np.sqrt(sum((a - b) ** 2 for a, b in zip(goal, goal_i)))
        numerator += theta_i / d ** 2
        denominator += 1 / d ** 2
    return numerator / denominator


def make_task(goal, theta, robot='planar4', structure=MONOMIAL3, q0=Q0, cost=1.0):
    return LearnedTask(robot, structure, q0, QD0, goal, theta, cost, trials=1, compute_s=0.01)


# --------------------------------------------------------------------- estimate
def test_idw_matches_the_naive_formula():
    theta, used, d = estimate(NEW_GOAL, GOALS, THETAS)
    np.testing.assert_allclose(theta, naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-13)
    assert sorted(used) == list(range(7))
    np.testing.assert_allclose(d, np.linalg.norm(GOALS[used] - NEW_GOAL, axis=1))
    assert np.all(np.diff(d) >= 0)


def test_idw_is_invariant_to_the_order_of_the_tasks():
    order = RNG.permutation(7)
    np.testing.assert_allclose(estimate(NEW_GOAL, GOALS[order], THETAS[order])[0],
                               estimate(NEW_GOAL, GOALS, THETAS)[0], rtol=1e-13)


def test_idw_is_a_convex_combination_pulled_to_the_nearest():
    theta = estimate(NEW_GOAL, GOALS, THETAS)[0]
    assert np.all(theta <= THETAS.max(0) + 1e-12) and np.all(theta >= THETAS.min(0) - 1e-12)
    near = GOALS[3] + 1e-4
    np.testing.assert_allclose(estimate(near, GOALS, THETAS)[0], THETAS[3], atol=1e-5)


def test_exact_hit_returns_the_learned_theta():
    theta, used, d = estimate(GOALS[4], GOALS, THETAS)
    np.testing.assert_array_equal(theta, THETAS[4])
    assert list(used) == [4] and list(d) == [0.0]
    twice = np.vstack([GOALS, GOALS[4]])
    theta, used, _ = estimate(GOALS[4], twice, np.vstack([THETAS, THETAS[0]]))
    np.testing.assert_allclose(theta, (THETAS[4] + THETAS[0]) / 2)
    assert sorted(used) == [4, 7]


def test_unweighted_is_the_mean_and_nearest_is_the_nearest():
    np.testing.assert_allclose(estimate(NEW_GOAL, GOALS, THETAS, 'mean')[0], THETAS.mean(0),
                               rtol=1e-13)
    nearest = np.argmin(np.linalg.norm(GOALS - NEW_GOAL, axis=1))
    theta, used, _ = estimate(NEW_GOAL, GOALS, THETAS, 'nearest')
    np.testing.assert_array_equal(theta, THETAS[nearest])
    assert list(used) == [nearest]


def test_k_nearest_uses_only_the_k_closest():
    order = np.argsort(np.linalg.norm(GOALS - NEW_GOAL, axis=1))
    theta, used, _ = estimate(NEW_GOAL, GOALS, THETAS, neighbours=3)
    assert list(used) == list(order[:3])
    np.testing.assert_allclose(theta, naive_idw(NEW_GOAL, GOALS[order[:3]],
                                                THETAS[order[:3]]), rtol=1e-13)
    np.testing.assert_allclose(estimate(NEW_GOAL, GOALS, THETAS, 'mean', neighbours=2)[0],
                               THETAS[order[:2]].mean(0), rtol=1e-13)
    # more neighbours than tasks: all of them
    np.testing.assert_allclose(estimate(NEW_GOAL, GOALS, THETAS, neighbours=50)[0],
                               naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-13)


@pytest.mark.parametrize('arguments', [
    (NEW_GOAL, GOALS, THETAS, 'gaussian'), (NEW_GOAL, GOALS, THETAS[:5]),
    (np.array([1.0, 1.0, 1.0]), GOALS, THETAS), (NEW_GOAL, np.zeros((0, 2)), np.zeros((0, 12))),
])
def test_estimate_rejects_bad_inputs(arguments):
    with pytest.raises(ValueError):
        estimate(*arguments)


def test_task_distance_is_the_theta_norm():
    assert distance(THETAS[0], THETAS[1]) == pytest.approx(
        np.sqrt(np.sum((THETAS[0] - THETAS[1]) ** 2)))


def test_interpolating_the_table2_optima_for_a_new_goal():
    # §5: weighted estimate for [1.7, 1.6] lands within 0.06 (paper 0.05), unweighted worse
    setup = paper_setup()
    thetas = []
    for goal in TABLE2_GOALS:
        problem = setup.problem(goal)
        thetas.append(learn_optimal(problem, setup.criterion(problem), ModelExecutor(problem),
                                    random_starts=8).theta)
    new = setup.problem((1.7, 1.6))
    errors = {w: np.linalg.norm(new.endpoint(estimate(new.goal, TABLE2_GOALS, thetas, w)[0])
                                - new.goal) for w in ('idw', 'mean')}
    assert errors['idw'] <= 0.06
    assert errors['mean'] > 2 * errors['idw']


# ------------------------------------------------------------------- the store
def filled_store(path=':memory:'):
    store = KnowledgeStore(path)
    for goal, theta in zip(GOALS, THETAS):
        store.add(make_task(goal, theta))
    return store


def test_store_query_is_the_estimate_of_its_tasks():
    store = filled_store()
    answer = store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, neighbours=0)
    np.testing.assert_allclose(answer.theta, naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-12)
    assert sorted(answer.task_ids) == sorted(t.task_id for t in store.tasks())
    assert answer.residual == 0.0
    nearest = store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, weighting='nearest')
    assert len(nearest.task_ids) == 1
    np.testing.assert_allclose(nearest.theta, estimate(NEW_GOAL, GOALS, THETAS, 'nearest')[0])


def test_store_keeps_robots_and_task_classes_apart():
    store = filled_store()
    store.add(make_task(NEW_GOAL, np.full(12, 100.0), robot='other'))
    store.add(make_task(NEW_GOAL, np.full(12, 200.0), q0=Q0 + 0.1))
    store.add(make_task(NEW_GOAL, np.full(12, 300.0), structure=Structure('monomial', 3, 2.0,
                                                                          4)))
    answer = store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, neighbours=0)
    assert len(answer.task_ids) == 7
    np.testing.assert_allclose(answer.theta, naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-12)
    other = store.query('other', MONOMIAL3, Q0, QD0, NEW_GOAL + 0.1)
    np.testing.assert_array_equal(other.theta, np.full(12, 100.0))
    assert store.query('nobody', MONOMIAL3, Q0, QD0, NEW_GOAL) is None
    assert store.count() == 10
    assert len(store.tasks(robot='other')) == 1
    summary = {(r['robot'], r['tasks']) for r in store.summary()}
    assert ('other', 1) in summary


def test_query_on_a_nested_structure_applies_P_AB():
    store = filled_store()
    for target in (Structure('monomial', 4, 1.0, 4), Structure('legendre', 3, 1.0, 4)):
        answer = store.query('planar4', target, Q0, QD0, NEW_GOAL, neighbours=0)
        P, _ = transform(MONOMIAL3, target)
        np.testing.assert_allclose(answer.theta, P @ naive_idw(NEW_GOAL, GOALS, THETAS),
                                   atol=1e-10)
        assert answer.residual < 1e-9
        # the same motion on the new structure
        t = np.linspace(0, 1, 9)
        np.testing.assert_allclose(target.acceleration(answer.theta, t),
                                   MONOMIAL3.acceleration(naive_idw(NEW_GOAL, GOALS, THETAS),
                                                          t), atol=1e-9)
    coarse = store.query('planar4', Structure('monomial', 2, 1.0, 4), Q0, QD0, NEW_GOAL)
    assert coarse.residual > 1e-3  # not nested: least squares, reported


def test_store_file_survives_reopening(tmp_path):
    path = tmp_path / 'knowledge.db'
    store = filled_store(path)
    originals = store.tasks()
    store.close()  # every add was committed: nothing to save
    reopened = KnowledgeStore(path)
    assert reopened.count() == 7
    for before, after in zip(originals, reopened.tasks()):
        assert before.as_dict() == after.as_dict()
    np.testing.assert_allclose(
        reopened.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, neighbours=0).theta,
        naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-12)
    reopened.close()


def contents(store):
    return [{k: v for k, v in t.as_dict().items() if k != 'id'} for t in store.tasks()]


def test_save_and_load_round_trip(tmp_path):
    store = filled_store()
    snapshot = tmp_path / 'sub' / 'snapshot.db'
    assert store.save(snapshot) == 7
    other = KnowledgeStore()
    other.add(make_task(NEW_GOAL, np.zeros(12), robot='gone'))
    assert other.load(snapshot) == 7
    assert contents(other) == contents(store)  # ids are the loading store's own
    assert other.query('gone', MONOMIAL3, Q0, QD0, NEW_GOAL) is None
    from_file = KnowledgeStore(snapshot)
    assert [t.as_dict() for t in from_file.tasks()] == [t.as_dict() for t in store.tasks()]
    from_file.close()
    with pytest.raises(KnowledgeError):
        other.load(tmp_path / 'missing.db')


def foreign_files(tmp_path):
    text = tmp_path / 'notes.db'
    text.write_bytes(b'these are my notes, not a database\n' * 200)
    foreign = tmp_path / 'foreign.db'
    connection = sqlite3.connect(foreign)
    connection.execute('CREATE TABLE accounts (name TEXT, balance REAL)')
    connection.execute("INSERT INTO accounts VALUES ('ada', 12.5)")
    connection.commit()
    connection.close()
    ours_newer = tmp_path / 'newer.db'
    KnowledgeStore(ours_newer).close()
    connection = sqlite3.connect(ours_newer)
    connection.execute('PRAGMA user_version = 99')
    connection.close()
    corrupt = tmp_path / 'corrupt.db'
    store = filled_store(corrupt)
    store.close()
    data = bytearray(corrupt.read_bytes())
    data[100:len(data)] = b'\xa5' * (len(data) - 100)  # keep the header, wreck the pages
    corrupt.write_bytes(bytes(data))
    return [text, foreign, ours_newer, corrupt]


def test_foreign_or_corrupt_files_are_refused_and_left_alone(tmp_path):
    store = filled_store()
    for path in foreign_files(tmp_path):
        before = path.read_bytes()
        with pytest.raises(KnowledgeError):
            KnowledgeStore(path)
        with pytest.raises(KnowledgeError):
            store.load(path)
        with pytest.raises(KnowledgeError):
            store.save(path)
        assert path.read_bytes() == before, path.name
        assert store.count() == 7


def test_damage_anywhere_is_refused_or_harmless(tmp_path):
    path = tmp_path / 'damaged.db'
    store = filled_store(path)
    expected = contents(store)
    store.close()
    original = path.read_bytes()
    target = KnowledgeStore()
    refused = 0
    for offset in range(100, len(original) - 8, 397):
        damaged = bytearray(original)
        damaged[offset:offset + 8] = b'\xff' * 8
        path.write_bytes(bytes(damaged))
        try:
            opened = KnowledgeStore(path)
        except KnowledgeError:
            refused += 1
            assert path.read_bytes() == damaged
            with pytest.raises(KnowledgeError):
                target.load(path)
            assert target.count() == 0
            continue
        try:  # the index reads only the vectors: a damaged record is refused when read
            assert contents(opened) == expected  # the damage hit unused space or a vector
        except KnowledgeError:
            refused += 1
        opened.close()
    assert refused > 0


def test_learned_task_validation():
    with pytest.raises(ValueError):
        make_task(NEW_GOAL, np.zeros(11))
    with pytest.raises(ValueError):
        make_task([np.nan, 1.0], np.zeros(12))
    with pytest.raises(ValueError):
        make_task(NEW_GOAL, np.zeros(12), q0=Q0[:3])
    with pytest.raises(ValueError):
        make_task(NEW_GOAL, np.zeros(12), cost=np.inf)


def test_add_many_is_one_batch():
    store = KnowledgeStore()
    tasks = [make_task(g, t) for g, t in zip(GOALS, THETAS)]
    store.add_many(tasks)
    assert store.count() == 7 and all(t.task_id is not None for t in tasks)
    np.testing.assert_allclose(store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL,
                                           neighbours=0).theta,
                               naive_idw(NEW_GOAL, GOALS, THETAS), rtol=1e-12)
    assert store.index_bytes() > 0


def test_save_to_the_live_file_checkpoints_it(tmp_path):
    """After save() on its own file, the database file alone (without its WAL) holds every
    task: copying just that file is a complete snapshot."""
    setup = paper_setup()
    path = tmp_path / 'live.db'
    store = KnowledgeStore(path)
    for k, goal in enumerate(TABLE2_GOALS):
        store.add(LearnedTask('planar4', setup.structure, setup.q0, setup.qd0, goal,
                              np.full(setup.structure.dim, float(k)), 1.0, 1))
    assert store.save(path) == len(TABLE2_GOALS)
    copy = tmp_path / 'copy.db'
    shutil.copyfile(path, copy)  # the main file only
    reopened = KnowledgeStore(copy)
    assert reopened.count() == len(TABLE2_GOALS)
    reopened.close()
    store.close()


# ------------------------------------------ schemas 2 and 3, migration and the index
V1_SCHEMA = """
CREATE TABLE tasks (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    robot TEXT NOT NULL, class_key TEXT NOT NULL, structure TEXT NOT NULL,
    q0 TEXT NOT NULL, qd0 TEXT NOT NULL, goal TEXT NOT NULL, theta TEXT NOT NULL,
    cost REAL NOT NULL, trials INTEGER NOT NULL, compute_s REAL NOT NULL, created REAL NOT NULL
);
CREATE INDEX tasks_class ON tasks (class_key);
"""


def version1_file(path, tasks, theta_text=None):
    """A database as schema version 1 wrote it: JSON columns only."""
    connection = sqlite3.connect(path)
    connection.execute(f'PRAGMA application_id = {persistence.APPLICATION_ID}')
    connection.execute('PRAGMA user_version = 1')
    connection.executescript(V1_SCHEMA)
    for task in tasks:
        connection.execute(
            'INSERT INTO tasks (robot, class_key, structure, q0, qd0, goal, theta, cost, '
            'trials, compute_s, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)',
            (task.robot, task.class_key, json.dumps(task.structure.as_dict()),
             json.dumps(task.q0.tolist()), json.dumps(task.qd0.tolist()),
             json.dumps(task.goal.tolist()), theta_text or json.dumps(task.theta.tolist()),
             task.cost, task.trials, task.compute_s, task.created))
    connection.commit()
    connection.close()


def test_a_version1_file_is_migrated_in_place_and_answers_as_before(tmp_path):
    path = tmp_path / 'v1.db'
    tasks = [make_task(g, t) for g, t in zip(GOALS, THETAS)]
    quadratic = Structure('monomial', 2, 1.0, 4)
    tasks.append(make_task(NEW_GOAL + 0.2, np.ones(8), structure=quadratic))
    version1_file(path, tasks)
    store = KnowledgeStore(path)
    assert store.count() == 8
    assert [{k: v for k, v in t.as_dict().items() if k != 'id'} for t in store.tasks()] == \
        [{k: v for k, v in t.as_dict().items() if k != 'id'} for t in tasks]
    answer = store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, neighbours=0)
    P, _ = transform(tasks[-1].structure, MONOMIAL3)
    np.testing.assert_allclose(
        answer.theta, naive_idw(NEW_GOAL, np.vstack([GOALS, tasks[-1].goal]),
                                np.vstack([THETAS, P @ tasks[-1].theta])), rtol=1e-12)
    store.close()
    connection = sqlite3.connect(path)
    assert connection.execute('PRAGMA user_version').fetchone()[0] == persistence.SCHEMA_VERSION
    assert connection.execute('SELECT COUNT(*) FROM tasks WHERE vector IS NULL OR '
                              'group_id IS NULL OR checksum IS NULL').fetchone()[0] == 0
    connection.close()
    assert KnowledgeStore(path).count() == 8  # and it opens again as the current version


def test_a_version1_file_that_cannot_be_migrated_is_left_exactly_as_it_was(tmp_path):
    path = tmp_path / 'v1_bad.db'
    version1_file(path, [make_task(GOALS[0], THETAS[0]), make_task(GOALS[1], THETAS[1])],
                  theta_text='[1.0, "not a number"]')
    before = path.read_bytes()
    with pytest.raises(KnowledgeError, match='cannot be migrated'):
        KnowledgeStore(path)
    assert path.read_bytes() == before
    version1_file(tmp_path / 'v1_good.db', [make_task(GOALS[0], THETAS[0])])
    other = KnowledgeStore()
    assert other.load(tmp_path / 'v1_good.db') == 1  # a snapshot is read, not migrated
    connection = sqlite3.connect(tmp_path / 'v1_good.db')
    assert connection.execute('PRAGMA user_version').fetchone()[0] == 1
    connection.close()


def test_a_damaged_vector_is_caught_when_its_record_is_read(tmp_path):
    path = tmp_path / 'vector.db'
    filled_store(path).close()
    connection = sqlite3.connect(path)
    connection.execute('UPDATE tasks SET vector = ? WHERE id = 3',
                       (np.zeros(14).tobytes(),))
    connection.commit()
    connection.close()
    opened = KnowledgeStore(path)  # the index trusts the vectors: opening stays fast
    with pytest.raises(KnowledgeError, match='task 3 fails its checksum'):
        opened.tasks()
    with pytest.raises(KnowledgeError, match='task 3'):
        KnowledgeStore().load(path)
    opened.close()


def random_class(rng, counts):
    """Tasks of one class, ``counts[structure]`` on each structure, goals in a 2 m square,
    in random order."""
    tasks = [make_task(rng.uniform(0, 2, 2), rng.normal(size=s.dim), structure=s)
             for s, count in counts.items() for _ in range(count)]
    return [tasks[i] for i in rng.permutation(len(tasks))]


def on_structure(tasks, structure):
    """The tasks' thetas transformed to ``structure`` with P_AB, one by one."""
    P = {s: transform(s, structure)[0] for s in {t.structure for t in tasks}}
    return [P[t.structure] @ t.theta for t in tasks]


@pytest.mark.parametrize('weighting, neighbours', [('idw', 8), ('mean', 3), ('nearest', 8),
                                                   ('idw', 0)])
def test_queries_equal_the_naive_estimate_over_all_tasks(tmp_path, monkeypatch, weighting,
                                                         neighbours):
    """Several structures (own grids or none), tasks in and outside the grids after
    reopening, more added since: the same thetas and ids as estimate() over all tasks."""
    monkeypatch.setattr(store_module, 'RECENT_BOUND', 300)
    rng = np.random.default_rng(7)
    quadratic, legendre = Structure('monomial', 2, 1.0, 4), Structure('legendre', 4, 1.0, 4)
    tasks = random_class(rng, {MONOMIAL3: 200, quadratic: 900, legendre: 400})
    store = KnowledgeStore(tmp_path / 'many.db')
    store.add_many(tasks)
    store.close()
    store = KnowledgeStore(tmp_path / 'many.db')
    indexed = {key[1]: group.indexed for key, group in store._groups.items()}
    assert indexed == {MONOMIAL3: 0, quadratic: 900, legendre: 400}  # brute force, grids
    added = random_class(rng, {MONOMIAL3: 20, quadratic: 30, legendre: 10})
    for task in added:
        store.add(task)
    assert {key[1]: group.indexed for key, group in store._groups.items()} == indexed
    everything = tasks + added
    goals, thetas = [t.goal for t in everything], on_structure(everything, MONOMIAL3)
    for goal in rng.uniform(-0.2, 2.2, size=(25, 2)):
        answer = store.query('planar4', MONOMIAL3, Q0, QD0, goal, weighting, neighbours)
        theta, used, _ = estimate(goal, goals, thetas, weighting, neighbours)
        assert answer.task_ids == [everything[i].task_id for i in used]
        np.testing.assert_allclose(answer.theta, theta, rtol=1e-12, atol=1e-13)
    store.close()


def test_the_grid_is_rebuilt_only_past_the_recent_bound(monkeypatch):
    monkeypatch.setattr(store_module, 'RECENT_BOUND', 50)
    rng = np.random.default_rng(8)
    store = KnowledgeStore()
    store.add_many(random_class(rng, {MONOMIAL3: 51}))
    group, = store._groups.values()
    assert group.indexed == 0
    store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL)
    assert group.indexed == 51
    for task in random_class(rng, {MONOMIAL3: 50}):
        store.add(task)
    assert group.indexed == 51
    near = make_task(NEW_GOAL + 1e-6, np.full(12, 5.0))
    store.add(near)
    assert group.indexed == group.count == 102  # rebuilt
    found = store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL, weighting='nearest')
    assert found.task_ids == [near.task_id]


def test_a_group_finds_the_rows_of_ids_in_and_out_of_id_order(monkeypatch):
    """Rows found by bisection while ids ascend, by a pass once an append broke the order
    (writers that committed out of order), and by bisection again after the rebuild that
    puts them back in order."""
    monkeypatch.setattr(store_module, 'RECENT_BOUND', 4)
    group = store_module._Group(MONOMIAL3, 2)
    rows = {}  # id -> (goal, theta) expected

    def append(ids):
        values = [(np.full(2, float(i)), np.full(12, float(i))) for i in ids]
        rows.update(zip(ids, values))
        group.append(ids, [g for g, _ in values], [t for _, t in values])

    def update(ids):
        thetas = np.array([np.full(12, -float(i)) for i in ids])
        missing = group.update(np.array(ids), np.array([rows[i][0] if i in rows else
                                                        np.zeros(2) for i in ids]), thetas)
        for i, theta in zip(ids, thetas):
            if i in rows:
                rows[i] = (rows[i][0], theta)
        assert missing.tolist() == [i not in rows for i in ids]
        for row, i in enumerate(group.ids[:group.count]):
            np.testing.assert_array_equal(group.thetas[row], rows[i][1])
            np.testing.assert_array_equal(group.goals[row], rows[i][0])

    append([1, 2, 3, 10])
    update([10, 2, 99])
    assert group.ascending
    append([7, 5])  # sorted within the batch, but 5 < 10
    assert not group.ascending and group.ids[:group.count].tolist() == [1, 2, 3, 10, 5, 7]
    update([5, 3, 4])
    group.refresh()  # 6 rows outside the grid > 4: rebuilt, in id order again
    assert group.ascending and group.ids[:group.count].tolist() == [1, 2, 3, 5, 7, 10]
    update([7, 1, 11])
    rows_found, _ = group.nearest(np.full(2, 7.0), 1)
    assert group.ids[rows_found].tolist() == [7]


@pytest.mark.parametrize('points', [
    RNG.uniform(-1, 3, size=(3000, 2)),
    RNG.normal(size=(2000, 3)) * [1.0, 0.01, 5.0],  # elongated
    RNG.uniform(0, 1, size=(500, 1)),
    np.column_stack([RNG.uniform(0, 2, 800), np.full(800, 0.7)]),  # one axis without spread
    np.repeat(RNG.uniform(0, 1, size=(100, 2)), 5, axis=0),  # every point five times
    np.vstack([RNG.normal(0, 1e-3, size=(900, 2)), RNG.uniform(-50, 50, size=(20, 2))]),
    RNG.uniform(0, 1, size=(2000, 3)) * [1e3, 1e3, 1e-9],  # one axis far thinner than a cell
])
def test_the_grid_finds_the_k_nearest_as_a_full_sort_does(points):
    grid = store_module._Grid(points)
    assert len(grid.starts) <= 2 ** points.shape[1] * len(points) / store_module.CELL_TASKS + 1
    rng = np.random.default_rng(5)
    span = np.ptp(points, axis=0) + 1.0
    for goal in points.min(0) - 0.2 * span + rng.uniform(size=(60, points.shape[1])) * 1.4 * span:
        for k in (1, 8, 50):
            d = np.linalg.norm(points - goal, axis=1)
            found = grid.nearest(goal, k)
            assert len(found) == len(set(found.tolist())) == k
            np.testing.assert_array_equal(np.sort(d[found]), np.sort(d)[:k])
    assert sorted(grid.nearest(points[0], len(points))) == list(range(len(points)))


# ------------------------------------------------- a revisit replaces its task
class NaiveStore:
    """The reference: per (class, structure, goal) the newest task (by ``created``; a tie
    goes to the later write), under the id the first one got (float tuples: -0.0 == 0.0)."""

    def __init__(self):
        self.kept = {}

    def add(self, task):
        key = (task.class_key, task.structure, tuple(task.goal))
        if key in self.kept and self.kept[key][1].created > task.created:
            return
        first = self.kept[key][0] if key in self.kept else task.task_id
        self.kept[key] = (first, task)

    def contents(self):
        return sorted((first, {k: v for k, v in task.as_dict().items() if k != 'id'})
                      for first, task in self.kept.values())

    def query(self, goal, weighting, neighbours):
        kept = sorted((first, task) for first, task in self.kept.values()
                      if task.class_key == make_task(goal, THETAS[0]).class_key)
        thetas = on_structure([task for _, task in kept], MONOMIAL3)
        theta, used, _ = estimate(goal, [task.goal for _, task in kept], thetas, weighting,
                                  neighbours)
        return theta, [kept[i][0] for i in used]


def stored_contents(store):
    return sorted((t.task_id, {k: v for k, v in t.as_dict().items() if k != 'id'})
                  for t in store.tasks())


def assert_like_the_reference(store, reference, rng):
    assert stored_contents(store) == reference.contents()
    assert store.count() == len(reference.kept)
    for goal in [first_task[1].goal for first_task in reference.kept.values()][::7] + list(
            rng.uniform(-0.2, 2.2, size=(10, 2))):
        for weighting, neighbours in (('idw', 8), ('nearest', 8), ('idw', 0)):
            answer = store.query('planar4', MONOMIAL3, Q0, QD0, goal, weighting, neighbours)
            theta, ids = reference.query(goal, weighting, neighbours)
            assert sorted(answer.task_ids) == sorted(ids)
            np.testing.assert_allclose(answer.theta, theta, rtol=1e-12, atol=1e-13)


@pytest.mark.slow
def test_revisits_replace_their_task_like_the_naive_reference(tmp_path, monkeypatch):
    """Tasks in and outside the grids, revisited one by one and in batches (a goal twice in
    one batch, a goal given as -0.0 and 0.0): the store holds the latest task of each goal
    under its first id, queries answer from those only, before and after reopening."""
    monkeypatch.setattr(store_module, 'RECENT_BOUND', 40)
    rng = np.random.default_rng(11)
    quadratic = Structure('monomial', 2, 1.0, 4)
    reference, path = NaiveStore(), tmp_path / 'revisits.db'
    store = KnowledgeStore(path)
    first = random_class(rng, {MONOMIAL3: 150, quadratic: 60})
    first.append(make_task([0.0, 1.2], np.ones(12)))
    store.add_many(first)
    for task in first:
        reference.add(task)
    store.query('planar4', MONOMIAL3, Q0, QD0, NEW_GOAL)  # the grids are built
    assert all(group.indexed for group in store._groups.values())

    def revisit(task, scale):
        return make_task(task.goal.copy(), scale * rng.normal(size=task.structure.dim),
                         structure=task.structure, cost=float(rng.uniform(1, 5)))
    for round_ in range(3):
        for task in [first[i] for i in rng.choice(len(first), 25, replace=False)]:
            again = revisit(task, round_ + 2)
            assert store.add(again) == reference.kept[(again.class_key, again.structure,
                                                       tuple(again.goal))][0]
            reference.add(again)
        batch = [revisit(first[i], 3.0) for i in rng.choice(len(first), 30)]  # repeats
        batch += random_class(rng, {MONOMIAL3: 20})
        batch.append(make_task([-0.0, 1.2], np.full(12, float(round_))))
        batch = [batch[i] for i in rng.permutation(len(batch))]
        store.add_many(batch)
        for task in batch:
            reference.add(task)
        assert_like_the_reference(store, reference, rng)
    store.close()
    reopened = KnowledgeStore(path)
    assert_like_the_reference(reopened, reference, rng)
    reopened.close()


def test_duplicates_an_older_version_stored_collapse_into_the_newer_task(tmp_path):
    path = tmp_path / 'duplicates.db'
    filled_store(path).close()
    connection = sqlite3.connect(path)
    columns = ('robot, class_key, group_id, structure, q0, qd0, goal, theta, cost, trials, '
               'compute_s, created, vector, checksum')
    for _ in range(2):
        connection.execute(f'INSERT INTO tasks ({columns}) SELECT {columns} FROM tasks '
                           'WHERE id = 3')
    connection.commit()
    connection.close()
    store = KnowledgeStore(path)
    assert store.count() == 9
    newer = make_task(GOALS[2], np.full(12, 7.0), cost=2.0)
    assert store.add(newer) == 3
    assert store.count() == 7 and [t.task_id for t in store.tasks()] == list(range(1, 8))
    for answered in (store, KnowledgeStore(path)):
        answer = answered.query('planar4', MONOMIAL3, Q0, QD0, GOALS[2])
        assert answer.task_ids == [3]
        np.testing.assert_array_equal(answer.theta, newer.theta)
        assert answered.tasks()[2].as_dict() == newer.as_dict()
        answered.close()


def test_a_replacement_rolled_back_leaves_file_and_index_as_they_were(tmp_path):
    path = tmp_path / 'rolled_back.db'
    store = filled_store(path)
    before = stored_contents(store)

    def failing():
        yield make_task(GOALS[0], np.full(12, 9.0))
        yield make_task(NEW_GOAL, np.full(12, 9.0))
        raise RuntimeError('the producer fails half-way')
    with pytest.raises(RuntimeError):
        store.add_many(failing())
    for answered in (store, KnowledgeStore(path)):
        assert stored_contents(answered) == before and answered.count() == 7
        np.testing.assert_array_equal(
            answered.query('planar4', MONOMIAL3, Q0, QD0, GOALS[0], neighbours=0).theta,
            THETAS[0])
        answered.close()


# ----------------------------------------------- summary from the groups' totals
def naive_summary(path, robot=None):
    """The summary by a scan of every task's record."""
    connection = sqlite3.connect(path)
    rows = connection.execute(
        "SELECT robot, json_extract(structure, '$.family'), json_extract(structure, '$.size'), "
        'COUNT(*), AVG(cost), AVG(trials) FROM tasks WHERE ? IS NULL OR robot = ? '
        'GROUP BY robot, structure ORDER BY robot, structure', (robot, robot)).fetchall()
    connection.close()
    return [{'robot': r[0], 'family': r[1], 'size': r[2], 'tasks': r[3], 'mean_cost': r[4],
             'mean_trials': r[5]} for r in rows]


def assert_summary_is_the_scan(store, path):
    for robot in (None, 'planar4', 'other|tip|x,y', 'nobody'):
        expected, summary = naive_summary(path, robot), store.summary(robot)
        assert len(summary) == len(expected)
        for entry, scanned in zip(summary, expected):
            assert entry == {**scanned, 'mean_cost': pytest.approx(scanned['mean_cost'],
                                                                   rel=1e-12),
                             'mean_trials': pytest.approx(scanned['mean_trials'], rel=1e-12)}


def test_summary_equals_a_scan_of_the_tasks_after_every_kind_of_write(tmp_path):
    rng = np.random.default_rng(12)
    path, quadratic = tmp_path / 'summary.db', Structure('monomial', 2, 1.0, 4)
    store = KnowledgeStore(path)
    assert store.summary() == []

    def costed(tasks):
        for task in tasks:
            task.cost, task.trials = float(rng.uniform(0, 9)), int(rng.integers(0, 30))
        return tasks
    tasks = costed(random_class(rng, {MONOMIAL3: 40, quadratic: 25}))
    store.add_many(tasks)
    others = [make_task(rng.uniform(0, 2, 2), np.ones(12), robot='other|tip|x,y')
              for _ in range(5)]
    others.append(make_task(NEW_GOAL, np.ones(12), q0=Q0 + 0.1))  # another class
    for task in costed(others):
        store.add(task)
    assert_summary_is_the_scan(store, path)
    for task in [tasks[i] for i in rng.choice(len(tasks), 15)]:  # revisits, some twice
        store.add(costed([make_task(task.goal.copy(), rng.normal(size=task.structure.dim),
                                    structure=task.structure)])[0])
    assert_summary_is_the_scan(store, path)
    store.close()
    connection = sqlite3.connect(path)  # duplicates an older version stored
    connection.execute('INSERT INTO tasks (robot, class_key, group_id, structure, q0, qd0, '
                       'goal, theta, cost, trials, compute_s, created, vector, checksum) '
                       'SELECT robot, class_key, group_id, structure, q0, qd0, goal, theta, '
                       'cost, trials, compute_s, created, vector, checksum FROM tasks '
                       'WHERE id <= 3')
    connection.commit()
    connection.close()
    store = KnowledgeStore(path, max_structure_size=2)  # MONOMIAL3 tasks left unindexed
    assert store.unindexed > 0
    assert_summary_is_the_scan(store, path)
    store.add(make_task(tasks[0].goal.copy(), np.zeros(tasks[0].structure.dim),
                        structure=tasks[0].structure))
    assert_summary_is_the_scan(store, path)
    snapshot = tmp_path / 'snapshot.db'
    KnowledgeStore(snapshot).add_many(costed(random_class(rng, {quadratic: 9})))
    store.load(snapshot)
    assert_summary_is_the_scan(store, path)
    store.close()


def drop_schema4(connection):
    """Undo what schema 4 added (the change counter, removed_tasks, revisions)."""
    connection.execute('DROP TRIGGER tasks_removed')
    connection.execute('DROP TABLE store_revision')
    connection.execute('DROP TABLE removed_tasks')
    connection.execute('DROP INDEX tasks_revision')
    connection.execute('ALTER TABLE tasks DROP COLUMN revision')


def version3_file(path, tasks):
    """A database as schema version 3 wrote it: no change counter nor revisions."""
    KnowledgeStore(path).add_many(tasks)
    connection = sqlite3.connect(path)
    drop_schema4(connection)
    connection.execute('PRAGMA user_version = 3')
    connection.commit()
    connection.close()


def version2_file(path, tasks):
    """A database as schema version 2 wrote it: task_groups without totals, no triggers."""
    KnowledgeStore(path).add_many(tasks)
    connection = sqlite3.connect(path)
    drop_schema4(connection)
    for trigger in ('tasks_added', 'tasks_deleted', 'tasks_updated'):
        connection.execute(f'DROP TRIGGER {trigger}')
    for column in ('tasks', 'cost_sum', 'trials_sum'):
        connection.execute(f'ALTER TABLE task_groups DROP COLUMN {column}')
    connection.execute('PRAGMA user_version = 2')
    connection.commit()
    connection.close()


def test_older_files_are_migrated_with_their_groups_totals(tmp_path):
    rng = np.random.default_rng(13)
    tasks = random_class(rng, {MONOMIAL3: 30, Structure('legendre', 4, 1.0, 4): 12})
    for task in tasks:
        task.cost, task.trials = float(rng.uniform(0, 9)), int(rng.integers(0, 30))
    version1_file(tmp_path / 'v1.db', tasks)
    version2_file(tmp_path / 'v2.db', tasks)
    version3_file(tmp_path / 'v3.db', tasks)
    for name in ('v1.db', 'v2.db', 'v3.db'):
        store = KnowledgeStore(tmp_path / name)
        assert store.count() == len(tasks)
        assert_summary_is_the_scan(store, tmp_path / name)
        store.add(make_task(tasks[0].goal.copy(), np.ones(tasks[0].structure.dim),
                            structure=tasks[0].structure))
        assert_summary_is_the_scan(store, tmp_path / name)
        other = KnowledgeStore(tmp_path / name)  # a second store sees the first's writes
        store.add(make_task(tasks[1].goal.copy(), np.ones(tasks[1].structure.dim),
                            structure=tasks[1].structure))
        assert other.count() == len(tasks)
        np.testing.assert_array_equal(
            other.query('planar4', tasks[1].structure, Q0, QD0, tasks[1].goal,
                        weighting='nearest').theta, np.ones(tasks[1].structure.dim))
        other.close()
        store.close()
        connection = sqlite3.connect(tmp_path / name)
        assert connection.execute('PRAGMA user_version').fetchone()[0] == \
            persistence.SCHEMA_VERSION
        connection.close()
