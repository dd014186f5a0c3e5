"""``paramlearn bench view``: the view's targets on the system as a user runs it.

``paramlearn up`` (``--config``, the ``--scenario`` true robot) runs as a child process; a
client (:class:`~paramlearn_ros.cli.client.LearnerClient`) learns ``--warm-up`` fresh goals
first, then runs ``--rounds`` rounds of one block of ``--block-seconds`` per condition
(``--conditions``, of :data:`CONDITIONS`):

- ``without`` — no view;
- ``node`` — ``paramlearn view`` as a child process, no browser on its page;
- ``page`` — ``paramlearn view`` and headless Chromium on its page (Debian's ``chromium``,
  as ``test/ros/test_view.py`` runs it: swiftshader, every host but 127.0.0.1 resolving to
  nothing), driven over the DevTools protocol (``--remote-debugging-port``, a websocket on
  127.0.0.1).

In every block a goal is sent on each tick of ``--trial-rate`` per second while none is in
flight: every ``FRESH_EVERY``-th a fresh goal (learning: one trial or a few), the others a
revisit of a goal learned before (one trial), so that about one trial per tick reaches the
learner and the view.

Measured:

- **frame rate** of the page: a ``requestAnimationFrame`` loop evaluated in the page counts
  its callbacks for the whole block while the trials arrive; the frames per second of each
  whole 1 s window (median and worst window over the ``page`` blocks, and the mean);
- **draw latency**: the view node's own log, ``trial N drawn X ms after the learner reported
  it`` (the learner's status stamp to the node's drawing call), median and max;
- **the learner's round trip** per condition: per trial the time from the learner's
  ``feedforward`` to its ``learner/status`` of that trial (as ``bench ros``'s goals part:
  :func:`.ros._timed_goal`), and per revisit (one trial each, the same work in every block)
  the goal's wall time; median and p90 per condition and the differences with the view
  less without;
- the CPU time of the view node and of the browser (all its processes) per block, as a
  share of the block's wall time (the machine's cores are the learner's too).

Targets (:data:`TARGETS`): fps median >= 30 (issue 20: "the page stays fluid at 1 trial/s"),
every trial drawn within 0.2 s of its report, and the round trip unchanged: per condition
with the view, the median per trial within ``ROUND_TRIP_TOLERANCE`` of the median without.
Exit status 1 when a target is missed.

Times in ms unless named ``_s``.
"""

import math
import re
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
from trajectory_msgs.msg import JointTrajectory

from ..cli.client import LearnerClient
from ..core.config import build_setup, node_parameters
from .browser import Browser
from .processes import cpu_seconds, free_port, stop
from .progress import Steps
from .ros import Arrivals, _timed_goal, statistics
from .standalone import finish, judged

CLI = [sys.executable, '-m', __package__.rpartition('.')[0] + '.cli.main']
FPS_TARGET = 30.0  # [1/s] issue 20: the page stays fluid at 1 trial/s
DRAW_TARGET_MS = 200.0  # [ms] issue 20: a trial's motion shown within 0.2 s of its report
ROUND_TRIP_TOLERANCE = 0.1  # "unchanged": the median trial round trip with the view within
# 10 % of the one without (block-to-block spread of the median on a quiet machine is a few %)
WARM_UP_GOALS = 2  # fresh goals learned before the blocks: what the first revisits revisit
FRESH_EVERY = 3  # every third goal of a block is fresh (learning), the others revisits
GOAL_RADII = (1.2, 3.0)  # [m] fresh goals: uniform in this ring about the base (planar4
# reaches 4 m), first quadrant (Table 2's goals are there), a seeded draw
GOAL_TIMEOUT = 120.0  # [s] a goal's final status
START_TIMEOUT = 90.0  # [s] the system and the page come up (a loaded machine)
WINDOW_S = 1.0  # [s] frame-rate windows
DRAWN = re.compile(r'trial (\d+) drawn ([0-9.]+) ms after')

# counts requestAnimationFrame callbacks (their times, performance.now() [ms]) until read
COUNT_FRAMES = """(() => {
  const f = window.__paramlearnFrames = {start: performance.now(), times: [], on: true};
  const tick = () => { if (!f.on) return; f.times.push(performance.now());
                       requestAnimationFrame(tick); };
  requestAnimationFrame(tick);
  return f.start;
})()"""
READ_FRAMES = """(() => {
  const f = window.__paramlearnFrames; f.on = false;
  return {start: f.start, end: performance.now(), times: f.times};
})()"""

TARGETS = {'fps_median': ('>=', FPS_TARGET), 'draw_latency_max_ms': ('<=', DRAW_TARGET_MS),
           'round_trip_median_change': ('<=', ROUND_TRIP_TOLERANCE)}
# the blocks of a round: no view; the view node alone (no browser); the view with the page
# open in the browser (on this machine: its rendering competes with the learner for CPU)
CONDITIONS = ('without', 'node', 'page')


def add_arguments(parser):
    parser.add_argument('--json', required=True, help='write the report here')
    parser.add_argument('--config', default='planar4.yaml', help='params file (config/*.yaml)')
    parser.add_argument('--scenario', default='severe',
                        help='true-robot scenario of the simulator (goals take a few trials)')
    parser.add_argument('--conditions', default=','.join(CONDITIONS),
                        help=f"comma-separated blocks of a round, of {', '.join(CONDITIONS)} "
                             "('without' and another)")
    parser.add_argument('--rounds', type=int, default=2, help='rounds of blocks')
    parser.add_argument('--block-seconds', type=float, default=20.0,
                        help='duration of a block [s]')
    parser.add_argument('--trial-rate', type=float, default=1.0,
                        help='goals sent per second at most (one trial each, or a few)')
    parser.add_argument('--seed', type=int, default=0, help='seed of the fresh goals')
    parser.add_argument('--warm-up', type=int, default=WARM_UP_GOALS,
                        help='fresh goals learned before the blocks')
    parser.add_argument('--work-dir', help='database and logs (default: a temporary one)')


# ------------------------------------------------------------------ processes
def wait_page(port, process, timeout=START_TIMEOUT):
    """Until http://127.0.0.1:port/ answers; RuntimeError when ``process`` (the view) exits
    or ``timeout`` passes."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f'paramlearn view exited ({process.returncode})')
        try:
            with urllib.request.urlopen(f'http://127.0.0.1:{port}/', timeout=2.0):
                return
        except (urllib.error.URLError, OSError):
            time.sleep(0.2)
    raise RuntimeError(f'the view served no page within {timeout:g} s')


# ------------------------------------------------------------------ figures
def frame_rates(frames, window_s=WINDOW_S):
    """Frames per second of each whole ``window_s`` window of a READ_FRAMES result (times
    in ms of the page's clock)."""
    times = np.asarray(frames['times'], float)
    start, end = float(frames['start']), float(frames['end'])
    windows = int((end - start) / (1e3 * window_s))
    edges = start + 1e3 * window_s * np.arange(windows + 1)
    return (np.histogram(times, edges)[0] / window_s).tolist() if windows else []


def draw_latencies(log_text):
    """[(trial, ms)] of the view node's 'trial N drawn X ms after' lines."""
    return [(int(n), float(ms)) for n, ms in DRAWN.findall(log_text)]


def fresh_goals(config, count, seed):
    """``count`` goals [m] uniform in the ring GOAL_RADII about the base, first quadrant,
    in the task axes' plane (seeded)."""
    axes = build_setup(node_parameters(config, 'learner')).robot.task_axes
    rng = np.random.default_rng(seed)
    radius = np.sqrt(rng.uniform(GOAL_RADII[0] ** 2, GOAL_RADII[1] ** 2, count))
    angle = rng.uniform(0.0, math.pi / 2.0, count)
    goals = np.zeros((count, len(axes)))
    goals[:, 0], goals[:, 1] = radius * np.cos(angle), radius * np.sin(angle)
    return [[round(float(v), 4) for v in goal] for goal in goals]


# ------------------------------------------------------------------ the bench
class Goals:
    """The goal of each tick: every FRESH_EVERY-th fresh, the others revisits in turn of
    the goals learned (converged) so far."""

    def __init__(self, fresh):
        self.fresh, self.learned, self._tick, self._revisit = list(fresh), [], 0, 0

    def next(self):
        self._tick += 1
        if self._tick % FRESH_EVERY == 1 or not self.learned:
            return self.fresh.pop(0), True
        self._revisit += 1
        return self.learned[self._revisit % len(self.learned)], False

    def done(self, goal, result):
        if result['state'] == 'converged' and goal not in self.learned:
            self.learned.append(goal)


def run_block(client, arrivals, goals, seconds, rate):
    """Goals for ``seconds``, one per tick of ``rate`` per second while none is in flight:
    the goals (dicts of :func:`.ros._timed_goal`, ``fresh`` added) and the block's wall
    time [s]."""
    rows = []
    started = time.perf_counter()
    tick = 0
    while time.perf_counter() - started < seconds:
        goal, fresh = goals.next()
        row = _timed_goal(client, arrivals, goal, GOAL_TIMEOUT)
        row['fresh'] = fresh
        goals.done(goal, row)
        rows.append(row)
        tick += 1
        elapsed = time.perf_counter() - started
        tick = max(tick, math.ceil(elapsed * rate))  # a long goal: the next tick after it
        client.spin_until(lambda: False, max(0.0, tick / rate - elapsed))
    return rows, time.perf_counter() - started


def measure(config='planar4.yaml', scenario='severe', conditions=CONDITIONS, rounds=2,
            block_seconds=20.0, trial_rate=1.0, seed=0, warm_up=WARM_UP_GOALS, work_dir=None):
    """The report of the bench (see the module's docstring): ``rounds`` rounds of one block
    per condition of ``conditions`` (of :data:`CONDITIONS`, in that order); the ROS
    environment (ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE) is this process's."""
    conditions = list(conditions)
    if 'without' not in conditions or not set(conditions) - {'without'} or \
            not set(conditions) <= set(CONDITIONS) or rounds < 1:
        raise ValueError(f"bench view: conditions of {', '.join(CONDITIONS)} with "
                         "'without' and another; rounds >= 1")
    temporary = None if work_dir else tempfile.TemporaryDirectory(prefix='bench-view-')
    files = Path(work_dir or temporary.name)
    files.mkdir(parents=True, exist_ok=True)
    for stale in files.glob('knowledge.db*'):
        stale.unlink()
    ticks = int(rounds * len(conditions) * block_seconds * trial_rate) + 1
    goals = Goals(fresh_goals(config, warm_up + ticks, seed))  # more than are used
    report = {'config': config, 'scenario': scenario, 'trial_rate': trial_rate,
              'block_s': block_seconds, 'fresh_every': FRESH_EVERY, 'warm_up_goals': warm_up,
              'conditions': conditions, 'blocks': []}
    steps = Steps(2 + rounds * len(conditions), 'bench view')
    with open(files / 'up.log', 'wb') as up_log:
        steps.begin('paramlearn up')
        up = subprocess.Popen(CLI + ['up', '--config', config, '--scenario', scenario,
                                     '--database', str(files / 'knowledge.db')],
                              stdout=up_log, stderr=subprocess.STDOUT)
        try:
            with LearnerClient(name='bench_view') as client:
                arrivals = Arrivals(client.node,
                                    {'feedforward': (JointTrajectory, 'feedforward')})
                client.wait_for_system(arrivals, timeout=START_TIMEOUT)
                steps.begin('warm-up goals')
                for _ in range(warm_up):
                    goal = goals.fresh.pop(0)
                    goals.done(goal, _timed_goal(client, arrivals, goal, GOAL_TIMEOUT))
                for index in range(rounds * len(conditions)):
                    condition = conditions[index % len(conditions)]
                    steps.begin(f'block {index + 1}: {condition}')
                    run = (lambda: run_block(client, arrivals, goals, block_seconds,
                                             trial_rate))
                    block = run_plain(run) if condition == 'without' else \
                        run_with_view(run, files, index, condition == 'page')
                    block['condition'] = condition
                    report['blocks'].append(block)
        finally:
            stop(up)
            steps.close()
    if temporary is not None:
        temporary.cleanup()
    return summarise(report)


def run_plain(run):
    rows, wall = run()
    return _block(rows, wall)


def run_with_view(run, files, index, page):
    """A block with ``paramlearn view`` and, with ``page``, the browser on its page: the
    frames counted in the page, the view's draw latencies, its and the browser's CPU
    time."""
    port = free_port()
    log_path = files / f'view_{index + 1}.log'
    with open(log_path, 'wb') as view_log:
        view = subprocess.Popen(CLI + ['view', '--port', str(port)], stdout=view_log,
                                stderr=subprocess.STDOUT)
        browser = None
        try:
            wait_page(port, view)
            if page:
                with open(files / f'chromium_{index + 1}.log', 'wb') as browser_log:
                    browser = Browser(f'http://127.0.0.1:{port}/', browser_log)
                browser.wait_drawn()
                browser.evaluate(COUNT_FRAMES)
            cpu = (cpu_seconds(pid=view.pid), browser.cpu_s() if page else 0.0)
            rows, wall = run()
            frames = browser.evaluate(READ_FRAMES) if page else None
            cpu = (cpu_seconds(pid=view.pid) - cpu[0],
                   browser.cpu_s() - cpu[1] if page else 0.0)
        finally:
            if browser is not None:
                browser.close()
            stop(view)
    block = _block(rows, wall)
    block.update({'draw_ms': [ms for _, ms in draw_latencies(log_path.read_text())],
                  'cpu_s': {'view': cpu[0], 'browser': cpu[1]},
                  'cpu_share': {'view': cpu[0] / wall, 'browser': cpu[1] / wall}})
    if page:
        block.update({'fps_windows': frame_rates(frames), 'frames': len(frames['times']),
                      'page_s': (frames['end'] - frames['start']) / 1e3})
    return block


def _block(rows, wall):
    trials = sum(r['trials'] for r in rows)
    return {'wall_s': wall, 'goals': rows, 'trials': trials, 'trial_rate': trials / wall,
            'trial_ms': [x for r in rows for x in r['trial_ms']],
            'revisit_ms': [1e3 * r['wall_s'] for r in rows if not r['fresh']]}


def summarise(report):
    """The report's figures over its blocks, and its targets judged."""
    blocks = report['blocks']
    by = {name: [b for b in blocks if b['condition'] == name] for name in report['conditions']}
    round_trip = {name: {'trial_ms': statistics([x for b in group for x in b['trial_ms']]),
                         'revisit_ms': statistics([x for b in group for x in b['revisit_ms']]),
                         'trial_rate': float(np.mean([b['trial_rate'] for b in group])),
                         'block_trial_median_ms': [float(np.median(b['trial_ms']))
                                                   if b['trial_ms'] else None for b in group]}
                  for name, group in by.items()}
    difference = {}  # with the view (node, page) less without
    for name in by:
        for kind in ('trial_ms', 'revisit_ms'):
            for figure in ('median', 'p90'):
                values = [round_trip[n][kind].get(figure) for n in ('without', name)]
                if name != 'without' and None not in values:
                    difference[f'{name}_{kind[:-3]}_{figure}_ms'] = values[1] - values[0]
    round_trip['difference'] = difference
    pages = by.get('page', [])
    fps = [x for b in pages for x in b['fps_windows']]
    frames, page_s = (sum(b[k] for b in pages) for k in ('frames', 'page_s'))
    report['fps'] = {'median': float(np.median(fps)) if fps else None,
                     'worst_window': float(min(fps)) if fps else None,
                     'mean': frames / page_s if page_s else None, 'windows': len(fps)}
    viewed = [b for b in blocks if b['condition'] != 'without']
    report['draw_latency_ms'] = statistics([x for b in viewed for x in b['draw_ms']])
    report['round_trip'] = round_trip
    report['cpu_share'] = {name: {k: float(np.mean([b['cpu_share'][k] for b in by[name]]))
                                  for k in ('view', 'browser')}
                           for name in by if name != 'without'}
    return judged(report, _targets)


def _targets(report):
    """(measured, target, met) per target: the page's frame rate (with a ``page`` block),
    the draw latency, and per condition with the view the median trial round trip's change
    relative to ``without``."""
    trip = report['round_trip']
    base = trip['without']['trial_ms'].get('median')
    measured = {'draw_latency_max_ms': report['draw_latency_ms'].get('max')}
    if 'page' in report['conditions']:
        measured['fps_median'] = report['fps']['median']
    for name in report['conditions']:
        change = trip['difference'].get(f'{name}_trial_median_ms')
        if name != 'without':
            measured[f'round_trip_median_change_{name}'] = \
                change / base if base and change is not None else None
    judged = {}
    for name, value in measured.items():
        sense, bound = TARGETS[name.rsplit('_', 1)[0] if '_change_' in name else name]
        met = value is not None and (value >= bound if sense == '>=' else value <= bound)
        judged[name] = (value, f'{sense} {bound:g}', met)
    return judged


def print_summary(report):
    fps, draw, trip = report['fps'], report['draw_latency_ms'], report['round_trip']
    print(f"bench view: {report['config']}, {report['scenario']}, "
          f"{len(report['blocks'])} blocks of {report['block_s']:g} s "
          f"({', '.join(report['conditions'])})")
    if 'page' in report['conditions']:
        print(f"  page: {_f(fps['median'])} fps median over {fps['windows']} windows of "
              f"{WINDOW_S:g} s, worst {_f(fps['worst_window'])}, mean {_f(fps['mean'])}")
    print(f"  drawn after the report: median {_f(draw.get('median'))} ms, max "
          f"{_f(draw.get('max'))} ms ({draw['count']} trials)")
    for name in report['conditions']:
        row = trip[name]
        share = report['cpu_share'].get(name)
        cpu = f"; CPU view {share['view']:.2f}, browser {share['browser']:.2f}" if share \
            else ''
        print(f"  {name:7s}: trial {_f(row['trial_ms'].get('median'))} ms median, "
              f"{_f(row['trial_ms'].get('p90'))} p90 ({row['trial_ms']['count']} trials, "
              f"{row['trial_rate']:.2f}/s); revisit goal {_f(row['revisit_ms'].get('median'))}"
              f" ms median, {_f(row['revisit_ms'].get('p90'))} p90{cpu}")
    print('  with less without: ' + ', '.join(
        f'{k} {v:+.1f}' for k, v in trip['difference'].items()))


def _f(value, spec='.1f'):
    return '-' if value is None or not math.isfinite(value) else format(value, spec)


def run(args):
    report = measure(args.config, args.scenario, args.conditions.split(','), args.rounds,
                     args.block_seconds, args.trial_rate, args.seed, args.warm_up,
                     args.work_dir)
    return finish(report, args.json, print_summary)
