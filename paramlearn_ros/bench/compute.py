"""``paramlearn bench compute``: the learner's own compute per goal and per trial, by phase.

Each goal is learned as the learner node learns it (:func:`learn_goal`): the knowledge
store's estimate for the goal (a :class:`~.knowledge.store.KnowledgeStore` in memory), the
method through :func:`~.learning.methods.run_method` with the learner's parameters of the
robot's params file (cold start, random starts, trial cap, the path guard), and, when it
converged, the learned task checked and kept by the store. Trials run offline on the
scenario's true robot (:class:`~.closed_loop_planning.SimulatedTrials`, recording every
10 ms as the simulator node); no ROS. A :class:`~.learning.timing.GoalTimes` records the
compute per phase (:data:`~.learning.timing.PHASES`; ``other``: the rest of the compute:
seeds, convergence checks, bookkeeping).

- robots: planar4 with the five Table 2 goals, Panda with three goals around its start tip
  (``robust.SPATIAL_OFFSETS``; skipped when its description is not installed);
- scenarios: ``mild``, ``severe`` and ``mujoco`` of ``config/scenarios.yaml``, and
  ``jtc_arm``: the learner over ROS on our jtc_arm behind its joint_trajectory_controller
  (:func:`~.arm.run_one`, ``bench arm``'s case ``effort_friction``: the effort interface,
  Coulomb and dry friction, the gravity compensation 5 % off; the robot's ``*_jtc.yaml``,
  at ``bench arm``'s real-time factor), warm only (the goals in turn on one system, as
  a user sends them): the learner's compute from its statuses' ``learner_s`` (its time
  less its trials') and ``phase_<name>_s``, wall time of the learner process whatever
  ``--clock``;
- methods: ``ours`` and ``plain``;
- modes: ``cold`` (each goal on a fresh learner: an empty store, a new RobotMemory) and
  ``warm`` (the goals in turn on one learner: the store holds the goals learned before,
  ``ours`` keeps one RobotMemory).

Per goal, on the report's clock (``--clock``: wall time, or this process's CPU time, what
the learner would take alone on a machine others share): the time [s] from the query to the
store, the trials' own time in this process (the simulated robot: not the learner's), the
learner's compute (the rest), its split by phase, and the robot's time (trials x T); the
goal's wall and CPU time both, trials included. Per trial: the compute the robot
waits for before each trial and after the last (the first includes the query and the first
plan, the last the final identification and the store), each split by phase. The summary
gives medians and 90th percentiles (linear interpolation) per robot x scenario x method x
mode, of the goals and of the trial waits.

Beside them, the MuJoCo engine of the simulator against ``mujoco.rollout`` for each robot
(:mod:`.engine`; ``--engine-trials``, 0 to leave it out), and per group the machine's speed
as the group met it (``calibration_ms``, :func:`calibration_ms`: a fixed work, timed on the
report's clock before and after the group): a shared machine's speed varies by a factor 1.5
and more within minutes, and a group's figures compare with another run's at the same
calibration only.

``--quick``: planar4, ``mild``, the first two goals, warm only, 3 engine trials (for tests).
"""

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from ..core.config import build_setup, node_parameters
from ..core.knowledge.idw import EXACT_HIT
from ..core.knowledge.store import KnowledgeStore
from ..core.knowledge.tasks import LearnedTask, TaskChecks, check_task
from ..core.learning.closed_loop_planning import SimulatedTrials
from ..core.learning.cold_start import feedback_theta
from ..core.learning.memory import RobotMemory
from ..core.learning.methods import inside_limits, run_method
from ..core.learning.results import LearningResult
from ..core.learning.timing import PHASES, GoalTimes
from ..core.sim.simulation import reference_from_theta
from ..core.sim.true_robot import SCENARIO_KEYS, TrueRobot, load_scenarios
from ..nodes.learner_config import LEARNER_PARAMETERS
from . import arm
from .compare import write_report
from .engine import TRIALS as ENGINE_TRIALS
from .engine import engine_ratio, format_engine
from .progress import progress
from .robust import RECORD_EVERY, case_tolerance, load_robot, robot_goals

ROBOTS = ('planar4.yaml', 'panda.yaml')
ARM_SCENARIO = 'jtc_arm'  # the learner over ROS on jtc_arm (module doc)
ARM_CASE = 'effort_friction'  # bench arm's case it runs
ARM_ROBOTS = {'planar4.yaml': 'planar4', 'panda.yaml': 'panda'}  # bench arm's robot names
SCENARIOS = ('mild', 'severe', 'mujoco', ARM_SCENARIO)
METHODS = ('ours', 'plain')
MODES = ('cold', 'warm')
QUICK = {'robots': ROBOTS[:1], 'scenarios': SCENARIOS[:1], 'modes': ('warm',), 'goals': 2,
         'engine_trials': 3}
OTHER = 'other'  # the compute outside every named phase
CLOCKS = {'wall': time.perf_counter, 'cpu': time.process_time}  # [s]
PERCENTILE = 90  # the summary's upper figure: the 90th percentile
# calibration_ms times this many rollouts of the nominal closed loop (planar4's 2-3 ms each,
# Panda's 5-8): a work of the kind the learner does (Pinocchio in the C++ step loop), long
# enough that the clock's resolution does not count, short beside a group (seconds)
CALIBRATION_RUNS = 5


def add_arguments(parser):
    parser.add_argument('--json', metavar='FILE', help='write the report as JSON here')
    parser.add_argument('--plots', metavar='DIR', help='write compute_phases.png here')
    parser.add_argument('--quick', action='store_true',
                        help='planar4, mild, two goals, warm only, 3 engine trials (for '
                             'tests)')
    parser.add_argument('--engine-trials', type=int, metavar='N',
                        help=f'trials of the MuJoCo engine against mujoco.rollout per robot '
                             f'(default: {ENGINE_TRIALS}; 0: none)')
    parser.add_argument('--robots', nargs='+', metavar='PARAMS', choices=ROBOTS,
                        help=f'params files (default: {" ".join(ROBOTS)})')
    parser.add_argument('--scenarios', nargs='+', metavar='NAME',
                        help=f'scenarios of config/scenarios.yaml and {ARM_SCENARIO} '
                             f'(default: {" ".join(SCENARIOS)})')
    parser.add_argument('--methods', nargs='+', choices=METHODS,
                        help=f'methods (default: {" ".join(METHODS)})')
    parser.add_argument('--modes', nargs='+', choices=MODES,
                        help=f'cold, warm or both (default: {" ".join(MODES)})')
    parser.add_argument('--goals', type=int, metavar='N',
                        help='the first N goals of each robot (default: all)')
    parser.add_argument('--clock', choices=sorted(CLOCKS), default='wall',
                        help="what the compute is timed on: 'wall' (perf_counter) or 'cpu' "
                             "(this process's CPU time: what the learner would take alone on "
                             "a machine others share)")


class Learner:
    """What the learner node keeps across goals (the knowledge store it queries, with the
    store's own settings; ``ours``' RobotMemory) and its parameters, for ``method``. With a
    true-robot ``scenario`` the store's ``goal_radius`` is 0 unless set, as ``paramlearn
    up`` starts it (a theta learned on a robot unlike its model lands elsewhere on it)."""

    def __init__(self, config, setup, settings, method, noise, tolerance, scenario):
        learner = {name: default for name, (default, _) in LEARNER_PARAMETERS.items()}
        learner.update(node_parameters(config, 'learner'))
        store = node_parameters(config, 'knowledge_store')
        if set(scenario) & set(SCENARIO_KEYS):
            store.setdefault('goal_radius', 0.0)
        self.setup, self.settings, self.method = setup, settings, method
        self.noise, self.tolerance = noise, tolerance
        self.parameters = learner
        self.store = KnowledgeStore(':memory:')
        self.weighting = str(store.get('weighting', 'idw'))
        self.neighbours = int(store.get('neighbours', 8))
        self.checks = TaskChecks(**{name: float(store[name]) for name in
                                    ('goal_radius', 'cost_tolerance', 'max_theta')
                                    if name in store})
        self.memory = RobotMemory(settings)

    def close(self):
        self.store.close()


def _query(learner, goal):
    """The store's estimate as the learner takes it: {'theta', 'neighbours', 'learned'},
    or None without knowledge."""
    s = learner.setup
    found = learner.store.query(s.knowledge_key, s.structure, s.q0, s.qd0, goal,
                                learner.weighting, learner.neighbours)
    if found is None:
        return None
    distances = np.asarray(found.distances, float)
    return {'theta': np.asarray(found.theta, float), 'neighbours': list(found.thetas),
            'learned': len(distances) > 0 and float(distances.min()) <= EXACT_HIT}


def _store(learner, goal, result):
    """The learned task checked and kept as the knowledge store node does; '' or why not."""
    s = learner.setup
    try:
        task = LearnedTask(s.knowledge_key, s.structure, s.q0, s.qd0, np.asarray(goal, float),
                           np.asarray(result.theta, float), float(result.cost),
                           int(result.trials), float(result.compute_s))
        check_task(task, s.robot, s.weights, learner.checks)
        learner.store.add(task)
    except ValueError as error:
        return f'not stored: {error}'
    return ''


def learn_goal(learner, goal, true_robot, clock='wall'):
    """One goal as the learner node learns it (module doc): a dict of its compute, timed on
    ``clock`` (CLOCKS)."""
    s, p = learner.setup, learner.parameters
    problem = s.problem(goal)
    criterion = s.criterion(problem)
    execute = SimulatedTrials(problem, learner.settings, true_robot, RECORD_EVERY)
    both = (time.perf_counter(), time.process_time())
    timings = GoalTimes(CLOCKS[clock])  # started now
    trials = timings.trials(execute)
    with timings.phase('knowledge_query'):
        estimate = _query(learner, goal)
    warm = estimate is not None
    cold = None
    if learner.method != 'plain' and not warm:
        with timings.phase('cold_start'):
            cold = (feedback_theta(problem) if p['cold_start'] == 'feedback'
                    else np.asarray(p['initial_theta'], float))
    try:
        result = run_method(
            learner.method, problem, criterion, trials, tolerance=learner.tolerance,
            max_trials=int(p['max_trials']), theta_start=estimate['theta'] if warm else cold,
            knowledge=estimate['neighbours'] if warm else (),
            random_starts=int(p['warm_random_starts'] if warm else p['random_starts']),
            endpoint_noise=learner.noise, settings=learner.settings, memory=learner.memory,
            start_learned=warm and estimate['learned'], guard=inside_limits, timings=timings)
    except Exception as error:  # the learner fails the goal and carries on; so does this
        result = LearningResult(None, False, reason=f'crash: {error!r}')
    stored = None
    if result.converged:
        with timings.phase('store'):
            stored = _store(learner, goal, result)
    ended = timings.clock()
    row = _goal_row(goal, result, timings, ended, warm, stored, float(s.structure.T))
    row['wall_s'], row['cpu_s'] = time.perf_counter() - both[0], time.process_time() - both[1]
    return row


def _goal_row(goal, result, timings, ended, knowledge, stored, T):
    """The row of a goal: totals, phases, and the compute before each trial and after
    (``timings``: its GoalTimes, started with the goal)."""
    started, trial_s = timings.started, timings.in_trials()
    compute = ended - started - trial_s
    phases = _with_other(timings.snapshot(), compute)
    edges = [started] + [t for span in timings.spans for t in span] + [ended]
    marks = timings.phases + [timings.snapshot()]
    waits, before = [], {}
    for k, mark in enumerate(marks):
        wait = edges[2 * k + 1] - edges[2 * k]
        split = {name: mark.get(name, 0.0) - before.get(name, 0.0) for name in mark}
        waits.append({'before_trial': k + 1 if k < len(timings.spans) else None,
                      'compute_s': wait, 'phases': _with_other(split, wait)})
        before = mark
    return {'goal': [float(g) for g in goal], 'knowledge': knowledge,
            'converged': bool(result.converged), 'reason': result.reason,
            'stored': stored, 'trials': result.trials, 'model_iterations':
            result.model_iterations, 'total_s': ended - started, 'trial_s': trial_s,
            'compute_s': compute, 'method_compute_s': result.compute_s, 'T': T,
            'robot_s': result.trials * T, 'phases': phases, 'calls': dict(timings.calls),
            'waits': waits}


def _with_other(phases, total):
    """Every phase's seconds (0 when not entered) and OTHER: ``total`` less their sum."""
    split = {name: float(phases.get(name, 0.0)) for name in PHASES}
    split[OTHER] = total - sum(split.values())
    return split


def run_sequence(config, setup, settings, scenario_name, scenario, method, mode, goals,
                 clock='wall'):
    """The goals of one robot, scenario, method and mode (module doc): their rows."""
    true_robot = TrueRobot.from_scenario(setup.robot, scenario)
    noise = float(true_robot.scenario['endpoint_noise'])
    tolerance = case_tolerance(true_robot.scenario)
    rows, learner = [], None
    for goal in goals:
        if learner is None or mode == 'cold':
            if learner is not None:
                learner.close()
            learner = Learner(config, setup, settings, method, noise, tolerance, scenario)
        rows.append(learn_goal(learner, goal, true_robot, clock))
        _print_row(setup.robot_name, scenario_name, method, mode, rows[-1])
    learner.close()
    return rows


def run_arm_sequence(config, method, count=None):
    """The first ``count`` goals (None: all) of one robot (its :func:`.robust.robot_goals`
    for the robot's ``*_jtc.yaml``) and method on jtc_arm over ROS (module doc), in turn on
    one system (warm: a cold goal would start the system anew): their rows."""
    robot = ARM_ROBOTS[config]
    learner_config, _, factor = arm.ROBOTS[robot]
    setup = build_setup(node_parameters(learner_config, 'learner'))
    goals = robot_goals(setup)[:count]
    T = float(setup.structure.T)
    rows = []
    with tempfile.TemporaryDirectory(prefix='paramlearn-bench-compute-') as work:
        report = arm.run_one(robot, ARM_CASE, method,
                             [(np.asarray(goal, float), False) for goal in goals], factor,
                             Path(work))
        for goal in report['goals']:
            rows.append(_arm_row(goal, T))
            _print_row(setup.robot_name, ARM_SCENARIO, method, 'warm', rows[-1])
    return rows


def _arm_row(goal, T):
    """A goal of bench arm's report as a row of this bench: its compute the learner's own
    (the ``learner_s`` of its final status: its time less its trials'), split by phase;
    the compute before each trial and after the last the difference of ``learner_s`` and of
    the phases between the statuses around it (the first from the goal's start)."""
    trials = goal.get('per_trial', [])
    final = goal.get('learner_phases_s') or {}
    marks = [(row.get('learner_s', np.nan), row.get('learner_phases_s') or {})
             for row in trials] + [(goal.get('learner_s', np.nan), final)]
    waits, before = [], (0.0, {})
    for k, (spent, phases) in enumerate(marks):
        wait = spent - before[0]
        split = {name: phases.get(name, 0.0) - before[1].get(name, 0.0) for name in PHASES}
        waits.append({'before_trial': k + 1 if k < len(trials) else None,
                      'compute_s': wait, 'phases': _with_other(split, wait)})
        before = (spent, phases)
    compute = marks[-1][0]
    wall = float(goal.get('wall_s', np.nan))  # NaN: the goal timed out (bench arm)
    count = goal['trials'] if np.isfinite(goal.get('trials', np.nan)) else len(trials)
    return {'goal': [float(g) for g in goal['goal']], 'knowledge': None,
            'converged': goal.get('state') == 'converged', 'reason': goal.get('reason', ''),
            'stored': None, 'trials': int(count), 'model_iterations': None,
            'total_s': wall, 'trial_s': wall - compute, 'compute_s': compute,
            'method_compute_s': goal.get('learner_compute_s'), 'T': T,
            'robot_s': int(count) * T, 'phases': _with_other(final, compute),
            'calls': {}, 'waits': waits, 'wall_s': wall, 'cpu_s': None}


def _print_row(robot, scenario, method, mode, row):
    top = sorted(row['phases'].items(), key=lambda item: -item[1])[:3]
    print(f"  {robot} {scenario} {method} {mode} {np.round(row['goal'], 3).tolist()}: "
          f"{row['trials']} trials {'ok' if row['converged'] else 'FAIL'}, compute "
          f"{row['compute_s']:.2f} s (" + ', '.join(f'{n} {v:.2f}' for n, v in top) + ')',
          flush=True)


def _stats(values):
    """{'median', 'p90', 'n'} of ``values`` (None for an empty list)."""
    values = [float(v) for v in values if v is not None]
    if not values:
        return {'median': None, 'p90': None, 'n': 0}
    return {'median': float(np.median(values)),
            'p90': float(np.percentile(values, PERCENTILE)), 'n': len(values)}


def summarize(groups):
    """Per group (robot, scenario, method, mode): medians and p90 of the goals' compute,
    of that compute in nominal rollouts of the group's calibration (``compute_rollouts``:
    the figure that does not move with the machine's speed), wall time, trials and compute
    per trial of T, and of every phase; the same of the trial waits."""
    summary = []
    for group in groups:
        rows = group['rows']
        waits = [wait for row in rows for wait in row['waits']]
        names = list(PHASES) + [OTHER]
        calibration = _stats(group.get('calibration_ms', []))
        rollout_s = None if calibration['median'] is None else 1e-3 * calibration['median']
        summary.append({
            **{key: group[key] for key in ('robot', 'scenario', 'method', 'mode')},
            'goals': len(rows), 'converged': sum(row['converged'] for row in rows),
            'calibration_ms': calibration,
            'per_goal': {
                'compute_s': _stats([row['compute_s'] for row in rows]),
                'compute_rollouts': _stats([row['compute_s'] / rollout_s for row in rows]
                                           if rollout_s else []),
                'total_s': _stats([row['total_s'] for row in rows]),
                'wall_s': _stats([row['wall_s'] for row in rows]),
                'cpu_s': _stats([row['cpu_s'] for row in rows]),
                'trials': _stats([row['trials'] for row in rows]),
                'compute_per_trial_of_T': _stats([row['compute_s'] / row['robot_s']
                                                  for row in rows if row['robot_s']]),
                'phases': {name: _stats([row['phases'][name] for row in rows])
                           for name in names}},
            'per_trial': {
                'compute_s': _stats([wait['compute_s'] for wait in waits]),
                'phases': {name: _stats([wait['phases'][name] for wait in waits])
                           for name in names}}})
    return summary


def bench(robots=ROBOTS, scenarios=SCENARIOS, methods=METHODS, modes=MODES, goals=None,
          clock='wall', engine_trials=ENGINE_TRIALS):
    """The report: per robot x scenario x method x mode the goals' rows; its summary; per
    robot the MuJoCo engine against mujoco.rollout (``engine_trials`` trials each)."""
    if clock not in CLOCKS:
        raise ValueError(f'clock must be one of {sorted(CLOCKS)}, not {clock!r}')
    known = load_scenarios()
    unknown = [name for name in scenarios if name not in known and name != ARM_SCENARIO]
    if unknown:
        raise ValueError(f'unknown scenarios {unknown}; config/scenarios.yaml has '
                         f'{sorted(known)}')
    if goals is not None and goals < 1:
        raise ValueError(f'--goals must be at least 1, got {goals}')
    if engine_trials < 0:
        raise ValueError(f'--engine-trials must be at least 0, got {engine_trials}')
    report = {'clock': clock, 'phases': list(PHASES) + [OTHER], 'scenarios': list(scenarios),
              'methods': list(methods), 'modes': list(modes), 'record_every_steps':
              RECORD_EVERY, 'percentile': PERCENTILE, 'groups': [], 'skipped': [],
              'engine': []}
    started = time.perf_counter()
    for config in robots:
        loaded = load_robot(config)
        if loaded is None:
            report['skipped'].append(f'{config}: robot description not installed')
            continue
        setup, settings = loaded
        targets = robot_goals(setup)[:goals]
        for name in progress(scenarios, f'bench compute: {config}'):
            for method in methods:
                for mode in modes:
                    if name == ARM_SCENARIO and mode != 'warm':
                        continue  # cold would start the whole system for each goal
                    before = calibration_ms(setup, settings, clock)
                    rows = (run_arm_sequence(config, method, goals)
                            if name == ARM_SCENARIO else
                            run_sequence(config, setup, settings, name, known[name], method,
                                         mode, targets, clock))
                    report['groups'].append({
                        'robot': setup.robot_name, 'scenario': name, 'method': method,
                        'mode': mode, 'rows': rows, 'calibration_ms': [
                            before, calibration_ms(setup, settings, clock)]})
        if engine_trials:
            report['engine'].append(engine_ratio(config, trials=engine_trials))
    report['summary'] = summarize(report['groups'])
    report['wall_s'] = time.perf_counter() - started
    return report


def calibration_ms(setup, settings, clock='wall'):
    """[ms] on ``clock`` (CLOCKS) the median time of one rollout of the nominal closed loop
    (the controller's own model as the plant, theta 0, recorded as the trials are) over
    CALIBRATION_RUNS of them: the machine's speed at this moment, in a unit of the
    learner's own work."""
    problem = setup.problem(setup.robot.fk(setup.q0))
    reference = reference_from_theta(problem, np.zeros(problem.structure.dim), settings.period)
    plant, times = TrueRobot(settings.controller), []
    for _ in range(CALIBRATION_RUNS):
        started = CLOCKS[clock]()
        plant.run(settings.controller, reference, problem.q0, problem.qd0, settings.dt,
                  settings.kp, settings.kd, RECORD_EVERY)
        times.append(CLOCKS[clock]() - started)
    return 1e3 * float(np.median(times))


def _cell(stats, scale=1.0, digits=2):
    if stats['median'] is None:
        return '-'
    return f"{scale * stats['median']:.{digits}f} ({scale * stats['p90']:.{digits}f})"


SHOWN = PHASES + (OTHER,)
SHORT = {'knowledge_query': 'query', 'cold_start': 'cold', 'global_plan': 'global',
         'local_plan': 'local',
         'identification': 'ident', 'validation': 'valid', 'sensitivity': 'sens',
         'prediction': 'pred'}


def format_summary(report):
    """The printed tables: per goal, then per trial wait; median (p90) [s], phases [ms]."""
    lines = [f"clock: {report['clock']}; calib: a nominal rollout [ms] on it, median before "
             f"and after the group (the machine's speed, calibration_ms); rollouts: the "
             f"compute in those rollouts (compute_rollouts)"]
    titles = (('per_goal', 'per goal'),
              ('per_trial', 'per trial (the wait before each trial and after the last)'))
    for part, title in titles:
        lines.append(f'{title}: compute median (p{PERCENTILE}) [s]; phases median (p'
                     f'{PERCENTILE}) [ms]')
        head = (f"{'robot':<8} {'scenario':<7} {'method':<6} {'mode':<5} "
                f"{'compute [s]':>13}" + (f" {'trials':>9} {'of T':>11} {'calib [ms]':>10}"
                                          f" {'rollouts':>11}" if part == 'per_goal' else '')
                + ''.join(f' {SHORT.get(name, name):>11}' for name in SHOWN))
        lines.append(head)
        for entry in report['summary']:
            figures = entry[part]
            line = (f"{entry['robot']:<8} {entry['scenario']:<7} {entry['method']:<6} "
                    f"{entry['mode']:<5} {_cell(figures['compute_s']):>13}")
            if part == 'per_goal':
                calibration = entry.get('calibration_ms', {}).get('median')
                line += (f" {_cell(figures['trials'], digits=0):>9}"
                         f" {_cell(figures['compute_per_trial_of_T']):>11}"
                         f" {'-' if calibration is None else f'{calibration:.2f}':>10}"
                         f" {_cell(figures['compute_rollouts'], digits=0):>11}")
            line += ''.join(f" {_cell(figures['phases'][name], 1e3, 0):>11}" for name in SHOWN)
            lines.append(line)
        lines.append('')
    if report['engine']:
        lines += [format_engine(report['engine']), '']
    lines += [f'skipped: {s}' for s in report['skipped']]
    lines.append(f"wall {report['wall_s']:.0f} s")
    return '\n'.join(lines)


def plot_phases(report, path):
    """Per robot x scenario x method x mode: the mean compute of a goal by phase (stacked
    bars), its median (solid tick) and the median robot time of a goal (trials x T, dotted
    tick) [s]; one panel per robot."""
    robots = list(dict.fromkeys(entry['robot'] for entry in report['summary']))
    names = list(PHASES) + [OTHER]
    palette = colormaps['tab20']  # the dark shades first, then the light ones
    colours = {name: palette((2 * i) % 20 + (2 * i) // 20) for i, name in enumerate(names)}
    figure = Figure(figsize=(9, 0.45 * len(report['summary']) + 1.6 * len(robots) + 0.6))
    axes = np.atleast_1d(figure.subplots(len(robots), 1, squeeze=False)[:, 0])
    groups = {(g['robot'], g['scenario'], g['method'], g['mode']): g['rows']
              for g in report['groups']}
    for axis, robot in zip(axes, robots):
        entries = [e for e in report['summary'] if e['robot'] == robot]
        labels = []
        for y, entry in enumerate(entries):
            rows = groups[(robot, entry['scenario'], entry['method'], entry['mode'])]
            left = 0.0
            for name in names:
                mean = float(np.mean([max(row['phases'][name], 0.0) for row in rows]))
                axis.barh(y, mean, left=left, color=colours[name],
                          label=name if y == 0 else None)
                left += mean
            for key, style in (('compute_s', '-'), ('robot_s', ':')):
                value = float(np.median([row[key] for row in rows]))
                axis.plot([value, value], [y - 0.45, y + 0.45], style, color='k', lw=2)
            labels.append(f"{entry['scenario']} {entry['method']} {entry['mode']}")
        axis.set_yticks(range(len(entries)), labels, fontsize=8)
        axis.invert_yaxis()
        axis.set_xlabel('per goal [s]: compute by phase (mean); median compute (solid); '
                        'median robot time, trials x T (dotted)', fontsize=8)
        axis.set_title(robot, fontsize=9)
        axis.grid(True, axis='x', alpha=0.3)
    handles, legend = axes[0].get_legend_handles_labels()
    figure.legend(handles, legend, loc='upper center', ncol=6, fontsize=7)
    figure.tight_layout(rect=(0, 0, 1, 1.0 - 0.6 / figure.get_figheight()))  # the legend
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    return path


def run(args):
    quick = QUICK if args.quick else {}
    engine_trials = args.engine_trials
    if engine_trials is None:
        engine_trials = quick.get('engine_trials', ENGINE_TRIALS)
    report = bench(args.robots or quick.get('robots', ROBOTS),
                   args.scenarios or quick.get('scenarios', SCENARIOS),
                   args.methods or METHODS, args.modes or quick.get('modes', MODES),
                   args.goals or quick.get('goals'), args.clock, engine_trials)
    print(format_summary(report))
    if args.json:
        write_report(report, args.json)
    if args.plots:
        print(f"wrote {plot_phases(report, Path(args.plots) / 'compute_phases.png')}",
              file=sys.stderr)
    return 0
