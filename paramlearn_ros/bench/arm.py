"""``paramlearn bench arm``: ``ours`` against ``plain`` on a joint_trajectory_controller.

Every run is the whole ROS system as a user starts it (``paramlearn up --arm jtc``: our
``jtc_arm``, the knowledge store, the learner with ``trial_backend: joint_trajectory``), a
fresh store and a fresh robot memory, one robot, one case, one method, the robot's goals
in turn:

- robots: planar4 (``planar4_jtc.yaml``: the five Table 2 goals, then the new goal of §3.2.1
  and two more) and the Panda (``panda_jtc.yaml``: five goals around its start tip, then
  three new ones among them; skipped when its description is not installed): the new
  goals measure the carry-over to a new goal on an arm that learned five;
- cases (:data:`CASES`): ``position_links`` (position interface, links 2 % longer than the
  model, the endpoint from the tracker ``jtc_arm/tracker``: only it sees the calibration
  error), ``effort_friction`` (effort interface: the arm's gravity compensation 5 % off,
  Coulomb friction, smoothed and dry: :data:`COULOMB`), ``effort_at_T`` (the same, the
  endpoint measured at T instead of settled), and both first cases with encoder and
  tracker noise (``*_noisy``);
- per run and goal: the learner's state and reason, trials, J_c of the final reference, and
  the *true* endpoint error of every trial from ``jtc_arm/ground_truth`` (never read by the
  learner): at the settled pose, or at T for ``endpoint_time: at_final_time`` (T after the
  trajectory's start on the arm's clock, from ``controller_state``); trials to
  1e-3 m and to 1e-4 m of it; the wall time of every trial split into ``compute`` (the
  learner's planning, from the previous trial's status to the next goal sent), ``reset``
  (the move back to q0 and its settling), ``trial`` (the FollowJointTrajectory goal, start
  to result) and ``settle`` (result to the trial's status: settling and the endpoint);
  they come from the controller's action status and ``learner/status`` as they arrive;
  and the learner's own compute per trial (``compute_s`` of its final status) with its
  ratio to the rest of the goals' wall time (the learner overhead: at
  ``--real-time-factor 1`` against T + settle + reset of a real arm);
- J_c of the model optimum: plain's first trial of a goal (plain starts at the optimum on
  the model, seeded by the store), so ours' J_c is compared with it.

The arm runs ``real_time_factor`` times faster than real time (``--real-time-factor``;
the store and the learner follow its ``/clock``): wall times are of this machine at that
factor, simulated seconds are wall seconds times the factor the arm kept up with
(``sim_rate`` in the JSON). ``--robots``, ``--cases``, ``--methods`` and ``--goals N``
choose a part (the test runs one goal of one case).
"""

import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from action_msgs.msg import GoalStatus, GoalStatusArray
from control_msgs.msg import JointTrajectoryControllerState
from geometry_msgs.msg import PointStamped
from rclpy.qos import qos_profile_action_status_default

from ..cli.client import LearnerClient
from ..cli.commands import System
from ..core.config import build_setup, node_parameters, resolve_urdf
from ..core.evaluation.paper_example import NEW_GOAL, TABLE2_GOALS
from ..core.learning.timing import PHASES
from ..nodes.ros_messages import phase_field
from .compare import write_report
from .robust import SPATIAL_OFFSETS, THRESHOLDS, case_tolerance
from .progress import Steps

ROBOTS = {  # name: (learner config, jtc_arm config, real-time factor)
    # the factors are about what this 2-core machine keeps up with (planar4 at 500 Hz,
    # the Panda's effort loop at 1 kHz); an arm that cannot keep up simply runs slower
    'planar4': ('planar4_jtc.yaml', 'planar4_jtc_arm.yaml', 5.0),
    'panda': ('panda_jtc.yaml', 'panda_jtc_arm.yaml', 2.5),
}
# Coulomb friction of the effort cases [N m]: the smoothed law c tanh(qd / 0.01 rad/s)
# (coulomb_friction: planar4 as bench robust's coulomb_0.5; the Panda's wrist joints, gains
# 10-80 N m/rad, 0.1, its big joints 0.5), which vanishes at rest, and MuJoCo's dry friction
# (frictionloss), which holds a joint still below it: the PD then stops short of the last
# point by up to frictionloss / p, about 1e-4 rad on planar4's joints and 5e-3 rad on the
# Panda's last joint, a static error the arm's model does not know.
COULOMB = {'planar4': 0.5, 'panda': [0.5, 0.5, 0.5, 0.5, 0.1, 0.1, 0.1]}
DRY_FRICTION = {'planar4': 0.2, 'panda': [0.3, 0.3, 0.3, 0.3, 0.05, 0.05, 0.05]}
LINK_SCALE = 1.02  # the true links 2 % longer than the model's
GRAVITY_MODEL_ERROR = 0.05  # the arm's gravity compensation 5 % off
ENCODER_NOISE = 1e-5  # [rad] sigma of the encoders in the noisy cases
TRACKER_NOISE = 1e-4  # [m] sigma per axis of the tracker in the noisy cases
CASES = {
    'position_links': {'interface': 'position', 'tracker': True},
    'effort_friction': {'interface': 'effort'},
    'effort_at_T': {'interface': 'effort', 'at_final_time': True},
    'position_links_noisy': {'interface': 'position', 'tracker': True, 'noise': True},
    'effort_friction_noisy': {'interface': 'effort', 'noise': True},
}
METHODS = ('ours', 'plain')
# Sensor rates of the bench's arm [Hz of the arm's clock]: joint states at 100 Hz (10
# samples in the learner's settle window of 0.1 s) and controller_state at 50 Hz keep the
# Python subscribers light at x5 real time; the ground truth and the tracker at 100 Hz.
ARM_RATES = {'joint_states_rate': 100.0, 'state_publish_rate': 50.0,
             'ground_truth_rate': 100.0}
TRACKER_RATE = 100.0
# The learner's wall-clock bound on one trial [s]: the configs' 20 s suit an arm at real
# time; a simulated arm on a loaded machine runs at a tenth of it (3 s of reset: 30 s).
TRIAL_TIMEOUT = 300.0
# The Panda's controller update in the bench [Hz] (its config: 1 kHz): 500 Hz halves the
# arm's cost (test_jtc_arm runs the same gains at 500 Hz).
UPDATE_RATE = {'panda': 500.0}
# The goals of the carry-over: planar4's new goal of §3.2.1 and two more among Table 2's;
# the Panda's five learned offsets from its start tip [m] (bench robust's three and two
# more) and three new ones among them.
PLANAR_NEW_GOALS = (NEW_GOAL, (1.8, 1.3), (1.3, 1.4))
SPATIAL_LEARNED_OFFSETS = SPATIAL_OFFSETS + ((0.05, 0.25, 0.1), (-0.15, 0.1, -0.1))
SPATIAL_NEW_OFFSETS = ((0.05, 0.0, -0.05), (-0.05, -0.1, 0.05), (0.1, 0.1, -0.15))
TRUTH_WINDOW = 0.05  # [s of the arm's clock] the settled true tip is averaged over this
# A trajectory start read from controller_state counts once this many states share it (a
# trial of T = 1 s gives 50 at 50 Hz; a hold or a stale reference gives fewer).
START_STATES = 3
START_SEARCH = 0.5  # [s of the arm's clock] the start is looked for this far from the estimate
GOAL_TIMEOUT = 300.0  # [s] wall time for one goal (30 trials of a slow arm)
START_TIMEOUT = 60.0  # [s] for the system to come up and the arm to publish
TERMINAL = (GoalStatus.STATUS_SUCCEEDED, GoalStatus.STATUS_CANCELED,
            GoalStatus.STATUS_ABORTED)


def add_arguments(parser):
    parser.add_argument('--json', metavar='FILE', help='write the report as JSON here')
    parser.add_argument('--plots', metavar='DIR', help='write PNG figures into this directory')
    parser.add_argument('--robots', nargs='+', choices=list(ROBOTS), default=list(ROBOTS))
    parser.add_argument('--cases', nargs='+', choices=list(CASES), default=list(CASES))
    parser.add_argument('--methods', nargs='+', choices=METHODS, default=list(METHODS))
    parser.add_argument('--goals', type=int, metavar='N',
                        help='only the first N goals of each robot')
    parser.add_argument('--real-time-factor', type=float, metavar='X',
                        help='of every arm (default: per robot, '
                             f'{", ".join(f"{k} {v[2]:g}" for k, v in ROBOTS.items())})')
    parser.add_argument('--log-dir', help="keep the nodes' output here (default: discarded)")


def robot_goals(name, setup):
    """The goals [m] of a robot in order, each with whether it is new after the others:
    five learned (planar4: Table 2's; the Panda: offsets from its start tip), then three new
    among them (the carry-over to a new goal on the same arm)."""
    if name == 'planar4':
        learned, new = TABLE2_GOALS, PLANAR_NEW_GOALS
    else:
        start = setup.robot.fk(setup.q0)
        learned, new = ([start + np.array(o) for o in offsets]
                        for offsets in (SPATIAL_LEARNED_OFFSETS, SPATIAL_NEW_OFFSETS))
    return [(np.array(g, dtype=float), False) for g in learned] + [
        (np.array(g, dtype=float), True) for g in new]


def case_overrides(robot, case, method, factor, database):
    """{node: parameters} of one run (the arm's case, the learner's method and sensors)."""
    spec = CASES[case]
    arm = {'real_time_factor': float(factor), 'command_interface': spec['interface'],
           'engine': 'mujoco', **ARM_RATES}
    if robot in UPDATE_RATE:
        arm['update_rate'] = UPDATE_RATE[robot]
    learner = {'method': method, 'trial_timeout': TRIAL_TIMEOUT}
    if spec.get('tracker'):
        arm.update(link_scale=LINK_SCALE, tracker_rate=TRACKER_RATE)
        learner.update(endpoint_source='endpoint_topic', endpoint_topic='/jtc_arm/tracker')
    if spec['interface'] == 'effort':
        arm.update(gravity_compensation=True, gravity_model_error=GRAVITY_MODEL_ERROR,
                   coulomb_friction=COULOMB[robot], frictionloss=DRY_FRICTION[robot])
    if spec.get('at_final_time'):
        learner['endpoint_time'] = 'at_final_time'
    if spec.get('noise'):
        arm['encoder_noise'] = ENCODER_NOISE
        if spec.get('tracker'):
            arm['endpoint_noise'] = TRACKER_NOISE  # System gives the learner this sigma
    learner['endpoint_tolerance'] = case_tolerance(
        {'endpoint_noise': arm.get('endpoint_noise', 0.0)})
    return {'jtc_arm': arm, 'learner': learner,
            'knowledge_store': {'database': str(database)}}


class Observer:
    """What a bench sees of the running system beside the learner's client: the arm's
    ground truth, the controller's goal statuses and every ``learner/status``, each with
    its wall arrival time (``time.monotonic()``)."""

    def __init__(self, controller, task_axes):
        self.client = LearnerClient(name='bench_arm')
        node = self.client.node
        self.axes = [('x', 'y', 'z').index(a) for a in task_axes]
        self.truth = []  # (wall [s], arm stamp [s], point [m])
        self.goals = {}  # uuid -> {status: first wall arrival [s]}
        self.starts = {}  # trajectory start on the arm's clock [us] -> controller states
        node.create_subscription(PointStamped, 'jtc_arm/ground_truth', self._on_truth, 100)
        node.create_subscription(GoalStatusArray,
                                 f"{controller.rstrip('/')}/follow_joint_trajectory/"
                                 '_action/status', self._on_goals,
                                 qos_profile_action_status_default)
        node.create_subscription(JointTrajectoryControllerState,
                                 f"{controller.rstrip('/')}/controller_state", self._on_state,
                                 100)

    def _on_truth(self, message):
        p = message.point
        self.truth.append((time.monotonic(),
                           message.header.stamp.sec + 1e-9 * message.header.stamp.nanosec,
                           np.array([p.x, p.y, p.z])))

    def _on_state(self, message):
        """The current trajectory's start on the arm's clock: the state's stamp less its
        reference's time_from_start."""
        stamp, elapsed = message.header.stamp, message.reference.time_from_start
        start = (stamp.sec - elapsed.sec) * 1_000_000 + (stamp.nanosec - elapsed.nanosec) // 1000
        self.starts[start] = self.starts.get(start, 0) + 1

    def trajectory_start(self, estimate):
        """The start [s, arm's clock] of the controller's trajectory nearest ``estimate``
        (the wall arrival of its goal mapped to the arm's clock, which lags by the
        messages' latency); the estimate when no controller state gives one."""
        found = [us * 1e-6 for us, count in list(self.starts.items())
                 if count >= START_STATES and abs(us * 1e-6 - estimate) <= START_SEARCH]
        return min(found, key=lambda s: abs(s - estimate)) if found else estimate

    def _on_goals(self, message):
        now = time.monotonic()
        for status in message.status_list:
            seen = self.goals.setdefault(bytes(status.goal_info.goal_id.uuid).hex(), {})
            seen.setdefault(int(status.status), now)

    def close(self):
        self.client.close()

    def intruders(self):
        """What else runs on this ROS domain ('' when nothing): a second arm or learner (a
        test or another bench that picked the same ROS_DOMAIN_ID) mixes its messages into
        the run's."""
        node = self.client.node
        counts = {'jtc_arm/ground_truth publishers': node.count_publishers(
                      node.resolve_topic_name('jtc_arm/ground_truth')),
                  'learner/status publishers': node.count_publishers(
                      node.resolve_topic_name('learner/status'))}
        return ', '.join(f'{count} {what}' for what, count in counts.items() if count > 1)

    # -------------------------------------------------------------- a goal
    def learn(self, goal, timeout):
        """Send ``goal``; (final status, [(wall arrival, status) of each trial], wall
        time of the send)."""
        trials = []

        def on_status(status):
            if status.get('state') not in ('converged', 'failed', 'canceled', 'rejected'):
                trials.append((time.monotonic(), status))
        sent = time.monotonic()
        final = self.client.send_goal(list(goal), timeout=timeout, on_status=on_status)
        return final, trials, sent

    def _starts(self, after, until):
        """Controller goals whose first status arrived in (after, until]: (start, end)
        wall times, by start (end None while running)."""
        rows = []
        for seen in self.goals.values():
            start = min(seen.values())
            if after < start <= until:
                ends = [seen[s] for s in TERMINAL if s in seen]
                rows.append((start, min(ends) if ends else None))
        return sorted(rows)

    def _arm_time(self, wall):
        """The arm's clock [s] at a wall arrival time, from the ground truth's stamps."""
        walls = np.array([row[0] for row in self.truth])
        stamps = np.array([row[1] for row in self.truth])
        return float(np.interp(wall, walls, stamps))

    def _truth_at(self, stamp):
        stamps = np.array([row[1] for row in self.truth])
        points = np.array([row[2] for row in self.truth])
        return np.array([np.interp(stamp, stamps, points[:, k]) for k in range(3)])

    def _settled_truth(self, wall):
        """The true tip the arm held after the motion before ``wall`` (a trial's status; the
        arm holds its final pose until the next controller goal, the next trial's reset):
        averaged over TRUTH_WINDOW of the arm's clock before that goal started (its arrival
        on the arm's clock) or, with none, before the last ground truth; by the ground
        truth's stamps, whenever it arrived. By arrival instead, a loaded machine's late
        ground truth put the window inside the motion (1.2 cm off a pose the tracker, and
        the same theta of plain's, had within 27 um: at 5x real time a 0.1 s delay is 0.5 s
        of the arm's clock)."""
        if not self.truth:
            return None
        following = [start for start, _ in self._starts(wall, math.inf)]
        stamps = np.array([row[1] for row in self.truth])
        last = min(self._arm_time(following[0]), stamps.max()) if following else stamps.max()
        held = (stamps <= last) & (stamps >= last - TRUTH_WINDOW)
        if not np.any(held):
            return None
        return np.mean(np.array([row[2] for row in self.truth])[held], axis=0)

    def trial_rows(self, goal, trials, sent, at_final_time, T):
        """Per trial: true error [m], the learner's error and J_c, the wall time split."""
        rows, previous = [], sent
        for wall, status in trials:
            motions = self._starts(previous, wall)
            row = {'trial': int(status['trials']), 'phase': status['state'],
                   'measured_error': float(status['endpoint_error']),
                   'cost': float(status['cost']), 'learner_phases_s': phase_seconds(status),
                   'learner_s': float(status.get('learner_s', math.nan))}
            if motions:
                reset = motions[-2] if len(motions) >= 2 else None
                start, end = motions[-1]
                end = wall if end is None else end
                row.update(compute_s=(reset or motions[-1])[0] - previous,
                           reset_s=start - reset[0] if reset else 0.0,
                           trial_s=end - start, settle_s=wall - end)
                if at_final_time:
                    estimate = self._arm_time(start)
                    begun = self.trajectory_start(estimate)
                    row['start_latency_s'] = estimate - begun
                    tip = self._truth_at(begun + T)
                else:
                    tip = self._settled_truth(wall)
            else:  # refused before sending, or a dry run: nothing moved
                row.update(compute_s=wall - previous, reset_s=0.0, trial_s=0.0, settle_s=0.0)
                tip = self._settled_truth(wall)
            row['true_error'] = (float(np.linalg.norm(tip[self.axes] - goal))
                                 if tip is not None else math.nan)
            rows.append(row)
            previous = wall
        return rows


def phase_seconds(status):
    """{phase: the goal's compute so far [s, wall]} of a learner status (its
    ``phase_<name>_s`` fields; 0 for those it does not carry)."""
    return {name: float(status.get(phase_field(name), 0.0)) for name in PHASES}


def first_below(rows, threshold):
    """The first trial whose true error is below ``threshold`` [m] (None: none)."""
    return next((row['trial'] for row in rows if row['true_error'] < threshold), None)


def _sim_rate(observer):
    """Simulated seconds per wall second the arm kept over the run."""
    if len(observer.truth) < 2:
        return math.nan
    (w0, s0, _), (w1, s1, _) = observer.truth[0], observer.truth[-1]
    return (s1 - s0) / (w1 - w0) if w1 > w0 else math.nan


def run_one(robot, case, method, goals, factor, work, log_dir=None):
    """One run: the system up, the goals in turn; its report (dict)."""
    config, arm_config, _ = ROBOTS[robot]
    values = node_parameters(config, 'learner')
    setup = build_setup(values)
    overrides = case_overrides(robot, case, method, factor,
                               Path(work) / f'{robot}-{case}-{method}.db')
    at_final_time = overrides['learner'].get('endpoint_time') == 'at_final_time'
    logs = Path(log_dir) / f'{robot}-{case}-{method}' if log_dir else None
    # the robot memory ours keeps (a fresh one per run), beside the logs when they are kept
    overrides['learner']['robot_memory_file'] = str(
        (logs if logs else Path(work)) / f'{robot}-{case}-{method}-memory.npz')
    started = time.monotonic()
    report = {'robot': robot, 'case': case, 'method': method, 'real_time_factor': factor,
              'tolerance': overrides['learner']['endpoint_tolerance'], 'goals': []}
    system = System(config, overrides, log_dir=logs, arm_config=arm_config)
    observer = None
    try:
        system.start()
        observer = Observer(str(values['controller']), setup.robot.task_axes)
        observer.client.wait_for_system(timeout=START_TIMEOUT, topics=('goal',))
        if not observer.client.spin_until(lambda: len(observer.truth) > 1, START_TIMEOUT):
            raise RuntimeError(f'{robot}: jtc_arm published no ground truth')
        for goal, new in goals:
            begun = time.monotonic()
            try:
                final, trials, sent = observer.learn(goal, GOAL_TIMEOUT)
            except RuntimeError as error:  # no final status in time: the run stops here
                report['goals'].append({'goal': goal.tolist(), 'state': 'timeout',
                                        'reason': str(error), 'trials': math.nan})
                break
            rows = observer.trial_rows(goal, trials, sent, at_final_time,
                                       setup.structure.T)
            shared = observer.intruders()
            if shared:
                print(f'bench arm: {robot} {case} {method} {goal}: the ROS domain is shared '
                      f'({shared}); the goal\'s figures are not this run\'s alone',
                      file=sys.stderr, flush=True)
            report['goals'].append({
                'goal': [round(float(v), 4) for v in goal], 'new_after_learned': new,
                'state': final.get('state'), 'reason': final.get('reason', ''),
                'trials': int(final.get('trials', len(rows))),
                'cost': float(final.get('cost', math.nan)),
                'measured_error': float(final.get('endpoint_error', math.nan)),
                'true_error': rows[-1]['true_error'] if rows else math.nan,
                **{f'trials_to_{t:g}': first_below(rows, t) for t in THRESHOLDS},
                'wall_s': time.monotonic() - begun,
                'learner_compute_s': float(final.get('compute_s', math.nan)),
                'learner_phases_s': phase_seconds(final),
                'learner_s': float(final.get('learner_s', math.nan)),
                'shared_domain': shared, 'per_trial': rows})
        report['sim_rate'] = _sim_rate(observer)
    finally:
        if observer is not None:
            observer.close()
        system.stop()
    report['wall_s'] = time.monotonic() - started
    return report


def model_optimum_costs(runs):
    """{(robot, case, goal): J_c of plain's first trial} (the model optimum)."""
    costs = {}
    for run in runs:
        if run['method'] != 'plain':
            continue
        for goal in run['goals']:
            if goal.get('per_trial'):
                costs[(run['robot'], run['case'], tuple(goal['goal']))] = \
                    goal['per_trial'][0]['cost']
    return costs


def bench(robots, cases, methods, goal_count=None, factor=None, log_dir=None, partial=None):
    """The report of every run; ``partial(report)`` (if given) gets the report so far after
    each run (a long bench that is stopped keeps what it measured)."""
    runs, skipped = [], []
    steps = Steps(len(robots) * len(cases) * len(methods), 'bench arm')
    with tempfile.TemporaryDirectory(prefix='paramlearn-bench-arm-') as work, steps:
        for robot in robots:
            config = ROBOTS[robot][0]
            values = node_parameters(config, 'learner')
            try:
                resolve_urdf(str(values['urdf']))
            except (FileNotFoundError, ModuleNotFoundError, ImportError) as error:
                skipped.append({'robot': robot, 'reason': str(error)})
                steps.bar.update(len(cases) * len(methods))
                continue
            goals = robot_goals(robot, build_setup(values))[:goal_count]
            for case in cases:
                for method in methods:
                    steps.write(f'bench arm: {robot} {case} {method} ...')
                    steps.begin(f'{robot} {case} {method}')
                    runs.append(run_one(robot, case, method, goals,
                                        factor or ROBOTS[robot][2], work, log_dir))
                    steps.write(format_run(runs[-1]))
                    if partial is not None:
                        partial(finish_report(runs, skipped))
    return finish_report(runs, skipped)


def finish_report(runs, skipped):
    """The report of ``runs``: the model optimum's J_c per goal, the summary, settings."""
    optimum = model_optimum_costs(runs)
    for run in runs:
        for goal in run['goals']:
            reference = optimum.get((run['robot'], run['case'], tuple(goal['goal'])))
            goal['model_optimum_cost'] = reference
            goal['cost_ratio'] = (goal['cost'] / reference if reference and
                                  goal.get('state') == 'converged' else None)
    return {'runs': runs, 'skipped': skipped, 'summary': summarize(runs),
            'settings': {'link_scale': LINK_SCALE, 'gravity_model_error': GRAVITY_MODEL_ERROR,
                         'coulomb_friction': COULOMB, 'frictionloss': DRY_FRICTION,
                         'encoder_noise': ENCODER_NOISE,
                         'tracker_noise': TRACKER_NOISE, 'arm_rates': ARM_RATES,
                         'update_rate': UPDATE_RATE, 'trial_timeout': TRIAL_TIMEOUT,
                         'thresholds': THRESHOLDS}}


def _timing(goal, key):
    return [row[key] for row in goal.get('per_trial', [])]


def summarize(runs):
    """Per robot, case and method: converged goals, median trials (all goals and the new
    goal), the worst true error, the mean wall split per trial."""
    rows = []
    for run in runs:
        goals = run['goals']
        learned = [g for g in goals if not g.get('new_after_learned')]
        trials = [g['trials'] for g in learned if g.get('state') == 'converged']
        new = [g['trials'] for g in goals if g.get('new_after_learned')]
        timings = {key: float(np.mean(sum((_timing(g, key) for g in goals), [])))
                   if any(g.get('per_trial') for g in goals) else math.nan
                   for key in ('compute_s', 'reset_s', 'trial_s', 'settle_s')}
        errors = [g['true_error'] for g in goals if g.get('state') == 'converged']
        timed = [g for g in goals if np.isfinite(g.get('learner_compute_s', math.nan))
                 and g.get('trials')]
        compute = sum(g['learner_compute_s'] for g in timed)
        moving = sum(g['wall_s'] for g in timed) - compute
        rows.append({'robot': run['robot'], 'case': run['case'], 'method': run['method'],
                     'converged': sum(g.get('state') == 'converged' for g in goals),
                     'goals': len(goals),
                     'median_trials': float(np.median(trials)) if trials else math.nan,
                     'max_trials': max(trials) if trials else math.nan,
                     'new_goal_trials': float(np.median(new)) if new else None,
                     'new_goals': new,
                     'worst_true_error': max(errors) if errors else math.nan,
                     'sim_rate': run.get('sim_rate', math.nan), **timings,
                     'think_s': compute / sum(g['trials'] for g in timed) if timed else math.nan,
                     'overhead': compute / moving if timed and moving > 0 else math.nan})
    return rows


def format_run(run):
    lines = [f'{run["robot"]} {run["case"]} {run["method"]} (x{run["real_time_factor"]:g}, '
             f'tolerance {run["tolerance"]:g} m, {run["wall_s"]:.0f} s)']
    lines.append(f'  {"goal":<24}{"state":<11}{"trials":>6}{"to 1e-3":>8}{"to 1e-4":>8}'
                 f'{"true err":>10}{"J_c":>9}  reason')
    for g in run['goals']:
        lines.append(f'  {str(g["goal"]):<24}{str(g.get("state")):<11}{g.get("trials"):>6}'
                     f'{str(g.get("trials_to_0.001")):>8}{str(g.get("trials_to_0.0001")):>8}'
                     f'{g.get("true_error", math.nan):>10.2e}{g.get("cost", math.nan):>9.3f}'
                     f'  {g.get("reason", "")[:60]}')
    return '\n'.join(lines)


def format_summary(report):
    lines = ['bench arm: ours against plain on jtc_arm (true endpoint error from '
             'jtc_arm/ground_truth)',
             f'{"robot":<8}{"case":<23}{"method":<7}{"conv":>6}{"med":>5}{"max":>5}'
             f'{"new":>5}{"worst true":>12}{"J_c/opt":>9}{"compute":>9}{"reset":>7}'
             f'{"trial":>7}{"settle":>7}{"sim x":>7}{"think":>7}{"overh.":>7}']
    ratios = {}
    for run in report['runs']:
        values = [g['cost_ratio'] for g in run['goals'] if g.get('cost_ratio')]
        ratios[(run['robot'], run['case'], run['method'])] = (
            float(np.median(values)) if values else math.nan)
    for row in report['summary']:
        ratio = ratios[(row['robot'], row['case'], row['method'])]
        new = '-' if row['new_goal_trials'] is None else f'{row["new_goal_trials"]:g}'
        lines.append(
            f'{row["robot"]:<8}{row["case"]:<23}{row["method"]:<7}'
            f'{row["converged"]:>3}/{row["goals"]:<2}{row["median_trials"]:>5g}'
            f'{row["max_trials"]:>5g}{new:>5}'
            f'{row["worst_true_error"]:>12.2e}{ratio:>9.3f}{row["compute_s"]:>9.2f}'
            f'{row["reset_s"]:>7.2f}{row["trial_s"]:>7.2f}{row["settle_s"]:>7.2f}'
            f'{row["sim_rate"]:>7.2f}{row.get("think_s", math.nan):>7.2f}'
            f'{row.get("overhead", math.nan):>7.1%}')
    for skip in report['skipped']:
        lines.append(f'{skip["robot"]}: skipped ({skip["reason"]})')
    lines.append('med/max: trials of the converged goals (new goals apart); new: median '
                 'trials of the new goals after the learned ones; J_c/opt: median '
                 "of J_c over the model optimum (plain's first trial); compute, reset, trial, "
                 'settle: mean wall seconds per trial; sim x: simulated s per wall s; '
                 "think: the learner's compute per trial (its final status' compute_s) [s]; "
                 'overh.: that compute over the rest of the goals\' wall time (the arm\'s: '
                 'trials, settling, resets; compute that overlaps a reset counts too)')
    return '\n'.join(lines)


def plot_report(report, directory):
    """Two figures: true endpoint error against trial per case (ours solid, plain dashed)
    and the trials to 1e-4 m per goal; the paths written."""
    from matplotlib.figure import Figure
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    keys = sorted({(run['robot'], run['case']) for run in report['runs']})
    if not keys:
        return paths
    figure = Figure(figsize=(4.2 * min(len(keys), 5), 3.4 * math.ceil(len(keys) / 5)))
    axes = figure.subplots(math.ceil(len(keys) / 5), min(len(keys), 5), squeeze=False)
    for axis, key in zip(axes.flat, keys):
        for run in report['runs']:
            if (run['robot'], run['case']) != key:
                continue
            style = '-' if run['method'] == 'ours' else '--'
            for k, goal in enumerate(run['goals']):
                rows = goal.get('per_trial') or []
                if rows:
                    axis.semilogy([r['trial'] for r in rows],
                                  np.maximum([r['true_error'] for r in rows], 1e-9), style,
                                  color=f'C{k}', marker='o', ms=3,
                                  label=run['method'] if k == 0 else None)
        axis.axhline(1e-4, color='grey', lw=0.8, ls=':')
        axis.set_title(f'{key[0]}: {key[1]}', fontsize=9)
        axis.set_xlabel('trial')
        axis.set_ylabel('true endpoint error [m]')
        axis.legend(fontsize=7)
    for axis in list(axes.flat)[len(keys):]:
        axis.set_visible(False)
    figure.tight_layout()
    path = directory / 'arm_true_error.png'
    figure.savefig(path, dpi=110)
    paths.append(path)

    figure = Figure(figsize=(max(6.0, 1.3 * len(keys)), 3.6))
    axis = figure.subplots()
    width = 0.38
    for m, method in enumerate(METHODS):
        medians = []
        for key in keys:
            runs = [r for r in report['runs'] if (r['robot'], r['case'], r['method']) ==
                    (*key, method)]
            values = [g.get('trials_to_0.0001') for r in runs for g in r['goals']]
            values = [v for v in values if v is not None]
            medians.append(np.median(values) if values else np.nan)
        axis.bar(np.arange(len(keys)) + (m - 0.5) * width, medians, width, label=method)
    axis.set_xticks(np.arange(len(keys)))
    axis.set_xticklabels([f'{r}\n{c}' for r, c in keys], fontsize=7)
    axis.set_ylabel('median trials to 1e-4 m (true)')
    axis.legend()
    figure.tight_layout()
    path = directory / 'arm_trials.png'
    figure.savefig(path, dpi=110)
    paths.append(path)
    return paths


def run(args):
    report = bench(args.robots, args.cases, args.methods, args.goals, args.real_time_factor,
                   args.log_dir, partial=(lambda r: write_report(r, args.json)) if args.json
                   else None)
    print(format_summary(report))
    if args.json:
        write_report(report, args.json)
    if args.plots:
        for path in plot_report(report, args.plots):
            print(f'wrote {path}', file=sys.stderr)
    runs_ok = all(g.get('state') != 'timeout' for r in report['runs'] for g in r['goals'])
    return 0 if runs_ok else 1
