"""``paramlearn bench robust``: learning on a robot unlike its model.

Cases x goals x methods, offline (:class:`~.closed_loop_planning.SimulatedTrials` runs the
true robot of each case of ``config/scenarios.yaml``, recording every 10 ms as the simulator
node):

- robots: planar4 with the five Table 2 goals, Panda with three goals around its start tip
  (``compare.SPATIAL_OFFSETS``; skipped when its description is not installed);
- methods: ``ours`` (:func:`~.ours.learn_adaptive`), ``plain``
  (:func:`~.plain.learn_plain`) and ``paper`` (gradient feasibility from the feedback
  curve fit, then gradient projection, as the learner runs it; planar4 only), each with
  the case's endpoint tolerance (:func:`case_tolerance`: 1e-4 m, or three sigmas of a noisy
  endpoint sensor), the case's endpoint sensor sigma, and 40 trials at most;
- per run: trials executed, trials to 1e-3 m, to 1e-4 m and to the case's tolerance of
  *true* endpoint error (the ground truth, never seen by the learner), converged or failed
  with its reason, J_c, the final true error, and any exception (a crash);
- per case and goal: the true-robot optimum (:func:`~.true_optima.true_optimum` on the
  noise-free true plant and its actuator lag, from ours' result) where the closed-loop
  sensitivity models the robot; for actuator delay and the MuJoCo engine the row says it
  is not computable;
- carry-over: on planar4, the Table 2 goals learned in turn with one
  :class:`~.memory.RobotMemory`, then new goals and the learned goals revisited.

``--quick`` runs fewer cases, goals and carry-over goals (for tests). No ROS here.
"""

import sys
import time
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ..core.sim.closed_loop import ControllerSettings
from ..core.learning.closed_loop_planning import SimulatedTrials
from ..core.learning.memory import RobotMemory
from ..core.evaluation.true_optima import true_optimum
from ..core.learning import methods
from ..core.evaluation.paper_example import NEW_GOAL, TABLE2_GOALS
from ..core.config import build_setup, node_parameters, resolve_urdf
from ..core.sim.true_robot import TrueRobot, load_scenarios
from .compare import write_report
from .progress import progress

CASES = ('mild', 'severe', 'coulomb_0.5', 'coulomb_2', 'links_2pct', 'lag_10ms',
         'mild_noisy', 'mild_encoder_1e-6', 'severe_everything', 'mujoco')
QUICK_CASES = ('coulomb_0.5', 'links_2pct', 'mild_noisy')
METHODS = ('ours', 'plain', 'paper')
ROBOTS = ('planar4.yaml', 'panda.yaml')
SPATIAL_OFFSETS = ((0.1, 0.2, -0.1), (-0.1, -0.25, 0.1), (0.15, -0.1, -0.2))  # [m]
THRESHOLDS = (1e-3, 1e-4)  # [m] of true endpoint error
TOLERANCE = 1e-4  # [m] endpoint tolerance of every method
NOISY_TOLERANCE = 3.0  # a noisy endpoint sensor's tolerance [sigma per axis]
MAX_TRIALS = 40
RECORD_EVERY = 10  # simulation steps between recorded rows (10 ms)
CARRY_CASES = ('mild', 'links_2pct', 'coulomb_0.5', 'lag_10ms', 'mujoco')
NEW_GOALS = (NEW_GOAL, (1.8, 1.3), (1.3, 1.4), (1.7, 1.1), (1.25, 1.65))
NOT_COMPUTABLE = ('torque_delay',)


def add_arguments(parser):
    parser.add_argument('--json', metavar='FILE', help='write the report as JSON here')
    parser.add_argument('--plots', metavar='DIR', help='write PNG figures into this directory')
    parser.add_argument('--quick', action='store_true',
                        help=f'cases {", ".join(QUICK_CASES)}, two goals, planar4 only')
    parser.add_argument('--cases', nargs='+', metavar='NAME',
                        help=f'cases of config/scenarios.yaml (default: {", ".join(CASES)})')


def load_robot(config):
    """(setup, settings) of a params file, or None when its robot description is missing."""
    values = node_parameters(config, 'learner')
    try:
        resolve_urdf(str(values['urdf']))
    except (FileNotFoundError, ModuleNotFoundError, ImportError):
        return None
    setup = build_setup(values)
    return setup, ControllerSettings.from_config(setup.robot, config)


def robot_goals(setup):
    """Goals [m]: Table 2 for the planar arm, offsets from the start tip for a spatial one."""
    if setup.robot.task_dim == 2:
        return [np.array(goal) for goal in TABLE2_GOALS]
    start = setup.robot.fk(setup.q0)
    return [start + np.array(offset) for offset in SPATIAL_OFFSETS]


def case_tolerance(scenario):
    """The endpoint tolerance [m] of a case: TOLERANCE, or NOISY_TOLERANCE sigmas of its
    endpoint sensor when that is larger (one measurement of a planar tip has a floor of
    sigma sqrt(2): a tolerance below the noise is judged only by averaging trials)."""
    return max(TOLERANCE, NOISY_TOLERANCE * float(scenario.get('endpoint_noise', 0.0)))


def optimum_note(scenario):
    """Why the true-robot optimum cannot be computed for ``scenario`` ('' when it can)."""
    if scenario.get('engine', 'pinocchio') == 'mujoco':
        return 'not computable: the true robot is integrated by MuJoCo'
    lagging = [key for key in NOT_COMPUTABLE if scenario.get(key, 0.0)]
    if lagging:
        return (f'not computable: the closed-loop sensitivity does not model '
                f'{", ".join(lagging)}')
    return ''


def run_method(method, problem, criterion, settings, true_robot, memory=None,
               max_trials=MAX_TRIALS):
    """One method on one goal and true robot: a dict of what was measured and the truth."""
    execute = SimulatedTrials(problem, settings, true_robot, RECORD_EVERY)
    noise = float(true_robot.scenario['endpoint_noise'])
    tolerance = case_tolerance(true_robot.scenario)
    started = time.perf_counter()
    try:
        result = methods.run_method(method, problem, criterion, execute, tolerance=tolerance,
                                    max_trials=max_trials, endpoint_noise=noise,
                                    settings=settings, memory=memory)
    except Exception as error:  # a crash is a result here: the bench counts them
        return {'method': method, 'crash': repr(error), 'converged': False, 'trials': None,
                'reason': f'crash: {error!r}', 'wall_s': time.perf_counter() - started,
                'tolerance': tolerance, 'trials_to_tolerance': None,
                **{f'trials_to_{t:g}': None for t in THRESHOLDS}}
    true_errors = [float(np.linalg.norm(p - problem.goal)) for p in execute.true_endpoints]
    row = {'method': method, 'crash': None, 'converged': bool(result.converged),
           'reason': result.reason, 'trials': result.trials, 'cost': float(result.cost),
           'measured_error': float(result.endpoint_error),
           'true_error': (true_errors[result.result_entry.trial - 1]  # the kept trial's
                          if true_errors and result.result_entry else None),
           'true_errors': true_errors, 'wall_s': time.perf_counter() - started,
           'theta': None if result.theta is None else [float(v) for v in result.theta],
           'tolerance': tolerance}
    for key, threshold in [(f'trials_to_{t:g}', t) for t in THRESHOLDS] + [
            ('trials_to_tolerance', tolerance)]:
        below = [k + 1 for k, e in enumerate(true_errors) if e < threshold]
        row[key] = below[0] if below else None
    return row


def case_rows(config, setup, settings, name, scenario, goals, methods):
    """Rows of one robot and case: every method on every goal, and the true optimum."""
    true_robot = TrueRobot.from_scenario(setup.robot, scenario)
    noise_free = TrueRobot(true_robot.plant, {'torque_lag': true_robot.scenario['torque_lag']})
    note = optimum_note(scenario)
    rows = []
    for goal in goals:
        problem = setup.problem(goal)
        criterion = setup.criterion(problem)
        row = {'robot': setup.robot_name, 'case': name, 'goal': [float(g) for g in goal],
               'runs': {m: run_method(m, problem, criterion, settings, true_robot)
                        for m in methods}}
        ours = row['runs'].get('ours', {})
        row.update(true_cost=None, cost_gap=None, true_optimum_note=note)
        if not note and ours.get('theta') is not None:
            started = time.perf_counter()
            try:
                theta, cost = true_optimum(problem, criterion, settings, noise_free,
                                           np.array(ours['theta']), starts=0,
                                           random_starts=0)
            except Exception as error:  # reported, never taken for a figure
                theta, row['true_optimum_note'] = None, f'failed: {error!r}'
            if theta is not None:
                row.update(true_cost=float(cost), cost_gap=ours['cost'] / cost - 1.0)
            elif not row['true_optimum_note']:
                row['true_optimum_note'] = 'not found from ours\' result'
            row['true_s'] = time.perf_counter() - started
        rows.append(row)
        _print_row(row)
    return rows


def _print_row(row):
    runs = '  '.join(f"{m} {r['trials']}/{r['trials_to_tolerance']} "
                     f"{'ok' if r['converged'] else 'FAIL'}" for m, r in row['runs'].items())
    gap = '' if row['cost_gap'] is None else f"  J_c gap {100 * row['cost_gap']:+.2f} %"
    print(f"  {row['robot']} {row['case']} {np.round(row['goal'], 3).tolist()}: {runs}{gap}",
          flush=True)


def carry_over(setup, settings, name, scenario, quick):
    """Goals learned in turn on one true robot with one memory: the Table 2 goals, then new
    goals, then the Table 2 goals again; trials (and trials to the case's tolerance of
    true error) and J_c of each."""
    true_robot = TrueRobot.from_scenario(setup.robot, scenario)
    memory = RobotMemory(settings)
    phases = (('learned', TABLE2_GOALS), ('new', NEW_GOALS[:2] if quick else NEW_GOALS),
              ('revisited', TABLE2_GOALS))
    entries = []
    for phase, goals in phases:
        for goal in goals:
            problem = setup.problem(goal)
            run = run_method('ours', problem, setup.criterion(problem), settings, true_robot,
                             memory)
            entries.append({'phase': phase, 'goal': list(goal), **{
                key: run.get(key) for key in ('trials', 'trials_to_tolerance', 'converged',
                                              'cost', 'true_error', 'reason')}})
    summary = {phase: _median([e['trials'] for e in entries if e['phase'] == phase])
               for phase, _ in phases}
    return {'case': name, 'entries': entries, 'median_trials': summary}


def _median(values):
    values = [v for v in values if v is not None]
    return float(np.median(values)) if values else None


def summarize(rows):
    """Per robot, case and method: converged, crashes, median and max trials to the case's
    tolerance (true error), worst final true error; and the goal x case pairs where ours
    took more trials to it than plain."""
    summary = []
    keys = sorted({(r['robot'], r['case']) for r in rows}, key=lambda k: (
        k[0], CASES.index(k[1]) if k[1] in CASES else len(CASES)))
    for robot, case in keys:
        group = [r for r in rows if (r['robot'], r['case']) == (robot, case)]
        entry = {'robot': robot, 'case': case, 'goals': len(group), 'tolerance': next(
            (run['tolerance'] for r in group for run in r['runs'].values()), TOLERANCE)}
        for method in METHODS:
            runs = [r['runs'][method] for r in group if method in r['runs']]
            if not runs:
                continue
            to = [r['trials_to_tolerance'] for r in runs]
            entry[method] = {
                'converged': sum(r['converged'] for r in runs),
                'crashes': sum(r['crash'] is not None for r in runs),
                'reached_tolerance': sum(t is not None for t in to),
                'median_trials_to_tolerance': _median(to),
                'max_trials_to_tolerance': max((t for t in to if t is not None), default=None),
                'median_trials': _median([r['trials'] for r in runs]),
                'worst_true_error': max((r['true_error'] for r in runs
                                         if r.get('true_error') is not None), default=None)}
        gaps = [r['cost_gap'] for r in group if r['cost_gap'] is not None]
        entry['max_cost_gap'] = max(gaps, default=None)
        entry['true_optimum'] = ('computed' if gaps else
                                 next((r['true_optimum_note'] for r in group), ''))
        entry['ours_more_trials_than_plain'] = [
            r['goal'] for r in group if 'plain' in r['runs']
            and _more(r['runs']['ours']['trials_to_tolerance'],
                      r['runs']['plain']['trials_to_tolerance'])]
        summary.append(entry)
    return summary


def _more(ours, plain):
    """Ours needed more trials to the threshold than plain (never reaching it counts as
    infinitely many)."""
    return (np.inf if ours is None else ours) > (np.inf if plain is None else plain)


def bench(cases, quick):
    scenarios = load_scenarios()
    unknown = [c for c in cases if c not in scenarios]
    if unknown:
        raise ValueError(f'unknown cases {unknown}; config/scenarios.yaml has '
                         f'{sorted(scenarios)}')
    report = {'tolerance': TOLERANCE, 'noisy_tolerance_sigmas': NOISY_TOLERANCE,
              'max_trials': MAX_TRIALS, 'record_every_steps':
              RECORD_EVERY, 'cases': list(cases), 'rows': [], 'skipped': [], 'carry_over': []}
    started = time.perf_counter()
    for config in ROBOTS[:1] if quick else ROBOTS:
        loaded = load_robot(config)
        if loaded is None:
            report['skipped'].append(f'{config}: robot description not installed')
            continue
        setup, settings = loaded
        goals = robot_goals(setup)[:2] if quick else robot_goals(setup)
        methods = METHODS if setup.robot.task_dim == 2 else METHODS[:2]
        for name in progress(cases, f'bench robust: {config}'):
            report['rows'] += case_rows(config, setup, settings, name, scenarios[name], goals,
                                        methods)
        if setup.robot.task_dim == 2:
            for name in CARRY_CASES[:1] if quick else CARRY_CASES:
                report['carry_over'].append(carry_over(setup, settings, name, scenarios[name],
                                                       quick))
    report['summary'] = summarize(report['rows'])
    report['wall_s'] = time.perf_counter() - started
    return report


def _figure(value, digits=0, scale=1.0):
    return '-' if value is None else f'{scale * value:.{digits}f}'


def _method_cells(result, goals):
    """conv/n, median and max trials to the tolerance, median trials run, worst final
    true error [um] of a method."""
    if result is None:
        return '-'
    crashes = f" {result['crashes']} crash" if result['crashes'] else ''
    return (f"{result['converged']}/{goals}{crashes} "
            f"{_figure(result['median_trials_to_tolerance'], 1):>4} "
            f"{_figure(result['max_trials_to_tolerance']):>3} "
            f"{_figure(result['median_trials'], 1):>4} "
            f"{_figure(result['worst_true_error'], 1, 1e6):>6}")


def format_summary(report):
    """The printed table: per robot and case, ours / plain / paper."""
    lines = ['per method: converged/goals, median and max trials to the case\'s tolerance of '
             'true error, median trials run, worst final true error [um]',
             f"{'robot':<8} {'case':<18} {'tol [um]':>8} | {'ours':<27} | {'plain':<27} | "
             f"{'paper':<27} | J_c gap max | ours > plain"]
    for entry in report['summary']:
        gap = entry['max_cost_gap']
        cells = [_method_cells(entry.get(m), entry['goals']) for m in METHODS]
        lines.append(f"{entry['robot']:<8} {entry['case']:<18} "
                     f"{_figure(entry['tolerance'], 0, 1e6):>8} | "
                     + ' | '.join(f'{c:<27}' for c in cells)
                     + f" | {'n/a' if gap is None else f'{100 * gap:+.2f} %':<11} | "
                     + f"{len(entry['ours_more_trials_than_plain'])}")
    for carry in report['carry_over']:
        lines.append(f"carry-over {carry['case']}: median trials " + ', '.join(
            f'{phase} {_figure(value, 1)}' for phase, value in carry['median_trials'].items()))
    lines += [f'skipped: {s}' for s in report['skipped']]
    lines.append(f"wall {report['wall_s']:.0f} s")
    return '\n'.join(lines)


def plot_trials(report, path):
    """Median trials to the case's tolerance (true error) per case, ours against plain, one
    panel per robot; a case where a method never reached it is drawn at the trial cap, hatched."""
    robots = sorted({entry['robot'] for entry in report['summary']})
    figure = Figure(figsize=(max(7, 0.8 * len(report['cases']) + 2), 3.6 * len(robots)))
    axes = np.atleast_1d(figure.subplots(len(robots), 1, squeeze=False)[:, 0])
    for axis, robot in zip(axes, robots):
        entries = [e for e in report['summary'] if e['robot'] == robot]
        x = np.arange(len(entries))
        for k, method in enumerate(('ours', 'plain')):
            values = [e.get(method, {}).get('median_trials_to_tolerance') for e in entries]
            heights = [MAX_TRIALS if v is None else v for v in values]
            bars = axis.bar(x + (k - 0.5) * 0.4, heights, 0.4, label=method)
            for bar, value in zip(bars, values):
                if value is None:
                    bar.set_hatch('//')
        axis.set_xticks(x, [f"{e['case']} ({1e6 * e['tolerance']:.0f} um)" for e in entries],
                        rotation=25, ha='right', fontsize=8)
        axis.set_ylabel('median trials to tolerance')
        axis.set_title(robot, fontsize=9)
        axis.grid(True, axis='y', alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle('A robot unlike its model: trials per case (true endpoint error)',
                    fontsize=10)
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path


def run(args):
    cases = args.cases or (QUICK_CASES if args.quick else CASES)
    report = bench(list(cases), args.quick)
    print(format_summary(report))
    if args.json:
        write_report(report, args.json)
    if args.plots:
        print(f"wrote {plot_trials(report, Path(args.plots) / 'robust_trials.png')}",
              file=sys.stderr)
    return 0
