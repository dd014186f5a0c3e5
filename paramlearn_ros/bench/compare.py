"""``paramlearn bench compare``: the baselines side by side with ours, in one run.

Every execution on the model executor is a trial; model-side work is counted as model
iterations and compute time. Sections (JSON keys under ``sections``, one PNG each):

- ``local`` — the local method the paper argues against (eqn 1, :mod:`.baselines`:
  pseudoinverse or J_M^+ with a null-space manipulability ascent, straight-line reference,
  over a sweep of null-space gains) against ours (:func:`~.planning.learn_optimal`), J_c with
  the same Q, on planar4's Table 2 goals and goals of the Panda and the UR5;
- ``paper`` — the paper's algorithms (gradient feasibility, eqns 24-25, then gradient
  projection, eqns 26-27) against ours: trials and J_c, at the paper's tolerance
  J_f < 1e-4 m^2 and at ours (1e-4 m);
- ``store`` — cold start against a start from the store: IDW (alpha = 1/d^2), unweighted,
  nearest neighbour (eqns 11-13) for new goals;
- ``structures`` — structure families and sizes: cost against the number of parameters
  (§3.3, :func:`~.structure_search.identify_structure`);
- ``memory`` — stores of N learned tasks spread over the task region (learned offline by
  continuation from their neighbours), then trials and model iterations for new goals
  against N.

More sections can be added with :func:`register_section`; ``mismatch`` (learning a robot
that differs from its model, :func:`.adaptation.scenario_report`) is registered so.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..core.evaluation.baselines import INVERSES, TIMINGS, resolved_rate
from ..core.structure.basis import Structure
from ..core.evaluation.paper_example import NEW_GOAL, PAPER_TOLERANCE, TABLE2_GOALS
from ..core.knowledge.store import KnowledgeStore
from ..core.knowledge.tasks import LearnedTask
from ..core.knowledge.idw import estimate
from ..core.learning.results import ModelExecutor
from ..core.learning.cold_start import feedback_theta
from ..core.learning.methods import run_method
from ..core.learning.paper import find_feasible
from ..core.learning.structure_search import identify_structure
from ..core.learning.planning import learn_optimal
from ..core.config import build_setup, node_parameters, resolve_urdf
from .progress import progress

PLANAR = 'planar4.yaml'
SPATIAL = ('panda.yaml', 'ur5.yaml')
SECTIONS = ('local', 'paper', 'store', 'structures', 'memory')
OUR_TOLERANCE = 1e-4  # [m] endpoint error at which ours stops
WEIGHTINGS = (('idw', 'IDW 1/d^2'), ('mean', 'unweighted'), ('nearest', 'nearest'))
# Goal offsets [m] from the start posture's tip for the spatial arms.
SPATIAL_OFFSETS = ((0.1, 0.2, -0.1), (-0.1, -0.25, 0.1), (0.15, -0.1, -0.2))
SPATIAL_HALF_WIDTH = 0.25  # [m] of the box of random spatial goals around the start tip
# planar4's task region for random goals: the box [-1, 3]^2 [m], 0.5 to 3.5 m from the base.
PLANAR_BOX, PLANAR_RADII = (-1.0, 3.0), (0.5, 3.5)

FULL = {
    'planar_goals': TABLE2_GOALS, 'spatial_offsets': SPATIAL_OFFSETS, 'spatial': SPATIAL,
    'null_gains': (0.0, 0.3, 1.0, 3.0), 'dt': 1e-3, 'random_starts': 16,
    'paper_spatial': True, 'store_new_goals': 20, 'store_spatial_tasks': 30,
    'structure_goals': TABLE2_GOALS,
    'structures': [(f, k) for f in ('monomial', 'legendre', 'chebyshev', 'minjerk', 'laguerre')
                   for k in (1, 2, 3, 4, 5)] + [('fourier', k) for k in (1, 3, 5, 7)]
    + [('blockpulse', k) for k in (1, 2, 4, 8, 16)],
    'memory_sizes': (10, 30, 100, 300, 1000), 'memory_new_goals': 20, 'optimality_checks': 20,
}
QUICK = {
    'planar_goals': TABLE2_GOALS[:1], 'spatial_offsets': SPATIAL_OFFSETS[:1],
    'spatial': SPATIAL[:1], 'null_gains': (0.0, 1.0), 'dt': 2e-3, 'random_starts': 8,
    'paper_spatial': False, 'store_new_goals': 2, 'store_spatial_tasks': 0,
    'structure_goals': TABLE2_GOALS[:2],
    'structures': [('monomial', 1), ('monomial', 2), ('monomial', 3), ('fourier', 3),
                   ('blockpulse', 4)],
    'memory_sizes': (10, 30), 'memory_new_goals': 3, 'optimality_checks': 3,
}

EXTRA_SECTIONS = {}  # name -> (measure(options) -> dict with 'rows', plot(section, path))


def register_section(name, measure, plot=None):
    """Add a section: ``measure(options)`` returns a JSON-ready dict (with ``rows``);
    ``plot(section, path)`` writes its PNG (optional)."""
    if name in SECTIONS:
        raise ValueError(f'{name!r} is a built-in section')
    EXTRA_SECTIONS[name] = (measure, plot)


# ------------------------------------------------------------------ helpers
def load(config):
    """(TaskSetup, learner parameters), or None when the robot description is missing."""
    values = node_parameters(config, 'learner')
    try:
        resolve_urdf(str(values['urdf']))
    except ValueError:
        return None
    return build_setup(values), values


def available_spatial(options):
    return [(config, loaded) for config in options['spatial']
            if (loaded := load(config)) is not None]


def _theta0(setup, values):
    return setup.structure.check_theta(np.asarray(values['initial_theta'], dtype=float))


def spatial_goals(setup, offsets):
    start = setup.robot.fk(setup.q0)
    return [tuple(float(x) for x in start + np.asarray(o)) for o in offsets]


def region_goals(setup, count, rng):
    """``count`` random goals in the robot's task region (see PLANAR_BOX, SPATIAL_HALF_WIDTH)."""
    if setup.robot.task_dim == 2:
        goals = []
        while len(goals) < count:
            p = rng.uniform(*PLANAR_BOX, size=2)
            if PLANAR_RADII[0] <= np.linalg.norm(p) <= PLANAR_RADII[1]:
                goals.append(p)
        return np.array(goals).reshape(count, 2)
    start = setup.robot.fk(setup.q0)
    return start + rng.uniform(-SPATIAL_HALF_WIDTH, SPATIAL_HALF_WIDTH, size=(count, 3))


def _learning(result, problem):
    """The JSON summary of a LearningResult."""
    return {'converged': result.converged, 'reason': result.reason, 'trials': result.trials,
            'model_iterations': result.model_iterations, 'compute_s': result.compute_s,
            'cost': result.cost, 'endpoint_error': result.endpoint_error,
            'path_violation': (problem.path_violation(result.theta, samples=2001)
                               if result.theta is not None else None)}


def ours(setup, goal, theta_start=None, knowledge=(), random_starts=16, seed=0):
    """Ours on the model executor: the summary, with the final joint speed [rad/s]."""
    problem = setup.problem(goal)
    result = learn_optimal(problem, setup.criterion(problem), ModelExecutor(problem),
                           theta_start=theta_start, knowledge=knowledge,
                           random_starts=random_starts, seed=seed, tolerance=OUR_TOLERANCE)
    row = _learning(result, problem)
    if result.theta is not None:
        speed = problem.trajectory(result.theta, [problem.structure.T])[1][0]
        row['final_speed'] = float(np.linalg.norm(speed))
    return row, result


def paper_method(setup, goal, theta0, tolerance):
    """The paper's gradient feasibility then gradient projection, stopping at J_f < tol."""
    problem = setup.problem(goal)
    criterion = setup.criterion(problem)
    executor = ModelExecutor(problem)
    result = run_method('paper', problem, criterion, executor, theta_start=theta0,
                        feasible_tolerance=tolerance, max_trials=500, projection_trials=1000,
                        keep_cheapest=False)
    trials_feasible = result.trials_in('learning')
    row = _learning(result, problem)
    del row['trials']
    row.update(tolerance_J_f=tolerance, trials_feasible=trials_feasible,
               trials_optimize=executor.count - trials_feasible, trials_total=executor.count,
               model_iterations=result.model_iterations, compute_s=result.compute_s)
    return row


def _paper_feasible(setup, goal, theta):
    problem = setup.problem(goal)
    executor = ModelExecutor(problem)
    result = find_feasible(problem, setup.criterion(problem), executor, theta, 'gradient',
                           PAPER_TOLERANCE, max_trials=500)
    return {'trials': executor.count, 'converged': result.converged}


def _mean(rows, *keys):
    values = []
    for row in rows:
        for key in keys:
            row = row[key]
        values.append(row)
    return float(np.mean(values)) if values else None


# ------------------------------------------------------------------ sections
def section_local(options):
    """Eqn (1) against ours, per robot and goal."""
    cases = [(PLANAR, load(PLANAR), options['planar_goals'])]
    cases += [(config, loaded, spatial_goals(loaded[0], options['spatial_offsets']))
              for config, loaded in available_spatial(options)]
    rows = []
    for config, (setup, _), goals in cases:
        for goal in goals:
            mine, _ = ours(setup, goal, random_starts=options['random_starts'])
            problem = setup.problem(goal)
            local = []
            for timing in TIMINGS:
                for inverse in INVERSES:
                    for gain in options['null_gains']:
                        started = time.perf_counter()
                        run = resolved_rate(problem, setup.weights, gain, inverse,
                                            dt=options['dt'], timing=timing)
                        local.append({
                            'timing': timing, 'inverse': inverse, 'null_gain': gain,
                            'cost': run.cost, 'endpoint_error': run.endpoint_error,
                            'path_violation': run.path_violation,
                            'final_speed': float(np.linalg.norm(run.qd[-1])),
                            'compute_s': time.perf_counter() - started})
            best = {timing: min((r for r in local if r['timing'] == timing),
                                key=lambda r: r['cost']) for timing in TIMINGS}
            rows.append({'robot': setup.robot_name, 'config': config, 'goal': list(goal),
                         'ours': mine, 'local': local, 'best_local_by_timing': best,
                         'best_local': min(best.values(), key=lambda r: r['cost']),
                         'cost_ratio': min(r['cost'] for r in local) / mine['cost']})
    return {'rows': rows, 'note': (
        "local: the tip on a straight line, 'minjerk' timing stops at the goal, 'free' "
        'timing (like ours) arrives moving; best_local is the cheapest over timings, '
        'inverses and null-space gains, chosen after the fact')}


def section_paper(options):
    """The paper's algorithms against ours: trials and J_c."""
    cases = [(PLANAR, load(PLANAR), options['planar_goals'])]
    if options['paper_spatial']:
        cases += [(config, loaded, spatial_goals(loaded[0], options['spatial_offsets'][:1]))
                  for config, loaded in available_spatial(options)]
    rows = []
    for config, (setup, values), goals in cases:
        theta0 = _theta0(setup, values)
        for goal in goals:
            mine, _ = ours(setup, goal, theta_start=theta0,
                           random_starts=options['random_starts'])
            rows.append({'robot': setup.robot_name, 'goal': list(goal), 'ours': mine,
                         'paper': paper_method(setup, goal, theta0, PAPER_TOLERANCE),
                         'paper_at_our_tolerance': paper_method(setup, goal, theta0,
                                                                OUR_TOLERANCE ** 2)})
    return {'rows': rows, 'note': (
        'paper: from the configured initial_theta; tolerance J_f < 1e-4 m^2 (1 cm) as in '
        'the paper, and J_f < 1e-8 m^2 (1e-4 m, ours); ours: the same start plus random '
        'starts')}


def _store_rows(setup, values, learned, new_goals, random_starts):
    """Cold against store-based starts for each new goal."""
    goals = np.array([task.goal for task in learned])
    thetas = np.array([task.theta for task in learned])
    theta0 = _theta0(setup, values)
    rows = []
    for goal in new_goals:
        goal = tuple(float(g) for g in goal)
        problem = setup.problem(goal)
        started = time.perf_counter()
        fitted = feedback_theta(problem)
        fit_s = time.perf_counter() - started
        cold, _ = ours(setup, goal, theta_start=fitted, random_starts=random_starts)
        cold['compute_s'] += fit_s
        row = {'goal': list(goal), 'cold': cold,
               'paper_cold': _paper_feasible(setup, goal, theta0)}
        for weighting, _ in WEIGHTINGS:
            started = time.perf_counter()
            theta, _, _ = estimate(goal, goals, thetas, weighting)
            estimate_s = time.perf_counter() - started
            warm, _ = ours(setup, goal, theta_start=theta, random_starts=0)
            warm['compute_s'] += estimate_s
            warm['cost_gap'] = warm['cost'] / cold['cost'] - 1.0
            row[weighting] = {
                'estimate_error': float(np.linalg.norm(problem.endpoint(theta) - problem.goal)),
                'ours': warm, 'paper': _paper_feasible(setup, goal, theta)}
        seeded, _ = ours(setup, goal, theta_start=estimate(goal, goals, thetas, 'idw')[0],
                         knowledge=list(thetas), random_starts=0)
        seeded['cost_gap'] = seeded['cost'] / cold['cost'] - 1.0
        row['idw_and_neighbours'] = {'ours': seeded}
        rows.append(row)
    summary = {'cold': {key: _mean(rows, 'cold', key)
                        for key in ('trials', 'model_iterations', 'compute_s')}}
    summary['cold']['paper_trials'] = _mean(rows, 'paper_cold', 'trials')
    for weighting, _ in WEIGHTINGS:
        summary[weighting] = {key: _mean(rows, weighting, 'ours', key)
                              for key in ('trials', 'model_iterations', 'compute_s',
                                          'cost_gap')}
        summary[weighting]['estimate_error'] = _mean(rows, weighting, 'estimate_error')
        summary[weighting]['paper_trials'] = _mean(rows, weighting, 'paper', 'trials')
    summary['idw_and_neighbours'] = {key: _mean(rows, 'idw_and_neighbours', 'ours', key)
                                     for key in ('trials', 'model_iterations', 'compute_s',
                                                 'cost_gap')}
    return rows, summary


def section_store(options):
    """Cold start against the store: planar4 with the Table 2 optima as the store (the
    paper's experiment, new goals [1.7, 1.6] and random ones), and the spatial arms with
    stores learned over their task region."""
    rng = np.random.default_rng(options['seed'])
    setup, values = load(PLANAR)
    learned = [learned_task(setup, goal, ours(setup, goal,
                                              random_starts=options['random_starts'])[1])
               for goal in TABLE2_GOALS]
    box = np.array(TABLE2_GOALS)  # new goals among the learned ones, as in the paper
    new_goals = [NEW_GOAL] + list(rng.uniform(box.min(axis=0), box.max(axis=0),
                                              size=(options['store_new_goals'], 2)))
    rows, summary = _store_rows(setup, values, learned, new_goals, options['random_starts'])
    robots = [{'robot': setup.robot_name, 'store_tasks': len(learned), 'rows': rows,
               'summary': summary}]
    if options['store_spatial_tasks']:
        for _, (spatial, spatial_values) in available_spatial(options):
            learned, _ = continuation_store(
                spatial, region_goals(spatial, options['store_spatial_tasks'], rng))
            rows, summary = _store_rows(spatial, spatial_values, learned,
                                        region_goals(spatial, 5, rng),
                                        options['random_starts'])
            robots.append({'robot': spatial.robot_name, 'store_tasks': len(learned),
                           'rows': rows, 'summary': summary})
    return {'rows': robots, 'note': (
        'planar4: store = the Table 2 optima, new goals [1.7, 1.6] and random ones in the '
        "box of the Table 2 goals; spatial: stores learned by continuation over the task "
        'region, new goals from it. cold: ours from the feedback curve fit (§3.2.2) plus '
        'random starts, the paper feasibility from initial_theta; idw/mean/nearest: ours '
        'from the estimate alone (one seed, no random starts) and the paper feasibility '
        'from it; idw_and_neighbours: ours from the IDW estimate with every stored theta as '
        'a seed (what the learner does); cost_gap = cost / cold cost - 1')}


def section_structures(options):
    """Structure families and sizes on planar4 (§3.3)."""
    setup, _ = load(PLANAR)
    s = setup.structure
    candidates = [Structure(family, size, s.T, s.n_joints)
                  for family, size in options['structures']]
    started = time.perf_counter()
    ranked = identify_structure(setup.robot, setup.q0, setup.qd0, options['structure_goals'],
                                candidates, setup.weights,
                                random_starts=options['random_starts'])
    rows = [{'family': r['structure'].family, 'size': r['structure'].size,
             'parameters': r['parameters'], 'mean_cost': r['mean_cost'],
             'trials': r['trials']} for r in ranked]
    return {'rows': rows, 'best': rows[0], 'goals': [list(g) for g in
                                                     options['structure_goals']],
            'compute_s': time.perf_counter() - started}


def learned_task(setup, goal, result):
    return LearnedTask(setup.robot_name, setup.structure, setup.q0, setup.qd0, goal,
                       result.theta, result.cost, result.trials, result.compute_s)


def continuation_store(setup, goals, neighbours=8, random_starts=2):
    """Learn ``goals`` offline, each seeded by the IDW estimate and the thetas of its
    learned neighbours, in the order that always takes the goal nearest to those learned.

    Returns (tasks in the order of ``goals``, compute time [s]).
    """
    goals = np.asarray(goals, dtype=float)
    started = time.perf_counter()
    tasks = [None] * len(goals)
    done = np.zeros(len(goals), dtype=bool)
    nearest = np.full(len(goals), np.inf)  # distance to the nearest goal already taken
    index = 0
    while True:
        learned = [i for i in np.flatnonzero(done) if tasks[i] is not None]
        if learned:
            thetas = np.array([tasks[i].theta for i in learned])
            theta, used, _ = estimate(goals[index], goals[learned], thetas, 'idw', neighbours)
            _, result = ours(setup, goals[index], theta_start=theta,
                             knowledge=list(thetas[used]), random_starts=random_starts,
                             seed=index)
        else:
            _, result = ours(setup, goals[index], random_starts=16)
        if result.converged:
            tasks[index] = learned_task(setup, goals[index], result)
        done[index] = True
        if done.all():
            break
        nearest = np.minimum(nearest, np.linalg.norm(goals - goals[index], axis=1))
        index = int(np.argmin(np.where(done, np.inf, nearest)))
    return [task for task in tasks if task is not None], time.perf_counter() - started


def section_memory(options):
    """Stores of N tasks spread over planar4's task region, and new goals against N."""
    rng = np.random.default_rng(options['seed'] + 1)
    setup, values = load(PLANAR)
    sizes = options['memory_sizes']
    pool, learn_s = continuation_store(setup, region_goals(setup, max(sizes), rng))
    pool = [pool[i] for i in rng.permutation(len(pool))]  # prefixes are spread too
    checks = []
    for task in pool[:options['optimality_checks']]:
        cold, _ = ours(setup, task.goal, random_starts=32)
        checks.append(task.cost / cold['cost'] - 1.0)
    new_goals = region_goals(setup, options['memory_new_goals'], rng)
    references = [ours(setup, goal, random_starts=32)[0]['cost'] for goal in new_goals]
    rows = []
    for size in sizes:
        store = KnowledgeStore(':memory:')
        store.add_many(pool[:size])
        per_goal = []
        for goal, reference in zip(new_goals, references):
            started = time.perf_counter()
            found = store.query(setup.robot_name, setup.structure, setup.q0, setup.qd0, goal)
            query_s = time.perf_counter() - started
            warm, _ = ours(setup, goal, theta_start=found.theta, knowledge=list(found.thetas),
                           random_starts=0)
            alone, _ = ours(setup, goal, theta_start=found.theta, random_starts=0)
            problem = setup.problem(goal)
            per_goal.append({
                'query_s': query_s, 'ours': warm, 'cost_gap': warm['cost'] / reference - 1.0,
                'alone': alone, 'alone_cost_gap': alone['cost'] / reference - 1.0,
                'estimate_error': float(np.linalg.norm(problem.endpoint(found.theta) - goal)),
                'paper': _paper_feasible(setup, goal, found.theta)})
        store.close()
        gaps = [g['cost_gap'] for g in per_goal]
        errors = [g['estimate_error'] for g in per_goal]
        rows.append({
            'tasks': len(pool[:size]), 'mean_trials': _mean(per_goal, 'ours', 'trials'),
            'mean_model_iterations': _mean(per_goal, 'ours', 'model_iterations'),
            'mean_compute_s': _mean(per_goal, 'ours', 'compute_s'),
            'estimate_only': {
                'mean_model_iterations': _mean(per_goal, 'alone', 'model_iterations'),
                'mean_compute_s': _mean(per_goal, 'alone', 'compute_s'),
                'converged': all(g['alone']['converged'] for g in per_goal),
                'max_cost_gap': max(g['alone_cost_gap'] for g in per_goal)},
            'mean_query_ms': 1e3 * _mean(per_goal, 'query_s'),
            'mean_estimate_error': float(np.mean(errors)),
            'median_estimate_error': float(np.median(errors)),
            'max_estimate_error': float(np.max(errors)),
            'mean_paper_trials': _mean(per_goal, 'paper', 'trials'),
            'converged': all(g['ours']['converged'] for g in per_goal),
            'mean_cost_gap': float(np.mean(gaps)), 'max_cost_gap': float(np.max(gaps))})
    return {'rows': rows, 'new_goals': new_goals.tolist(), 'store_learn_s': learn_s,
            'pool_tasks': len(pool), 'store_cost_gap_checked': checks, 'note': (
                'store: learned by continuation (IDW start and 8 neighbours as seeds, '
                '2 random starts); store_cost_gap_checked: some store tasks against a '
                '32-start cold solution; new goals: ours from the store (8 nearest, IDW), '
                'paper: gradient feasibility from the same estimate; cost_gap against a '
                '32-start cold solution')}


def section_mismatch(options):
    """Learning a robot that differs from its model (:func:`.adaptation.scenario_report`):
    planar4's Table 2 goals and a Panda goal, under each scenario, against plain learning
    and the true-robot optimum. Trials record every 10 ms, as the simulator node does."""
    from ..core.sim.closed_loop import ControllerSettings
    from ..core.evaluation.true_optima import scenario_report
    from ..core.sim.true_robot import load_scenarios
    scenarios = load_scenarios()
    chosen = {name: scenarios[name] for name in (('mild',) if options['quick']
                                                 else ('mild', 'severe'))}
    rows = []
    cases = [(PLANAR, TABLE2_GOALS[:1] if options['quick'] else TABLE2_GOALS)]
    if not options['quick'] and load(SPATIAL[0]) is not None:
        panda = load(SPATIAL[0])[0]
        cases.append((SPATIAL[0], [panda.robot.fk(panda.q0) + np.array(SPATIAL_OFFSETS[0])]))
    for config, goals in cases:
        setup, _ = load(config)
        settings = ControllerSettings.from_config(setup.robot, config)
        for row in scenario_report(setup, settings, goals, chosen,
                                   random_starts=options['random_starts'],
                                   with_optimum=not options['quick'], record_every=10):
            rows.append({'robot': setup.robot_name, **row})
    return {'rows': rows}


# ------------------------------------------------------------------ plots
def _bars(axis, labels, series, ylabel, log=False):
    width = 0.8 / len(series)
    x = np.arange(len(labels))
    for k, (name, values) in enumerate(series):
        axis.bar(x + (k - (len(series) - 1) / 2) * width, values, width, label=name)
    axis.set_xticks(x, labels, rotation=30, ha='right', fontsize=7)
    axis.set_ylabel(ylabel)
    if log:
        axis.set_yscale('log')
    axis.grid(True, axis='y', alpha=0.3)
    axis.legend(fontsize=7)


def _goal_label(row):
    return f"{row.get('robot', '')} [" + ', '.join(f'{g:.2f}' for g in row['goal']) + ']'


def plot_local(section, path):
    rows = section['rows']
    figure = Figure(figsize=(max(6, 1.1 * len(rows)), 4))
    _bars(figure.subplots(), [_goal_label(r) for r in rows],
          [('ours', [r['ours']['cost'] for r in rows])]
          + [(f'local, {timing} timing', [r['best_local_by_timing'][timing]['cost']
                                          for r in rows]) for timing in TIMINGS],
          'J_c (same Q)', log=True)
    figure.suptitle('Local pseudoinverse + null space (best gain) vs ours', fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


def plot_paper(section, path):
    rows = section['rows']
    figure = Figure(figsize=(max(8, 2 * len(rows)), 4))
    trials, costs = figure.subplots(1, 2)
    labels = [_goal_label(r) for r in rows]
    _bars(trials, labels, [('paper', [r['paper']['trials_total'] for r in rows]),
                           ('paper, 1e-4 m', [r['paper_at_our_tolerance']['trials_total']
                                              for r in rows]),
                           ('ours', [r['ours']['trials'] for r in rows])], 'trials', log=True)
    _bars(costs, labels, [('paper', [r['paper']['cost'] for r in rows]),
                          ('paper, 1e-4 m', [r['paper_at_our_tolerance']['cost']
                                             for r in rows]),
                          ('ours', [r['ours']['cost'] for r in rows])], 'J_c', log=True)
    figure.suptitle("The paper's algorithms vs ours", fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


def plot_store(section, path):
    robots = section['rows']
    figure = Figure(figsize=(4 * len(robots), 7))
    axes = np.atleast_2d(figure.subplots(2, len(robots), squeeze=False))
    for column, robot in enumerate(robots):
        summary = robot['summary']
        labels = ['cold'] + [label for _, label in WEIGHTINGS]
        keys = ['cold'] + [w for w, _ in WEIGHTINGS]
        _bars(axes[0, column], labels,
              [('paper trials', [summary[k]['paper_trials'] for k in keys]),
               ('ours trials', [summary[k]['trials'] for k in keys])], 'mean trials')
        _bars(axes[1, column], labels + ['IDW + neighbours'],
              [('ours model iterations', [summary[k]['model_iterations'] for k in keys]
                + [summary['idw_and_neighbours']['model_iterations']])],
              'mean model iterations')
        axes[0, column].set_title(f"{robot['robot']}: store of {robot['store_tasks']}",
                                  fontsize=9)
    figure.tight_layout()
    return _save(figure, path)


def plot_structures(section, path):
    figure = Figure(figsize=(6, 4))
    axis = figure.subplots()
    rows = section['rows']
    for family in dict.fromkeys(r['family'] for r in rows):
        points = sorted((r['parameters'], r['mean_cost']) for r in rows if r['family'] == family
                        and np.isfinite(r['mean_cost']))
        if points:
            axis.plot(*zip(*points), 'o-', label=family)
    axis.set_xlabel('parameters d')
    axis.set_ylabel('mean J_c over the goals')
    axis.set_yscale('log')
    axis.grid(True, alpha=0.3)
    axis.legend(fontsize=7)
    axis.set_title('Structure identification (§3.3), planar4', fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


def plot_memory(section, path):
    rows = section['rows']
    n = [r['tasks'] for r in rows]
    figure = Figure(figsize=(10, 3.8))
    trials, work, error = figure.subplots(1, 3)
    trials.plot(n, [r['mean_paper_trials'] for r in rows], 'o-', label='paper feasibility')
    trials.plot(n, [r['mean_trials'] for r in rows], 's-', label='ours')
    trials.set_ylabel('mean trials')
    work.plot(n, [r['mean_model_iterations'] for r in rows], 'o-',
              label='estimate + 8 neighbours')
    work.plot(n, [r['estimate_only']['mean_model_iterations'] for r in rows], 's-',
              label='estimate alone')
    work.set_ylabel('ours: mean model iterations')
    work.legend(fontsize=8)
    for key, style in (('mean', 'o-'), ('median', 's-'), ('max', '^:')):
        error.plot(n, [r[f'{key}_estimate_error'] for r in rows], style, label=key)
    error.set_ylabel('estimate endpoint error [m]')
    error.legend(fontsize=8)
    error.set_yscale('log')
    for axis in (trials, work, error):
        axis.set_xscale('log')
        axis.set_xlabel('learned tasks N')
        axis.grid(True, alpha=0.3)
    trials.legend(fontsize=8)
    figure.suptitle('Memory growth, planar4 (new goals from the store)', fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


def plot_mismatch(section, path):
    rows = section['rows']
    figure = Figure(figsize=(6, 4))
    labels = [f"{r['scenario']} {_goal_label(r)}" for r in rows]
    _bars(figure.subplots(), labels,
          [('ours (adaptive)', [r['trials'] for r in rows]),
           ('plain learning', [r.get('baseline_trials', np.nan) for r in rows])], 'trials')
    figure.suptitle('Learning a mismatched robot', fontsize=10)
    figure.tight_layout()
    return _save(figure, path)


def _save(figure, path):
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path


BUILT_IN = {'local': (section_local, plot_local), 'paper': (section_paper, plot_paper),
            'store': (section_store, plot_store),
            'structures': (section_structures, plot_structures),
            'memory': (section_memory, plot_memory)}
register_section('mismatch', section_mismatch, plot_mismatch)


# ------------------------------------------------------------------ run
def bench(sections, quick=False, seed=0):
    """Measure the chosen sections; returns the report (JSON-ready dict)."""
    options = dict(QUICK if quick else FULL, quick=quick, seed=seed)
    measures = {**BUILT_IN, **EXTRA_SECTIONS}
    unknown = set(sections) - set(measures)
    if unknown:
        raise ValueError(f'unknown sections {sorted(unknown)}; choose from {sorted(measures)}')
    report = {'quick': quick, 'seed': seed, 'sections': {}, 'section_s': {}}
    started = time.perf_counter()
    for name in progress(sections, 'bench compare'):
        section_started = time.perf_counter()
        report['sections'][name] = measures[name][0](options)
        report['section_s'][name] = time.perf_counter() - section_started
        print(f'{name}: {report["section_s"][name]:.1f} s', file=sys.stderr)
    report['wall_s'] = time.perf_counter() - started
    report['settings'] = {key: value for key, value in options.items()
                          if key not in ('structures',)}
    report['settings']['structures'] = [list(c) for c in options['structures']]
    return report


def write_plots(report, directory):
    measures = {**BUILT_IN, **EXTRA_SECTIONS}
    paths = []
    for name, section in report['sections'].items():
        plot = measures[name][1]
        if plot is not None:
            paths.append(plot(section, Path(directory) / f'compare_{name}.png'))
    return paths


def format_summary(report):
    """A short text summary of the measured sections."""
    sections = report['sections']
    lines = []
    if 'local' in sections:
        lines.append('J_c, ours vs the local method (best gain; minjerk / free timing):')
        for row in sections['local']['rows']:
            best = row['best_local_by_timing']
            lines.append(f"  {_goal_label(row):<30} ours {row['ours']['cost']:9.4f} "
                         f"({row['ours']['trials']} trial)  local {best['minjerk']['cost']:9.4f}"
                         f" / {best['free']['cost']:9.4f}  ratio {row['cost_ratio']:.1f}")
    if 'paper' in sections:
        lines.append("The paper's algorithms vs ours: trials (J_c, endpoint error):")
        for row in sections['paper']['rows']:
            paper, tight, mine = row['paper'], row['paper_at_our_tolerance'], row['ours']
            lines.append(
                f"  {_goal_label(row):<30} paper {paper['trials_total']:4d} "
                f"({paper['cost']:.4f}, {paper['endpoint_error']:.1e})  at 1e-4 m "
                f"{tight['trials_total']:4d} ({tight['cost']:.4f})  ours {mine['trials']} "
                f"({mine['cost']:.4f}, {mine['endpoint_error']:.1e})")
    if 'store' in sections:
        for robot in sections['store']['rows']:
            summary = robot['summary']
            lines.append(f"Store ({robot['robot']}, {robot['store_tasks']} tasks): mean "
                         'paper trials / ours model iterations / ours compute s:')
            for key, label in (('cold', 'cold'),) + WEIGHTINGS + (
                    ('idw_and_neighbours', 'IDW+neighb.'),):
                s = summary[key]
                paper = s.get('paper_trials')
                lines.append(f"  {label:<11} {'-' if paper is None else f'{paper:.1f}':>6} "
                             f"{s['model_iterations']:8.1f} {s['compute_s']:8.3f}"
                             + (f"  estimate error {s['estimate_error']:.3f}"
                                if 'estimate_error' in s else '')
                             + (f"  cost gap {s['cost_gap']:.1e}" if 'cost_gap' in s else ''))
    if 'structures' in sections:
        best = sections['structures']['best']
        lines.append(f"Best structure: {best['family']} size {best['size']} "
                     f"(d = {best['parameters']}, mean J_c {best['mean_cost']:.4f})")
    if 'memory' in sections:
        lines.append('Memory growth (N: paper trials, ours model iterations with neighbours '
                     '/ estimate alone, estimate error mean / median):')
        for row in sections['memory']['rows']:
            lines.append(f"  {row['tasks']:5d}: {row['mean_paper_trials']:6.1f} "
                         f"{row['mean_model_iterations']:8.1f} "
                         f"{row['estimate_only']['mean_model_iterations']:8.1f} "
                         f"{row['mean_estimate_error']:.4f} {row['median_estimate_error']:.4f}")
    if 'mismatch' in sections:
        lines.append('Mismatched robot (trials ours / plain learning; cost ours / true optimum):')
        for row in sections['mismatch']['rows']:
            true_cost = row.get('true_cost')
            lines.append(
                f"  {row['scenario']:<7} {_goal_label(row):<30} "
                f"{row['trials']:3d} / {row['baseline_trials']:3d}   {row['cost']:.4f} / "
                + ('-' if true_cost is None else f'{true_cost:.4f}')
                + f"   error {row['endpoint_error']:.1e} m, {row['compute_s']:.1f} s")
    return '\n'.join(lines)


def add_arguments(parser):
    parser.add_argument('--json', metavar='FILE', help='write the report as JSON here')
    parser.add_argument('--plots', metavar='DIR', help='write PNG figures into this directory')
    parser.add_argument('--quick', action='store_true',
                        help='a reduced run (few goals, small stores) for tests')
    parser.add_argument('--sections', nargs='+', metavar='NAME',
                        help=f'sections to run (default: {" ".join(SECTIONS)} and the '
                             'registered extra sections)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the random goals')


def write_report(report, path):
    """The report as JSON at ``path`` (numpy scalars as floats), said on stderr."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1, default=float))
    print(f'wrote {path}', file=sys.stderr)


def run(args):
    sections = args.sections or list(SECTIONS) + list(EXTRA_SECTIONS)
    report = bench(sections, args.quick, args.seed)
    print(format_summary(report))
    if args.json:
        write_report(report, args.json)
    if args.plots:
        for path in write_plots(report, args.plots):
            print(f'wrote {path}', file=sys.stderr)
    return 0
