"""``paramlearn up`` and ``paramlearn demo``: the ROS system as child processes.

:class:`System` starts the nodes as child processes: the knowledge store, the learner and our
simulator, or, when the learner's ``trial_backend`` is ``joint_trajectory``, the store and the
learner only (the arm is a running joint_trajectory_controller), plus our ``jtc_arm`` when
asked (``up --arm jtc``: a self-contained demo). The demo drives them with
:class:`~.client.LearnerClient` (which also serves goal, query, save, load and summary).
"""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import yaml
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from .client import LearnerClient
from ..core.evaluation.paper_example import NEW_GOAL, PUBLISHED, TABLE2_GOALS
from ..core.config import TASK_PARAMETERS, build_setup, config_path, node_parameters
from ..core.sim.true_robot import SCENARIO_KEYS
from ..nodes.supervision import (CONFIGURATION_EXIT, PARENT_VARIABLE, REASON_VARIABLE, Backoff,
                                 GoalWatch, set_death_signal)
from ..nodes.dds_profile import use_discovery_profile
from ..nodes.trial_auth import KEY_VARIABLE, new_key

NODES = ('knowledge_store', 'simulator', 'learner')
JTC_NODES = ('knowledge_store', 'learner')  # trial_backend joint_trajectory: a running arm
ARM_NODE = 'jtc_arm'  # our simulated ros2_control arm, started first with --arm jtc
ARMS = ('jtc',)
NODE_PACKAGE = __package__.rpartition('.')[0] + '.nodes'  # the node modules, for -m


# ------------------------------------------------------------------ processes
def wait_until(predicate, timeout, poll=0.02):
    """Poll ``predicate`` every ``poll`` [s] until it holds (True) or ``timeout`` [s]
    passes (False)."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll)
    return True


def process_memory_kb(pid):
    """VmRSS and VmHWM [kB] of a process from /proc/<pid>/status (OSError once it is
    gone)."""
    fields = {}
    with open(f'/proc/{pid}/status') as stream:
        for line in stream:
            key, _, value = line.partition(':')
            if key in ('VmRSS', 'VmHWM'):
                fields[key] = int(value.split()[0])
    return fields


def scenario_parameters(name):
    """Simulator parameters of a named true-robot scenario (config/scenarios.yaml)."""
    if not name:
        return {}
    from ..core.sim.true_robot import load_scenarios  # validates the keys and values
    scenarios = load_scenarios()
    if name not in scenarios:
        raise ValueError(f'unknown scenario {name!r}; known: {sorted(scenarios)}')
    return dict(scenarios[name])


def learner_backend(config, overrides=None):
    """The learner's ``trial_backend`` in params file ``config`` (and ``overrides``)."""
    values = node_parameters(config, 'learner')
    values.update((overrides or {}).get('learner', {}))
    return str(values.get('trial_backend', 'simulator'))


def default_arm_config(config):
    """The jtc_arm params file that goes with ``config``: ``<robot_name>_jtc_arm.yaml``."""
    return f"{node_parameters(config, 'learner').get('robot_name', 'planar4')}_jtc_arm.yaml"


class System:
    """The nodes as child processes with one params file and an overlay.

    The nodes: ``knowledge_store``, ``simulator`` and ``learner``; when the learner's
    ``trial_backend`` is ``joint_trajectory``, ``knowledge_store`` and ``learner`` only (the
    arm is a running joint_trajectory_controller), and with ``arm_config`` (a params file
    of ``jtc_arm``, read after ``config``) also ``jtc_arm``, started first. ``overrides``
    maps node name to {parameter: value}; they are written to an overlay params file passed
    after the configuration, so they take precedence. A simulator or jtc_arm given
    true-robot (scenario) parameters makes a robot unlike the model, whose learned thetas
    land elsewhere on the model: the store's ``goal_radius`` is then 0 (not checked) unless
    set, and the learner's ``endpoint_noise`` is the simulator's endpoint sensor sigma (or
    the jtc_arm tracker's, when the learner reads it: ``endpoint_source: endpoint_topic``;
    what a user sets from the sensor's data sheet) unless set. A jtc_arm whose
    ``real_time_factor`` is not 1 publishes ``/clock``: the store and the learner then get
    ``use_sim_time: true`` unless set. The children share the system's trial key
    (``PARAMLEARN_TRIAL_KEY``: the one in the environment, else a new one) and die with the
    thread that started them (``PR_SET_PDEATHSIG``).
    """

    def __init__(self, config, overrides=None, namespace='', log_dir=None, arm_config=None):
        self.config = str(config_path(config))
        self.overrides = {node: dict(values) for node, values in (overrides or {}).items()}
        self.arm_config = str(config_path(arm_config)) if arm_config else None
        joint_trajectory = learner_backend(self.config, self.overrides) == 'joint_trajectory'
        if self.arm_config and not joint_trajectory:
            raise ValueError(f"a jtc_arm needs the learner's trial_backend "
                             f"'joint_trajectory'; {self.config} has "
                             f"{learner_backend(self.config, self.overrides)!r}")
        if joint_trajectory:
            self.nodes = ((ARM_NODE,) if self.arm_config else ()) + JTC_NODES
            if self.overrides.pop('simulator', None):
                raise ValueError('a true-robot scenario needs our arm: with trial_backend '
                                 "'joint_trajectory' it applies to jtc_arm (up --arm jtc)")
        else:
            self.nodes = NODES
        arm = self.overrides.get('simulator', {})
        if self.arm_config:
            arm = self.overrides.setdefault(ARM_NODE, {})
            self._arm_defaults(arm)
        if set(arm) & set(SCENARIO_KEYS):
            self.overrides.setdefault('knowledge_store', {}).setdefault('goal_radius', 0.0)
        reads_sensor = not joint_trajectory or self._learner_value(
            'endpoint_source', 'joint_states') == 'endpoint_topic'
        if arm.get('endpoint_noise') and reads_sensor:
            self.overrides.setdefault('learner', {}).setdefault(
                'endpoint_noise', float(arm['endpoint_noise']))
        self.namespace = namespace
        self.log_dir = Path(log_dir) if log_dir else None
        self.processes = {}
        self.started = {}  # node -> time.monotonic() of its last start
        self.key = os.environ.get(KEY_VARIABLE) or new_key()
        self._overlay = None
        self._reasons = None  # directory of the children's configuration-error reasons

    def _learner_value(self, name, default):
        values = node_parameters(self.config, 'learner')
        values.update(self.overrides.get('learner', {}))
        return values.get(name, default)

    def _arm_defaults(self, arm):
        """use_sim_time for the store and the learner when the arm publishes /clock."""
        values = node_parameters(self.config, ARM_NODE)
        values.update(node_parameters(self.arm_config, ARM_NODE))
        values.update(arm)
        if float(values.get('real_time_factor', 1.0)) != 1.0:
            for node in JTC_NODES:
                self.overrides.setdefault(node, {}).setdefault('use_sim_time', True)

    def _write_overlay(self):
        # '/**/<node>': a bare node name would not match the node inside a namespace
        document = {f'/**/{node}': {'ros__parameters': values}
                    for node, values in self.overrides.items() if values}
        handle, path = tempfile.mkstemp(prefix='paramlearn-overlay-', suffix='.yaml')
        with os.fdopen(handle, 'w') as stream:
            yaml.safe_dump(document or {'/**': {'ros__parameters': {}}}, stream)
        return path

    def command(self, node):
        files = [self.config] + ([self.arm_config] if node == ARM_NODE else []) + [
            self._overlay]
        arguments = [sys.executable, '-m', f'{NODE_PACKAGE}.{node}_node', '--ros-args']
        for path in files:
            arguments += ['--params-file', path]
        if self.namespace:
            arguments += ['-r', f'__ns:={self.namespace}']
        return arguments

    def start(self, nodes=None):
        """Start ``nodes`` (default: the system's, :attr:`nodes`)."""
        nodes = self.nodes if nodes is None else nodes
        if self._overlay is None:
            self._overlay = self._write_overlay()
        if self._reasons is None:
            self._reasons = tempfile.mkdtemp(prefix='paramlearn-reasons-')
        environment = use_discovery_profile(dict(os.environ))
        environment.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        environment.update({KEY_VARIABLE: self.key, PARENT_VARIABLE: str(os.getpid())})
        try:
            for node in nodes:
                self.processes[node] = self._spawn(node, environment)
                self.started[node] = time.monotonic()
        except OSError:
            self.stop()  # no orphans when a later node cannot start
            raise
        return self

    def _spawn(self, node, environment):
        reason = self._reason_file(node)
        if reason.exists():
            reason.unlink()
        environment = dict(environment, **{REASON_VARIABLE: str(reason)})
        if self.log_dir is None:
            return subprocess.Popen(self.command(node), env=environment,
                                    preexec_fn=set_death_signal)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log_dir / f'{node}.log', 'ab') as output:  # the child keeps its copy
            return subprocess.Popen(self.command(node), env=environment, stdout=output,
                                    stderr=subprocess.STDOUT, preexec_fn=set_death_signal)

    def stop(self, nodes=None, timeout=10.0):
        """SIGINT, then SIGTERM and SIGKILL after ``timeout`` [s]."""
        chosen = [n for n in (nodes or list(self.processes)) if n in self.processes]
        for node in chosen:
            if self.processes[node].poll() is None:
                self.processes[node].send_signal(signal.SIGINT)
        for node in chosen:
            process = self.processes.pop(node)
            try:
                process.wait(timeout)
            except subprocess.TimeoutExpired:
                process.terminate()
                try:
                    process.wait(2.0)
                except subprocess.TimeoutExpired:
                    process.kill()
                    process.wait()
        if not self.processes and self._overlay:
            os.remove(self._overlay)
            self._overlay = None
        if not self.processes and self._reasons:
            shutil.rmtree(self._reasons, ignore_errors=True)
            self._reasons = None

    def refused_configuration(self):
        """{node: reason} for the nodes whose parameters (the params files' and the
        overrides') the nodes' own checks refuse, with the node's reason, found here in
        about a second before any node is started (a node takes seconds to import and
        refuse them on a loaded machine): every node's shared task parameters
        (:func:`build_setup`), the learner's (:func:`declare_learner`), the simulator's
        (:func:`declare_simulator`) and jtc_arm's (:func:`declare_arm`), each on a stand-in
        node answering the files' values. Empty when all are accepted. First the params
        files, as rcl parses them in each node's rclpy.init (:func:`_unparsable`). What is
        not checked here (a parameter's type, what needs the built true robot: a MuJoCo
        model, the arm's physics-step filter and friction checks) the nodes refuse at
        start-up."""
        from ..nodes.jtc_arm_node import declare_arm  # their imports only for up
        from ..nodes.learner_config import declare_learner
        from ..nodes.simulator_node import declare_simulator
        refused = {}
        files = [self.config] + ([self.arm_config] if self.arm_config else [])
        unparsable = _unparsable(files)
        if unparsable:
            return {'every node': unparsable}
        for node in self.nodes:
            values = node_parameters(self.config, node)
            if node == ARM_NODE:
                values.update(node_parameters(self.arm_config, node))
            values = _flat(values)
            values.update(self.overrides.get(node, {}))
            try:
                setup = build_setup({k: v for k, v in values.items() if k in TASK_PARAMETERS})
                if node == 'learner':
                    declare_learner(_Declared(values), setup.structure.dim)
                elif node == 'simulator':
                    declare_simulator(_Declared(values), setup.robot.nq)
                elif node == ARM_NODE:
                    declare_arm(_Declared(values), setup)
            except (ValueError, FileNotFoundError) as error:
                refused[node] = str(error)
        return refused

    def _reason_file(self, node):
        return Path(self._reasons) / f'{node}.reason'

    def configuration_error(self, node, code):
        """The reason ``node`` gave for refusing its configuration when it exited with
        ``code`` CONFIGURATION_EXIT (its own text; a fallback when it wrote none); None
        for any other exit."""
        if code != CONFIGURATION_EXIT:
            return None
        try:
            text = self._reason_file(node).read_text().strip()
        except OSError:
            text = ''
        return text or f'{node} refused its configuration (exit {code}); see its log'

    def kill(self, node):
        """SIGKILL one node (crash tests)."""
        process = self.processes.pop(node)
        process.kill()
        process.wait()

    def exited(self):
        return {n: p.returncode for n, p in self.processes.items() if p.poll() is not None}

    def supervise(self, stop_requested, log, watch=None, backoff=None):
        """Until ``stop_requested()``: restart every node that exits, after a delay of its
        :class:`Backoff` (logged with ``log``). When the learner died, ``watch`` (a
        :class:`GoalWatch`) ends the goals it held ``failed``. A node that exits with
        CONFIGURATION_EXIT (it refused its configuration before spinning) is not restarted:
        supervision ends and returns {node: its reason} (empty when stopped as asked)."""
        backoffs = {node: Backoff(**(backoff or {})) for node in self.processes}
        restarts = {}  # node -> monotonic time of its restart
        while not stop_requested():
            if watch is not None:
                watch.spin(0.1)
            else:
                time.sleep(0.1)
            now = time.monotonic()
            exited = self.exited()
            refused = {node: self.configuration_error(node, code)
                       for node, code in exited.items() if node not in restarts}
            refused = {node: reason for node, reason in refused.items() if reason}
            if refused:
                for node, reason in refused.items():
                    log(f'{node} refused its configuration: {reason}; not restarted')
                return refused
            for node, code in exited.items():
                if node in restarts:
                    continue
                ran = now - self.started[node]
                delay = backoffs.setdefault(node, Backoff(**(backoff or {}))).after_exit(ran)
                restarts[node] = now + delay
                log(f'{node} exited with {code} after {ran:.1f} s; restarting in {delay:g} s')
                if node == 'learner' and watch is not None:
                    for goal_id in watch.fail_all(f'the learner exited ({code}) during the '
                                                  'goal; it is being restarted'):
                        log(f'goal {goal_id} failed: the learner exited')
            for node, when in list(restarts.items()):
                if now >= when and not stop_requested():
                    del restarts[node]
                    self.processes.pop(node)
                    self.start([node])
                    log(f'{node} restarted (pid {self.processes[node].pid})')
        return {}

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def _unparsable(files):
    """rcl's reason for refusing the params ``files`` (what a node's rclpy.init says, with
    the same arguments), None when it parses them: a throwaway context, no DDS."""
    arguments = ['--ros-args']
    for path in files:
        arguments += ['--params-file', str(path)]
    context = Context()
    try:
        rclpy.init(args=arguments, context=context)
    except RuntimeError as error:  # rclpy's RCLError: the files refused
        return str(error)
    finally:
        rclpy.try_shutdown(context=context)
    return None


def _flat(values, prefix=''):
    """Nested parameter mappings of a params file flattened to dotted names, as rcl reads
    them (``gains: {joint1: {p: 1}}`` -> ``gains.joint1.p``)."""
    flat = {}
    for name, value in values.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f'{prefix}{name}.'))
        else:
            flat[f'{prefix}{name}'] = value
    return flat


class _Declared:
    """What the nodes' ``declare_*`` functions need of a node: ``declare_parameter``
    answering the params file's value (``values``) or the default, as rclpy does (types
    not checked), and ``get_parameter`` of one declared or a task parameter."""

    def __init__(self, values):
        self.values = values
        self.declared = {name: default for name, (default, _) in TASK_PARAMETERS.items()}

    def declare_parameter(self, name, default, descriptor=None):
        if isinstance(default, Parameter.Type):  # typed, no default: an empty list
            default = []
        self.declared[name] = default
        return self.get_parameter(name)

    def get_parameter(self, name):
        return types.SimpleNamespace(value=self.values.get(name, self.declared[name]))


# ------------------------------------------------------------- sub-commands
def _namespace(parser):
    parser.add_argument('--namespace', default='', help='ROS namespace of the system.')


def add_up_arguments(parser):
    parser.add_argument('--config', default='planar4.yaml', help='params file (config/*.yaml)')
    parser.add_argument('--database', help='SQLite file of the knowledge store')
    parser.add_argument('--scenario', help='true-robot scenario of config/scenarios.yaml (of '
                                           'the simulator, or of jtc_arm with --arm jtc)')
    parser.add_argument('--arm', choices=ARMS,
                        help="with a config whose learner has trial_backend joint_trajectory: "
                             "also start our jtc_arm (a simulated ros2_control arm behind a "
                             "joint_trajectory_controller); without it the store and the "
                             "learner drive the arm that runs")
    parser.add_argument('--arm-config',
                        help="jtc_arm's params file (default: <robot_name>_jtc_arm.yaml)")
    parser.add_argument('--log-dir', help='write node output to files here')
    _namespace(parser)


def _overrides(args):
    scenario = scenario_parameters(getattr(args, 'scenario', None))
    overrides = {ARM_NODE if getattr(args, 'arm', None) else 'simulator': scenario}
    if getattr(args, 'database', None):
        overrides['knowledge_store'] = {'database': str(Path(args.database).resolve())}
    return overrides


def _arm_config(args):
    """The jtc_arm params file of ``up`` (None without ``--arm``)."""
    if getattr(args, 'arm_config', None) and not getattr(args, 'arm', None):
        raise ValueError('--arm-config needs --arm jtc')
    if not getattr(args, 'arm', None):
        return None
    return args.arm_config or default_arm_config(args.config)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def run_up(args):
    """Start the nodes and supervise them until SIGINT, SIGTERM or SIGHUP, which stop them
    (within 5 s: SIGINT, then SIGTERM, then SIGKILL), or until a node refuses its
    configuration: then the others are stopped, the node's reason printed and the exit
    status is CONFIGURATION_EXIT. Parameters a node would refuse are found before any node
    starts where they can be (:meth:`System.refused_configuration`): the same reason, at
    once."""
    stopping = []
    previous = {number: signal.signal(number, lambda n, f: stopping.append(n))
                for number in STOP_SIGNALS}
    system = System(args.config, _overrides(args), args.namespace, args.log_dir,
                    arm_config=_arm_config(args))
    watch = None
    try:
        refused = system.refused_configuration()
        if refused:
            for node, reason in refused.items():
                print(f'paramlearn: {node} refused its configuration: {reason}; not started',
                      flush=True)
            print(f'paramlearn: the configuration {system.config} was refused by '
                  f'{", ".join(refused)}', file=sys.stderr, flush=True)
            return CONFIGURATION_EXIT
        system.start()
        pids = ', '.join(f'{n} (pid {p.pid})' for n, p in system.processes.items())
        print(f'paramlearn: started {pids} with {system.config}; Ctrl-C stops them',
              flush=True)
        watch = GoalWatch(args.namespace)
        refused = system.supervise(lambda: bool(stopping),
                                   lambda text: print(f'paramlearn: {text}', flush=True), watch)
        if refused:
            print(f'paramlearn: stopping: the configuration {system.config} was refused by '
                  f'{", ".join(refused)}', file=sys.stderr, flush=True)
            return CONFIGURATION_EXIT
        print(f'paramlearn: {signal.Signals(stopping[0]).name}: stopping', flush=True)
        return 0
    finally:
        system.stop(timeout=3.0)
        if watch is not None:
            watch.close()
        for number, handler in previous.items():
            signal.signal(number, handler)


# ------------------------------------------------------------------ demo


def add_demo_arguments(parser):
    parser.add_argument('--config', default='planar4.yaml')
    parser.add_argument('--out', default='out/demo', help='database, JSON and plots go here')
    parser.add_argument('--timeout', type=float, default=60.0, help='per goal [s]')


def run_demo(args):
    started = time.perf_counter()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    database = out / 'knowledge.db'
    for stale in out.glob('knowledge.db*'):
        stale.unlink()
    overrides = {'knowledge_store': {'database': str(database.resolve())}}
    print(f'[{time.perf_counter() - started:5.1f} s] starting the system ({args.config})',
          flush=True)
    results = []
    with System(args.config, overrides, log_dir=out / 'logs'), LearnerClient() as client:
        client.wait_for_system()
        print(f'[{time.perf_counter() - started:5.1f} s] system up', flush=True)
        interpolation = None
        for goal in TABLE2_GOALS + (NEW_GOAL,):
            if goal is NEW_GOAL:
                interpolation = _interpolation(client, args.config, goal)
                print(f'    {goal}: the store\'s weighted estimate reaches '
                      f'{interpolation["endpoint"]} before any trial '
                      f'(error {interpolation["error"]:.3f} m)', flush=True)

            def progress(status, goal=goal):
                print(f'    {goal}: {status["state"]:<10} trial {status["trials"]:>2}  '
                      f'error {status["endpoint_error"]:.2e} m  J_c {status["cost"]:.4f}',
                      flush=True)
            status = client.send_goal(goal, timeout=args.timeout, on_status=progress)
            results.append(status)
        success, message = client.call('knowledge_store/save')
        print(f'[{time.perf_counter() - started:5.1f} s] {message}', flush=True)
    _print_demo_table(results)
    (out / 'demo.json').write_text(json.dumps({'goals': results,
                                               'interpolation': interpolation}, indent=2))
    figures = _demo_figures(results, args.config, out)
    elapsed = time.perf_counter() - started
    print(f'wrote {out / "demo.json"} and {", ".join(str(f) for f in figures)}')
    print(f'demo finished in {elapsed:.1f} s')
    return 0 if all(r.get('state') == 'converged' for r in results) else 1


def _interpolation(client, config, goal):
    """Where the store's estimate for ``goal`` takes the arm on the model (§3.2.1)."""
    from ..nodes.ros_common import theta_labels
    from ..core.config import build_setup, node_parameters
    setup = build_setup(node_parameters(config, 'learner'))
    found = client.query(goal)
    if found is None:
        return None
    labels = theta_labels(setup.robot.joint_names, setup.structure)
    theta = np.array([found['theta'][label] for label in labels])
    endpoint = setup.problem(goal).endpoint(theta)
    return {'goal': goal, 'weighting': found['weighting'], 'neighbours': found['neighbours'],
            'endpoint': [round(float(v), 4) for v in endpoint],
            'error': float(np.linalg.norm(endpoint - goal))}


def _demo_figures(results, config, out):
    """Fig. 3 (final configurations) and u(t) of the learned motions, from the model."""
    from ..bench.plots import plot_accelerations, plot_configurations  # matplotlib when needed
    from ..core.config import build_setup, node_parameters
    setup = build_setup(node_parameters(config, 'learner'))
    learned = [r for r in results if r.get('state') == 'converged']
    if not learned:
        return []
    t = np.linspace(0.0, setup.structure.T, int(round(setup.structure.T / 1e-3)) + 1)
    panels, series = [], []
    for status in learned:
        problem = setup.problem(status['goal'])
        theta = np.asarray(status['theta'], dtype=float)
        label = f'{status["goal"]}: J_c {status["cost"]:.3f}'
        panels.append((label, status['goal'], [('learned', problem.final_joints(theta))]))
        series.append((str(status['goal']), setup.structure.acceleration(theta, t)))
    return [plot_configurations(setup.robot, setup.q0, panels, out / 'configurations.png'),
            plot_accelerations(t, series, setup.robot.joint_names, out / 'accelerations.png',
                               'learned feedforward u(t)')]


def _print_demo_table(results):
    print('\nTable 2, learned over ROS (paper: J_c published by Lunde & Balchen 1989)')
    print(f'{"goal":<14}{"state":<11}{"trials":>6}{"J_c":>10}{"paper":>8}{"error [m]":>12}'
          '  knowledge used (task ids)')
    for status in results:
        paper = PUBLISHED['paper_cost'].get(tuple(status['goal']))
        print(f'{str(status["goal"]):<14}{status["state"]:<11}{status.get("trials", 0):>6}'
              f'{status.get("cost", math.nan):>10.4f}'
              f'{"-" if paper is None else f"{paper:.2f}":>8}'
              f'{status.get("endpoint_error", math.nan):>12.2e}  {status.get("knowledge", [])}')
