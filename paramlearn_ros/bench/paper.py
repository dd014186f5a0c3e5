"""``paramlearn bench paper``: the paper's example (Lunde & Balchen 1989, §5) reproduced,
then beaten.

For every Table 2 goal, on the model executor (every execution is a trial):

- ``paper`` — the paper's gradient feasibility (eqns 24-25) from theta0, then its gradient
  projection with restoration (eqns 26-27);
- ``ours_cold`` — :func:`~.planning.learn_optimal` from theta0 with random starts;
- ``ours_warm`` — :func:`~.planning.learn_optimal` seeded by a knowledge store holding the
  other four goals' learned tasks (the IDW estimate and the neighbours' thetas, no random
  starts).

Also: the feasibility operators compared (gradient, pseudoinverse, damped), and the
interpolation experiment for the new goal [1.7, 1.6] (eqns 11-13). Writes JSON, PNG plots
(Figs. 3 and 4, and u(t)) and prints a table like Table 2.
"""

import json
import sys
import time
from pathlib import Path

import numpy as np

from . import plots
from ..core.knowledge.store import KnowledgeStore
from ..core.knowledge.tasks import LearnedTask
from ..core.knowledge.idw import estimate
from ..core.learning.methods import run_method
from ..core.learning.paper import FEASIBLE_METHODS, find_feasible
from ..core.learning.results import ModelExecutor
from ..core.learning.planning import learn_optimal
from ..core.evaluation.paper_example import (FIGURE4_GOAL, NEW_GOAL, PAPER_TOLERANCE, PUBLISHED,
                                             TABLE2_GOALS)
from ..core.config import build_setup, node_parameters
from .progress import progress

SAMPLE_PERIOD = 1e-3  # [s] of the sampled feedforward in the JSON
METHODS = ('paper', 'ours_cold', 'ours_warm')


def _curve(histories):
    """Learning-curve rows over consecutive runs, trials numbered from 1."""
    rows = []
    for history in histories:
        for entry in history:
            rows.append({'trial': len(rows) + 1, 'phase': entry.phase, 'J_f': entry.J_f,
                         'J_c': entry.cost, 'endpoint_error': entry.endpoint_error})
    return rows


def _task_entry(setup, problem, criterion, method, results, executor, trials_feasible,
                model_iterations, compute_s):
    """One ``tasks`` row: counts, cost, endpoint and the executed feedforward every 1 ms."""
    s = setup.structure
    final = results[-1]
    theta = final.theta
    t = np.linspace(0.0, s.T, int(round(s.T / SAMPLE_PERIOD)) + 1)
    goal = tuple(float(g) for g in problem.goal)
    return {
        'goal': list(goal), 'method': method,
        'converged': all(r.converged for r in results),
        'reason': '; '.join(r.reason for r in results if r.reason),
        'trials_feasible': trials_feasible,
        'trials_optimize': executor.count - trials_feasible,
        'trials_total': executor.count,
        'model_iterations': model_iterations, 'compute_s': compute_s,
        'cost': criterion.value(theta), 'endpoint_error': final.endpoint_error,
        'endpoint': final.last.endpoint.tolist(), 'q_final': final.last.q_final.tolist(),
        'theta': theta.tolist(),
        'paper_cost': PUBLISHED['paper_cost'].get(goal),
        'reference_cost': PUBLISHED['reference_cost'].get(goal),
        'structure': s.as_dict(), 'T': s.T, 'q0': setup.q0.tolist(),
        'joint_names': list(setup.robot.joint_names),
        'learning_curve': _curve([r.history for r in results]),
        't': t.tolist(), 'qdd': s.acceleration(theta, t).tolist(),
    }


def run_paper_method(setup, goal, theta0, max_deviation):
    """The paper's method: gradient feasibility from theta0, then gradient projection."""
    problem = setup.problem(goal)
    criterion = setup.criterion(problem)
    executor = ModelExecutor(problem)
    result = run_method('paper', problem, criterion, executor, theta_start=theta0,
                        feasible_tolerance=PAPER_TOLERANCE, max_deviation=max_deviation,
                        keep_cheapest=False)
    return _task_entry(setup, problem, criterion, 'paper', [result], executor,
                       result.trials_in('learning'), result.model_iterations,
                       result.compute_s)


def run_ours(setup, goal, method, theta_start=None, knowledge=(), random_starts=0, seed=0,
             extra_compute_s=0.0):
    """Ours (learn_optimal); ``extra_compute_s`` [s] adds model-side work such as a query."""
    problem = setup.problem(goal)
    criterion = setup.criterion(problem)
    executor = ModelExecutor(problem)
    result = learn_optimal(problem, criterion, executor, theta_start=theta_start,
                           knowledge=knowledge, random_starts=random_starts, seed=seed)
    return _task_entry(setup, problem, criterion, method, [result], executor,
                       result.trials_in('learning'), result.model_iterations,
                       result.compute_s + extra_compute_s)


def learned_task(setup, entry):
    """A :class:`LearnedTask` from a ``tasks`` row."""
    return LearnedTask(setup.robot_name, setup.structure, setup.q0, setup.qd0, entry['goal'],
                       entry['theta'], entry['cost'], entry['trials_total'],
                       entry['compute_s'])


def run_ours_warm(setup, goal, learned):
    """Ours seeded by a store (':memory:') of the ``learned`` tasks: estimate + neighbours."""
    store = KnowledgeStore(':memory:')
    try:
        store.add_many(learned)
        start = time.perf_counter()
        found = store.query(setup.robot_name, setup.structure, setup.q0, setup.qd0,
                            np.asarray(goal, float))
        query_s = time.perf_counter() - start
    finally:
        store.close()
    if found is None:
        raise RuntimeError(f'the knowledge store has nothing for goal {goal}')
    entry = run_ours(setup, goal, 'ours_warm', theta_start=found.theta,
                     knowledge=list(found.thetas), random_starts=0, extra_compute_s=query_s)
    entry['knowledge_query_s'] = query_s
    entry['knowledge_goals'] = found.goals.tolist()
    return entry


def feasible_comparison(setup, theta0, goals=TABLE2_GOALS):
    """Trials of each feasibility operator (§4.1) from theta0, per goal."""
    rows = []
    for goal in goals:
        problem = setup.problem(goal)
        criterion = setup.criterion(problem)
        row = {'goal': list(goal)}
        for method in FEASIBLE_METHODS:
            executor = ModelExecutor(problem)
            result = find_feasible(problem, criterion, executor, theta0, method=method,
                                   tolerance=PAPER_TOLERANCE)
            row[method] = {'trials': executor.count, 'converged': result.converged,
                           'endpoint_error': result.endpoint_error,
                           'compute_s': result.compute_s}
        rows.append(row)
    return rows


def _start_summary(entry):
    keys = ('trials_total', 'model_iterations', 'compute_s', 'cost', 'endpoint_error',
            'converged')
    return {key: entry[key] for key in keys}


def interpolation(setup, learned_entries, theta0, random_starts, seed, goal=NEW_GOAL):
    """The new-goal experiment (§3.2.1, §5): estimates from the learned thetas, and learning
    from the IDW estimate versus from theta0 (ours, and the paper's feasibility)."""
    goals = np.array([e['goal'] for e in learned_entries])
    thetas = np.array([e['theta'] for e in learned_entries])
    problem = setup.problem(goal)
    criterion = setup.criterion(problem)
    report = {'goal': list(goal), 'learned_goals': goals.tolist()}
    for name, weighting in (('weighted', 'idw'), ('unweighted', 'mean'),
                            ('nearest', 'nearest')):
        theta, _, _ = estimate(goal, goals, thetas, weighting)
        endpoint = problem.endpoint(theta)
        report[name] = {'theta': theta.tolist(), 'endpoint': endpoint.tolist(),
                        'error': float(np.linalg.norm(endpoint - problem.goal))}
    theta_idw = np.array(report['weighted']['theta'])
    report['ours_from_estimate'] = _start_summary(
        run_ours(setup, goal, 'ours', theta_start=theta_idw, random_starts=0))
    report['ours_from_theta0'] = _start_summary(
        run_ours(setup, goal, 'ours', theta_start=theta0, random_starts=random_starts,
                 seed=seed))
    for name, start in (('paper_feasible_from_estimate', theta_idw),
                        ('paper_feasible_from_theta0', theta0)):
        executor = ModelExecutor(problem)
        result = find_feasible(problem, criterion, executor, start, method='gradient',
                               tolerance=PAPER_TOLERANCE)
        report[name] = {'trials_total': executor.count, 'converged': result.converged,
                        'endpoint_error': result.endpoint_error, 'cost': result.cost}
    return report


def _summary(tasks, feasible, interp):
    by_method = {m: [t for t in tasks if t['method'] == m] for m in METHODS}
    summary = {}
    for method, rows in by_method.items():
        summary[method] = {
            'mean_cost': float(np.mean([r['cost'] for r in rows])),
            'trials_total': int(sum(r['trials_total'] for r in rows)),
            'max_endpoint_error': float(max(r['endpoint_error'] for r in rows)),
            'model_iterations': int(sum(r['model_iterations'] for r in rows)),
            'compute_s': float(sum(r['compute_s'] for r in rows)),
            'all_converged': all(r['converged'] for r in rows)}
    paper = {tuple(r['goal']): r for r in by_method['paper']}
    summary['ours_cost_le_paper_method'] = all(
        r['cost'] <= paper[tuple(r['goal'])]['cost']
        for m in ('ours_cold', 'ours_warm') for r in by_method[m])
    figure4 = paper[FIGURE4_GOAL]
    summary['figure4'] = {'goal': list(FIGURE4_GOAL),
                          'feasible_trials': figure4['trials_feasible'],
                          'optimization_steps': figure4['model_iterations'],
                          'optimization_trials': figure4['trials_optimize'],
                          'cost': figure4['cost']}
    summary['feasible_trials_total'] = {
        method: int(sum(row[method]['trials'] for row in feasible))
        for method in FEASIBLE_METHODS}
    summary['interpolation_error'] = {name: interp[name]['error']
                                      for name in ('weighted', 'unweighted', 'nearest')}
    return summary


def bench(config='planar4.yaml', random_starts=None, max_deviation=0.05, seed=0):
    """Run the whole experiment; returns the report (JSON-ready dict)."""
    values = node_parameters(config, 'learner')
    setup = build_setup(values)
    if setup.robot.task_dim != 2:
        raise ValueError('the paper bench needs a planar task ([x, y] task axes)')
    theta0 = setup.structure.check_theta(np.asarray(values['initial_theta'], float))
    if random_starts is None:
        random_starts = int(values.get('random_starts', 32))
    if random_starts < 1:
        raise ValueError('random_starts must be >= 1 for the cold start')
    started = time.perf_counter()
    paper = [run_paper_method(setup, goal, theta0, max_deviation)
             for goal in progress(TABLE2_GOALS, 'bench paper: paper method')]
    cold = [run_ours(setup, goal, 'ours_cold', theta_start=theta0,
                     random_starts=random_starts, seed=seed)
            for goal in progress(TABLE2_GOALS, 'bench paper: ours cold')]
    warm = [run_ours_warm(setup, entry['goal'],
                          [learned_task(setup, other) for other in cold if other is not entry])
            for entry in progress(cold, 'bench paper: ours warm')]
    tasks = paper + cold + warm
    feasible = feasible_comparison(setup, theta0)
    interp = interpolation(setup, cold, theta0, random_starts, seed)
    return {
        'config': str(config), 'robot': setup.robot_name,
        'settings': {'random_starts': random_starts, 'max_deviation': max_deviation,
                     'seed': seed, 'paper_tolerance_J_f': PAPER_TOLERANCE,
                     'theta0': theta0.tolist()},
        'theta0_endpoint': setup.problem(TABLE2_GOALS[0]).endpoint(theta0).tolist(),
        'tasks': tasks, 'feasible_comparison': feasible, 'interpolation': interp,
        'summary': _summary(tasks, feasible, interp),
        'published': _published_as_json(),
        'wall_s': time.perf_counter() - started,
    }


def _published_as_json():
    published = dict(PUBLISHED)
    for key in ('paper_cost', 'reference_cost'):
        published[key] = [{'goal': list(g), 'cost': c} for g, c in PUBLISHED[key].items()]
    return published


# ------------------------------------------------------------------ output
def _fmt(value, spec='.3f'):
    return '-' if value is None else format(value, spec)


def _vector(values, spec='.3f'):
    return '[' + ', '.join(format(v, spec) for v in values) + ']'


def _operator_trials(row):
    return ' / '.join(str(row[method]['trials']) for method in FEASIBLE_METHODS)


def format_table(report):
    """A text table like Table 2: published / paper-method / ours, and the interpolation."""
    rows = {(tuple(t['goal']), t['method']): t for t in report['tasks']}
    published = PUBLISHED
    lines = [
        "Table 2 — paper (published), paper-method (ours implementing it), ours "
        "(cold: from theta0; warm: from the other four goals' knowledge)",
        f"theta0 endpoint: {_vector(report['theta0_endpoint'])} "
        f"(published {_vector(published['theta0_endpoint'])})",
        '',
        f"{'goal':<11}|{'J_c: published':>15}{'paper-meth':>11}{'cold':>8}{'warm':>8}"
        f"{'reference':>10} |{'trials: pub':>12}{'paper-meth':>15}{'cold':>5}{'warm':>5} |"
        f"{'error: paper-m':>15}{'cold':>9}{'warm':>9}",
    ]
    for goal in TABLE2_GOALS:
        paper, cold, warm = (rows[(goal, m)] for m in METHODS)
        pub_trials = ('-' if goal != FIGURE4_GOAL else
                      f"{published['figure4']['feasible_trials']}+"
                      f"{published['figure4']['optimization_steps']}st")
        paper_trials = (f"{paper['trials_feasible']}+{paper['trials_optimize']}"
                        f"({paper['model_iterations']}st)")
        lines.append(
            f"{_vector(goal, 'g'):<11}|{_fmt(published['paper_cost'][goal], '.2f'):>15}"
            f"{paper['cost']:>11.3f}{cold['cost']:>8.3f}{warm['cost']:>8.3f}"
            f"{_fmt(published['reference_cost'][goal]):>10} |{pub_trials:>12}"
            f"{paper_trials:>15}{cold['trials_total']:>5}{warm['trials_total']:>5} |"
            f"{paper['endpoint_error']:>15.1e}{cold['endpoint_error']:>9.1e}"
            f"{warm['endpoint_error']:>9.1e}")
    summary = report['summary']
    lines += [
        "paper-meth trials = feasibility + projection trials (projection steps); "
        "'st' = optimization steps",
        f"model work, cold vs warm: {summary['ours_cold']['model_iterations']} vs "
        f"{summary['ours_warm']['model_iterations']} model iterations (Newton and SQP), "
        f"{summary['ours_cold']['compute_s']:.3f} s vs {summary['ours_warm']['compute_s']:.3f} s",
        '',
        f"Feasibility from theta0, trials ({' / '.join(FEASIBLE_METHODS)}): " + ', '.join(
            f"{_vector(row['goal'], 'g')} {_operator_trials(row)}"
            for row in report['feasible_comparison']),
        '',
    ]
    interp = report['interpolation']
    pub = published['interpolation']
    lines.append(f"Interpolation for {_vector(interp['goal'], 'g')}: endpoint (error)   "
                 'published endpoint (error)')
    for name, pub_endpoint, pub_error in (
            ('weighted', pub['weighted_endpoint'], pub['weighted_error']),
            ('unweighted', pub['unweighted_endpoint'], pub['unweighted_error']),
            ('nearest', None, None)):
        lines.append(f"  {name:<11}{_vector(interp[name]['endpoint'])} "
                     f"({interp[name]['error']:.3f})   "
                     + ('-' if pub_endpoint is None else
                        f'{_vector(pub_endpoint)} ({pub_error:.2f})'))
    for label, key in (('ours from the IDW estimate', 'ours_from_estimate'),
                       ('ours from theta0', 'ours_from_theta0'),
                       ('paper feasibility from the IDW estimate', 'paper_feasible_from_estimate'),
                       ('paper feasibility from theta0', 'paper_feasible_from_theta0')):
        row = interp[key]
        extra = (f", {row['model_iterations']} model iterations, {row['compute_s']:.3f} s"
                 if 'model_iterations' in row else '')
        lines.append(f"  {label}: {row['trials_total']} trials{extra}, J_c {row['cost']:.3f}, "
                     f"error {row['endpoint_error']:.1e}")
    return '\n'.join(lines)


def write_plots(report, directory, config='planar4.yaml'):
    """Fig. 4 (paper method on [2.0, 1.5]), Fig. 3 (final configurations) and u(t) of ours."""
    setup = build_setup(node_parameters(config, 'learner'))
    directory = Path(directory)
    rows = {(tuple(t['goal']), t['method']): t for t in report['tasks']}
    figure4 = rows[(FIGURE4_GOAL, 'paper')]
    paths = [plots.plot_learning_curve(
        figure4['learning_curve'], directory / 'fig4_learning_curve.png',
        f'paper method, p* = {list(FIGURE4_GOAL)}: feasibility then projection',
        tolerance=PAPER_TOLERANCE)]
    methods = (('paper method', 'paper'), ('ours', 'ours_cold'))
    panels = [(f"p* = {list(goal)}\nJ_c: " + ', '.join(
        f"{label} {rows[(goal, method)]['cost']:.2f}" for label, method in methods), goal,
        [(label, rows[(goal, method)]['q_final']) for label, method in methods])
        for goal in TABLE2_GOALS]
    paths.append(plots.plot_configurations(setup.robot, setup.q0, panels,
                                           directory / 'fig3_configurations.png'))
    ours = [rows[(goal, 'ours_cold')] for goal in TABLE2_GOALS]
    paths.append(plots.plot_accelerations(
        ours[0]['t'], [(f"p* = {g['goal']}, J_c {g['cost']:.2f}", g['qdd']) for g in ours],
        ours[0]['joint_names'], directory / 'ours_accelerations.png',
        title='ours: joint accelerations u(t)'))
    return paths


# ------------------------------------------------------------------ CLI
def add_arguments(parser):
    parser.add_argument('--config', default='planar4.yaml',
                        help='params file (learner section and /**); default planar4.yaml')
    parser.add_argument('--json', metavar='FILE', help='write the report as JSON here')
    parser.add_argument('--plots', metavar='DIR', help='write PNG figures into this directory')
    parser.add_argument('--random-starts', type=int, default=None,
                        help="random starts of ours cold (default: the learner's random_starts)")
    parser.add_argument('--max-deviation', type=float, default=0.05,
                        help='endpoint deviation [m] allowed in a projection line search')
    parser.add_argument('--seed', type=int, default=0, help='seed of the random starts')


def run(args):
    report = bench(args.config, args.random_starts, args.max_deviation, args.seed)
    print(format_table(report))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=1))
        print(f'wrote {path}', file=sys.stderr)
    if args.plots:
        for path in write_plots(report, args.plots, args.config):
            print(f'wrote {path}', file=sys.stderr)
    return 0
