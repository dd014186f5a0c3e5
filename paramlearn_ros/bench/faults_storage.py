"""``paramlearn bench ros --parts faults``, the storage and configuration stages: a full and
a read-only file system under the store, a configuration error, silent publishers on the
reply topics, a huge store request and a simulator that does not sign its statuses.

- **storage** — ``paramlearn up`` with its database on a small ext4 file system this bench
  makes in a file and mounts by a loop device (root only; skipped otherwise): a goal stored;
  the file system filled (a filler file until ENOSPC): the next goal's task refused with
  the store's reason, ``save`` and ``load`` answered, the store the process it was (0
  crashes, 0 restarts); the filler removed: the next goal stored. Then the database and its
  WAL made read-only (``chattr +i``, which binds root too) and writable again the same way.
  Then ``up`` again with the file system mounted read only: the store starts, the goal's
  task is refused, and after a remount read-write the next is stored. Unmounted (the loop
  device detached) at the end.
- **bad_config** — ``paramlearn up`` on a configuration with ``final_time: -1``, one with
  the learner's ``trial_timeout: -1``, one with the simulator's ``step: -1``, ``up --arm
  jtc`` with jtc_arm's ``physics_step: -1`` (each refused by up before any node starts), and
  one that rcl cannot parse (a list of mixed types): how long until up exits, its status,
  whether it printed the reason and restarted nothing.
- **silent** — on the default system, for each reply topic in turn a silent default-QoS
  (volatile) publisher from the bench's node, then one on all four at once: each goal's
  state and wall time against a goal without.
- **big_request** — a StoreTask of 1e6 theta names and values: the time until the store's
  refusal (client's call to its answer, serialization included) and the reason.
- **unsigned** — a learner with ``PARAMLEARN_TRIAL_KEY`` and a simulator without: the time
  until the goal fails and its reason, against the learner's ``trial_timeout``.

Times in s. Registered in :mod:`.faults` by :func:`extend`.
"""

import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PointStamped
from paramlearn_interfaces.srv import StoreTask
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from ..cli.client import LearnerClient
from ..cli.commands import System
from ..core.config import build_setup, config_path, node_parameters
from ..nodes.dds_profile import use_discovery_profile
from .standalone import extended, finish, judged
from ..nodes.supervision import CONFIGURATION_EXIT, PARENT_VARIABLE, set_death_signal
from ..nodes.trial_auth import KEY_VARIABLE

IMAGE_BYTES = 16 * 2 ** 20  # [bytes] the store's file system: room for its database and WAL
# beside ext4's own 1 MiB journal (mkfs.ext4's smallest)
FILL_CHUNK = 2 ** 16  # [bytes] written at a time until the file system is full
CONFIG_EXIT_WITHIN = 5.0  # [s] target: up exits on a configuration error
BIG_REQUEST = 1_000_000  # theta names and values of the huge store request
BIG_REQUEST_WITHIN = 2.0  # [s] target: refused (client serialization and transport of
# 36 MB included; parsing the million names took 5 s of the store's time before)
UNSIGNED_WITHIN = 2.0  # [s] target: a goal fails once the first unsigned status arrives
GOALS = ([1.9, 1.2], [1.8, 1.1], [1.7, 1.0], [1.6, 1.1], [1.5, 1.2], [1.4, 1.3])
REPLY_TOPICS = {'endpoint': PointStamped, 'trial_state': JointState,
                'trial_record': JointTrajectory, 'simulator/status': DiagnosticArray}


def _base():
    """:mod:`.faults` (imported when used: it imports this module to register it)."""
    from . import faults
    return faults


# ------------------------------------------------------------------ storage
def _run(*command):
    subprocess.run(command, check=True, capture_output=True, timeout=60)


def _mount(image, point):
    """A fresh ext4 file system of IMAGE_BYTES in the file ``image``, mounted at ``point``
    by a loop device (detached when unmounted)."""
    with open(image, 'wb') as stream:
        stream.truncate(IMAGE_BYTES)
    _run('mkfs.ext4', '-q', '-F', str(image))
    _run('mount', '-o', 'loop', str(image), str(point))


def _immutable(files, on):
    """``chattr +i`` (``on``) or ``-i`` on the existing ``files``."""
    _run('chattr', '+i' if on else '-i', *[str(f) for f in files if Path(f).exists()])


def _fill(point):
    """Write a filler file in ``point`` until the file system is full; its path."""
    filler = Path(point) / 'filler'
    with open(filler, 'wb') as stream:
        try:
            while True:
                stream.write(b'\0' * FILL_CHUNK)
                stream.flush()
        except OSError:
            pass
    return filler


def _goal(watch, goal):
    """A goal's state, stored and why not (the reason from 'not stored' on)."""
    status = watch.client.send_goal(goal, timeout=_base().GOAL_TIMEOUT)
    reason = str(status.get('reason', ''))
    return {'goal': goal, 'state': status.get('state'), 'stored': str(status.get('stored')),
            'reason': reason[reason.find('not stored'):] if 'not stored' in reason else ''}


def _fault(watch, up, fault, clear, goals):
    """One storage fault: ``fault()``, a goal, save and load, ``clear()``, a goal."""
    fault()
    during = _goal(watch, goals[0])
    saved, loaded = watch.client.save(), watch.client.load()
    store_alive = up.alive().get('knowledge_store')
    clear()
    after = _goal(watch, goals[1])
    return {'goal_during': during, 'save': {'success': saved[0], 'message': saved[1]},
            'load': {'success': loaded[0], 'message': loaded[1]},
            'store_alive_during': store_alive, 'goal_after': after}


def storage(config, work, log_dir):
    """The full and read-only file system under the store (root only)."""
    if os.geteuid() != 0:
        return {'skipped': 'needs root to mount a file system'}
    point = Path(tempfile.mkdtemp(prefix='full-', dir=work))
    image = Path(work) / 'storage.ext4'
    _mount(image, point)
    database = point / 'knowledge.db'
    files = [database, Path(f'{database}-wal')]
    report = {'file_system_bytes': IMAGE_BYTES}
    try:
        up = _base().Up(config_path(config), database, Path(log_dir) / 'storage')
        try:
            watch = _base().Watch('bench_faults_storage')
            try:
                watch.client.wait_for_system(timeout=60.0)
                report['goal_before'] = _goal(watch, GOALS[0])
                filler = []

                def full():  # the WAL folded in and truncated first: the next write needs
                    watch.client.save()  # new blocks (SQLite reuses a WAL's own space)
                    filler.append(_fill(point))
                report['full'] = _fault(watch, up, full, lambda: filler[0].unlink(),
                                        GOALS[1:3])
                report['read_only'] = _fault(watch, up, lambda: _immutable(files, True),
                                             lambda: _immutable(files, False), GOALS[3:5])
                report['restarts'] = sorted(up.restarted)
                report['same_processes'] = up.pids == up.first_pids
                report['nodes_alive'] = up.alive()
            finally:
                watch.close()
        finally:
            report['stop_s'] = up.stop()
        report['read_only_at_start'] = _read_only_at_start(config, point, database, log_dir)
    finally:
        subprocess.run(['chattr', '-i', *map(str, files)], capture_output=True, timeout=30)
        subprocess.run(['umount', str(point)], capture_output=True, timeout=60)
        point.rmdir()
        image.unlink()
    return report


def _read_only_at_start(config, point, database, log_dir):
    """``paramlearn up`` on the database while its file system is mounted read only, then
    remounted read-write: the store starts (queries answered), refuses the goal's task,
    stores the next once writable; never restarted."""
    _run('mount', '-o', 'remount,ro', str(point))
    remounted = False
    try:
        up = _base().Up(config_path(config), database, Path(log_dir) / 'storage_read_only')
        try:
            watch = _base().Watch('bench_faults_read_only')
            try:
                watch.client.wait_for_system(timeout=60.0)
                during = _goal(watch, GOALS[0])
                _run('mount', '-o', 'remount,rw', str(point))
                remounted = True
                after = _goal(watch, GOALS[5])
                return {'goal_during': during, 'goal_after': after,
                        'restarts': sorted(up.restarted),
                        'same_processes': up.pids == up.first_pids}
            finally:
                watch.close()
        finally:
            up.stop()
    finally:
        if not remounted:
            subprocess.run(['mount', '-o', 'remount,rw', str(point)], capture_output=True,
                           timeout=60)


# --------------------------------------------------------------- bad config
class _Quoting(yaml.SafeDumper):
    """Quotes every string: rcl's YAML reads a bare y as a boolean."""


_Quoting.add_representer(
    str, lambda dumper, text: dumper.represent_scalar('tag:yaml.org,2002:str', text, style="'"))


BAD_CONFIGS = {  # case: (section, parameter, value)
    'final_time': ('/**', 'final_time', -1.0),  # a task parameter: refused by up itself
    'learner_trial_timeout': ('/**/learner', 'trial_timeout', -1.0),  # likewise
    'simulator_step': ('/**/simulator', 'step', -1.0),  # the simulator's own: likewise
    # jtc_arm's own, in <robot>_jtc_arm.yaml with up --arm jtc on <robot>_jtc.yaml: likewise
    'jtc_arm_physics_step': ('/**/jtc_arm', 'physics_step', -1.0),
    'unparsable': ('/**/learner', 'initial_theta', [1.0, 'one'])}  # by the nodes' rcl


def bad_configs(config, work, log_dir):
    """:func:`bad_config` of each of BAD_CONFIGS."""
    return {case: bad_config(config, work, log_dir, case, *change)
            for case, change in BAD_CONFIGS.items()}


def bad_config(config, work, log_dir, case, section, name, value):
    """``paramlearn up`` on ``config`` with ``name: value`` in ``section`` (a jtc_arm
    section: ``up --arm jtc`` on the robot's ``_jtc`` configuration, the value in its
    jtc_arm file)."""
    arm = section.endswith('/jtc_arm')
    if arm:
        robot = node_parameters(config, 'learner').get('robot_name', 'planar4')
        config, arm_file = f'{robot}_jtc.yaml', f'{robot}_jtc_arm.yaml'
    document = yaml.safe_load(config_path(arm_file if arm else config).read_text())
    document.setdefault(section, {}).setdefault('ros__parameters', {})[name] = value
    path = Path(work) / f'bad_{case}.yaml'
    path.write_text(yaml.dump(document, Dumper=_Quoting))
    files = (['--config', config, '--arm', 'jtc', '--arm-config', str(path)] if arm
             else ['--config', str(path)])
    started = time.monotonic()
    result = subprocess.run(
        [sys.executable, '-m', f'{_base().CLI_PACKAGE}.main', 'up', *files,
         '--log-dir', str(Path(log_dir) / f'bad_{case}')],
        capture_output=True, text=True, timeout=120)
    took = time.monotonic() - started
    output = result.stdout + result.stderr
    reason = re.search(r'refused its configuration: (.*); not (?:re)?started', output)
    return {'exit_s': took, 'returncode': result.returncode,
            'reason': reason.group(1) if reason else None,
            'restarted': 'restarting' in output, 'output_tail': output[-600:]}


# ------------------------------------------------ silent publishers, big request
def silent_and_big(config, work, log_dir):
    """Silent default-QoS publishers on each reply topic (then all), a huge store request."""
    database = Path(work) / 'faults_silent.db'
    report = {}
    up = _base().Up(config_path(config), database, Path(log_dir) / 'silent')
    try:
        watch = _base().Watch('bench_faults_silent')
        try:
            watch.client.wait_for_system(timeout=60.0)
            report['silent'] = _silent(watch)
            report['big_request'] = _big_request(watch, build_setup(
                node_parameters(config, 'learner')))
            report['same_processes'] = up.pids == up.first_pids
        finally:
            watch.close()
    finally:
        report['stop_s'] = up.stop()
    return report


def _silent(watch):
    node = watch.client.node
    rows = [dict(_timed_goal(watch.client, GOALS[0]), topic='none')]
    for k, topics in enumerate([[t] for t in REPLY_TOPICS] + [list(REPLY_TOPICS)]):
        publishers = [node.create_publisher(REPLY_TOPICS[t], t, 10) for t in topics]
        try:
            names = [node.resolve_topic_name(t) for t in topics]
            watch.spin_until(lambda: all(any(e.node_name == node.get_name() for e in
                                             node.get_publishers_info_by_topic(n))
                                         for n in names), _base().REPLY_TIMEOUT)
            rows.append(dict(_timed_goal(watch.client, GOALS[1 + k % (len(GOALS) - 1)]),
                             topic=','.join(topics)))
        finally:
            for publisher in publishers:
                node.destroy_publisher(publisher)
    return rows


def _timed_goal(client, goal):
    started = time.monotonic()
    status = client.send_goal(goal, timeout=_base().GOAL_TIMEOUT)
    return {'state': status.get('state'), 'trials': status.get('trials'),
            'wall_s': time.monotonic() - started, 'reason': str(status.get('reason', ''))}


def _big_request(watch, setup):
    request = StoreTask.Request(
        knowledge_key=setup.knowledge_key, goal=[1.0] * len(setup.robot.task_axes),
        theta_names=[f'{setup.robot.joint_names[k % setup.robot.nq]}/'
                     f'{setup.structure.family}/{k}' for k in range(BIG_REQUEST)],
        theta=[0.0] * BIG_REQUEST, q0=list(setup.q0), qd0=list(setup.qd0),
        final_time=float(setup.structure.T))
    watch.spin_until(watch.store_client.service_is_ready, _base().REPLY_TIMEOUT)
    started = time.monotonic()
    response = watch.call(watch.store_client, request, timeout=60.0)
    took = time.monotonic() - started
    return {'names': BIG_REQUEST, 'refused_s': took,
            'refused': response is not None and not response.stored,
            'reason': response.reason if response is not None else 'no answer'}


# ------------------------------------------------------------------ unsigned
def unsigned(config, work, log_dir, namespace='/unsigned'):
    """A learner with the system's key, a simulator started without it."""
    database = Path(work) / 'faults_unsigned.db'
    system = System(config, {'knowledge_store': {'database': str(database)}}, namespace,
                    Path(log_dir) / 'unsigned')
    trial_timeout = float(node_parameters(config, 'learner').get('trial_timeout', 0.0))
    report = {'trial_timeout_s': trial_timeout}
    try:
        system.start(['knowledge_store', 'learner'])
        environment = use_discovery_profile(dict(os.environ))
        environment.pop(KEY_VARIABLE, None)
        environment.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
        environment[PARENT_VARIABLE] = str(os.getpid())
        with open(Path(log_dir) / 'unsigned' / 'simulator.log', 'ab') as output:
            system.processes['simulator'] = subprocess.Popen(
                system.command('simulator'), env=environment, stdout=output,
                stderr=subprocess.STDOUT, preexec_fn=set_death_signal)
        with LearnerClient(namespace, name='bench_faults_unsigned') as client:
            client.wait_for_system(timeout=60.0)
            report.update(_timed_goal(client, GOALS[0]))
    finally:
        system.stop(timeout=5.0)
    return report


# ----------------------------------------------------------------------- run
def run(config, work, log_dir):
    """The five stages; the report (dict)."""
    work = Path(work)
    return {'storage': storage(config, work, log_dir),
            'bad_config': bad_configs(config, work, log_dir),
            **silent_and_big(config, work, log_dir),
            'unsigned': unsigned(config, work, log_dir)}


def targets(report):
    """{name: (measured, target, met)} of these stages."""
    checks = {}
    s = report.get('storage', {})
    if 'full' in s:
        checks['storage_store_restarts'] = (len(s['restarts']), 0, not s['restarts']
                                            and s['same_processes'])
        r = s.get('read_only_at_start')
        if r:
            checks['storage_read_only_at_start'] = (
                f'{r["goal_during"]["stored"]}, then {r["goal_after"]["stored"]}; '
                f'{len(r["restarts"])} restarts', 'False, then True; 0 restarts',
                r['goal_during']['stored'] == 'False' and 'read only' in
                r['goal_during']['reason'] and r['goal_after']['stored'] == 'True'
                and not r['restarts'] and r['same_processes'])
        for fault in ('full', 'read_only'):
            f = s[fault]
            during, after = f['goal_during'], f['goal_after']
            checks[f'storage_{fault}_refused_with_reason'] = (
                during['reason'].rsplit(': ', 1)[-1], 'not stored: storage unavailable: ...',
                during['stored'] == 'False' and 'storage unavailable' in during['reason'])
            checks[f'storage_{fault}_save_load_answered'] = (
                f'{f["save"]["success"]}/{f["load"]["success"]}', 'answered',
                bool(f['save']['message']) and bool(f['load']['message']))
            checks[f'storage_{fault}_next_goal_stored'] = (after['stored'], 'True',
                                                           after['stored'] == 'True')
    for case, b in report.get('bad_config', {}).items():
        checks[f'bad_config_{case}_up_exit_s'] = (b['exit_s'], CONFIG_EXIT_WITHIN,
                                                  b['exit_s'] <= CONFIG_EXIT_WITHIN
                                                  and b['returncode'] == CONFIGURATION_EXIT
                                                  and bool(b['reason'])
                                                  and not b['restarted'])
    for row in report.get('silent', []):
        checks[f'silent_{row["topic"]}_goal'] = (row['state'], 'converged',
                                                 row['state'] == 'converged')
    big = report.get('big_request')
    if big:
        checks['big_request_refused_s'] = (big['refused_s'], BIG_REQUEST_WITHIN,
                                           big['refused'] and big['refused_s']
                                           <= BIG_REQUEST_WITHIN)
    u = report.get('unsigned')
    if u:
        checks['unsigned_goal_failed_s'] = (u.get('wall_s'), UNSIGNED_WITHIN,
                                            u.get('state') == 'failed'
                                            and 'unsigned' in u.get('reason', '')
                                            and u.get('wall_s', 1e9) <= UNSIGNED_WITHIN)
    return checks


def print_summary(report):
    s = report.get('storage', {})
    if 'skipped' in s:
        print(f'faults, storage: skipped ({s["skipped"]})')
    elif s:
        for fault in ('full', 'read_only'):
            f = s[fault]
            print(f'faults, storage {fault}: goal {f["goal_during"]["state"]} stored '
                  f'{f["goal_during"]["stored"]} "{f["goal_during"]["reason"][:90]}"; save '
                  f'"{f["save"]["message"][:60]}", load "{f["load"]["message"][:60]}"; '
                  f'after: stored {f["goal_after"]["stored"]}')
        print(f'faults, storage: restarts {s["restarts"]}, same processes '
              f'{s["same_processes"]}')
        r = s.get('read_only_at_start')
        if r:
            print(f'faults, storage read only at start: goal {r["goal_during"]["state"]} '
                  f'stored {r["goal_during"]["stored"]} "{r["goal_during"]["reason"][-90:]}"; '
                  f'remounted rw: stored {r["goal_after"]["stored"]}; restarts '
                  f'{r["restarts"]}')
    for case, b in report.get('bad_config', {}).items():
        print(f'faults, bad config {case}: up exited {b["returncode"]} after '
              f'{b["exit_s"]:.2f} s (target {CONFIG_EXIT_WITHIN:g}); reason "{b["reason"]}"; '
              f'restarted {b["restarted"]}')
    for row in report.get('silent', []):
        print(f'faults, silent publisher on {row["topic"]}: goal {row["state"]} in '
              f'{row["trials"]} trials, {row["wall_s"]:.2f} s')
    big = report.get('big_request')
    if big:
        print(f'faults, store request of {big["names"]} names: refused after '
              f'{big["refused_s"]:.2f} s (target {BIG_REQUEST_WITHIN:g}) "{big["reason"]}"')
    u = report.get('unsigned')
    if u:
        print(f'faults, unsigned simulator/status: goal {u.get("state")} after '
              f'{u.get("wall_s", float("nan")):.2f} s (target {UNSIGNED_WITHIN:g}, '
              f'trial_timeout {u["trial_timeout_s"]:g}) "{u.get("reason", "")[:100]}"')


def extend(faults, targets_of, print_summary_of):
    """The three entry points of :mod:`.faults` (``faults``, ``targets``,
    ``print_summary``) with these stages added: the report's ``storage_config`` part."""
    return extended((faults, targets_of, print_summary_of), 'storage_config',
                    (run, targets, print_summary))


def main(argv=None):
    """Run these stages alone: ``python -m paramlearn_ros.bench.faults_storage [config]
    [report.json]``."""
    argv = sys.argv[1:] if argv is None else argv
    config = argv[0] if argv else 'planar4.yaml'
    with tempfile.TemporaryDirectory(prefix='paramlearn-faults-storage-') as work:
        report = run(config, work, Path(work) / 'logs')
        report = judged(report, targets)
    return finish(report, argv[1] if len(argv) > 1 else None, print_summary)


if __name__ == '__main__':
    sys.exit(main())
