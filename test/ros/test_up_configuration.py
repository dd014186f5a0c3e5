"""``paramlearn up`` on a configuration error: the node that refused its configuration at
start-up is not restarted, ``up`` prints its reason and exits with CONFIGURATION_EXIT;
a node that exits otherwise is restarted as before.

The supervision tests run small Python programs in place of the nodes (no ROS: fast); one
test runs ``paramlearn up`` on planar4 with ``final_time: -1``."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
import yaml

from paramlearn_ros.cli.commands import System
from paramlearn_ros.core.config import config_path
from paramlearn_ros.nodes.supervision import CONFIGURATION_EXIT, REASON_VARIABLE
from ros_fixtures import ros_environment

OFFSET = 6  # ROS domain offset of this module (only the up test uses ROS)
UP_WITHIN_S = 20.0  # [s] bound here on a loaded 2-core machine (target 5 s, see bench faults)

# Stand-ins for the node programs: run_node's handling of the constructor's errors.
REFUSING = textwrap.dedent('''
    from paramlearn_ros.nodes.supervision import configuration_error
    configuration_error('LearnerNode: final time T must be positive and finite, got -1.0')
''')
CRASHING = 'import sys, time; time.sleep(0.3); sys.exit(1)'
RUNNING = 'import time; time.sleep(60)'


def _system(tmp_path, programs, monkeypatch):
    system = System('planar4.yaml', log_dir=tmp_path / 'logs')
    monkeypatch.setattr(system, 'command',
                        lambda node: [sys.executable, '-c', programs[node]])
    return system


def test_a_node_that_refuses_its_configuration_is_not_restarted(tmp_path, monkeypatch):
    programs = {'knowledge_store': RUNNING, 'simulator': RUNNING, 'learner': REFUSING}
    lines, started = [], time.monotonic()
    with _system(tmp_path, programs, monkeypatch) as system:
        refused = system.supervise(lambda: time.monotonic() - started > 30.0, lines.append)
        assert time.monotonic() - started < 15.0
    assert refused == {'learner': 'LearnerNode: final time T must be positive and finite, '
                                  'got -1.0'}
    assert not any('restart' in line and 'not restarted' not in line for line in lines), lines
    assert any('final time T must be positive' in line for line in lines)


def test_a_node_that_exits_otherwise_is_restarted(tmp_path, monkeypatch):
    programs = {'knowledge_store': RUNNING, 'simulator': CRASHING, 'learner': RUNNING}
    lines, started = [], time.monotonic()
    with _system(tmp_path, programs, monkeypatch) as system:
        refused = system.supervise(
            lambda: sum('simulator restarted' in line for line in lines) >= 2
            or time.monotonic() - started > 20.0, lines.append,
            backoff={'first': 0.1, 'longest': 0.2})
    assert refused == {}
    assert sum('simulator restarted' in line for line in lines) >= 2, lines
    assert any('simulator exited with 1' in line for line in lines)


@pytest.mark.ros
@pytest.mark.parametrize('error, code', [
    ('ValueError("final time T must be positive")', CONFIGURATION_EXIT),
    ('FileNotFoundError("no file robots/x.urdf")', CONFIGURATION_EXIT),
    ('KnowledgeError("k.db is not a paramlearn knowledge database")', CONFIGURATION_EXIT),
    ('StorageError("k.db cannot be opened: disk I/O error")', 1)])
def test_run_node_exits_with_the_configuration_status_only_for_a_refused_configuration(
        tmp_path, error, code):
    """A constructor's configuration error: CONFIGURATION_EXIT and the reason in the file;
    a storage fault at start-up: status 1 (restarted: it may pass)."""
    program = textwrap.dedent(f'''
        from paramlearn_ros.core.knowledge.persistence import StorageError
        from paramlearn_ros.core.knowledge.tasks import KnowledgeError
        from paramlearn_ros.nodes.ros_common import run_node

        class Node:
            def __init__(self):
                raise {error}

        run_node(Node)
    ''')
    reason = tmp_path / 'node.reason'
    with ros_environment(OFFSET):
        result = subprocess.run([sys.executable, '-c', program], capture_output=True,
                                text=True, timeout=60,
                                env={**_environment(), REASON_VARIABLE: str(reason)})
    assert result.returncode == code, result.stderr
    message = error.split('"')[1]
    assert message in result.stderr
    assert (reason.read_text() == f'Node: {message}') if code == CONFIGURATION_EXIT \
        else not reason.exists()


@pytest.mark.ros
@pytest.mark.parametrize('number', [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_while_a_node_starts_waits_until_it_is_made(tmp_path, number):
    """run_node holds SIGINT, SIGTERM and SIGHUP while the node is made (its DDS
    participant: one shut down while it is being created can leave a half-made
    shared-memory port that hangs the next participant): a signal sent then stops the node
    once it is made, cleanly (status 0)."""
    program = textwrap.dedent('''
        import signal, time
        from rclpy.node import Node as RosNode
        from paramlearn_ros.nodes.ros_common import run_node

        class Node(RosNode):
            def __init__(self):
                super().__init__('starting')
                held = signal.pthread_sigmask(signal.SIG_BLOCK, [])
                print('held', sorted(int(s) for s in held), flush=True)
                time.sleep(1.0)  # the signal comes now
                print('made', flush=True)

        run_node(Node)
        print('stopped', flush=True)
    ''')
    with ros_environment(OFFSET):
        process = subprocess.Popen([sys.executable, '-c', program], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, env=_environment())
        try:
            first = process.stdout.readline()
            if first.startswith('held'):
                process.send_signal(number)
            out, err = process.communicate(timeout=30)
        finally:
            process.kill()
    assert first.startswith('held'), (first, err)
    held = [int(s) for s in first.split(' ', 1)[1].strip(' []\n').split(',')]
    assert {int(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)} <= set(held)
    assert process.returncode == 0, err
    assert 'made' in out and out.index('made') < out.index('stopped'), (out, err)


def _environment():
    return dict(os.environ)


class _Quoting(yaml.SafeDumper):
    """Quotes every string: rcl's YAML reads a bare y as a boolean."""


_Quoting.add_representer(
    str, lambda dumper, text: dumper.represent_scalar('tag:yaml.org,2002:str', text, style="'"))


def _up(config, tmp_path):
    """``paramlearn up --config config`` to its end: (the result, its wall time [s])."""
    started = time.monotonic()
    with ros_environment(OFFSET):
        result = subprocess.run([sys.executable, '-m', 'paramlearn_ros.cli.main', 'up',
                                 '--config', str(config), '--log-dir', str(tmp_path / 'logs')],
                                capture_output=True, text=True, timeout=60)
    return result, time.monotonic() - started


def _unparsable(tmp_path):
    document = yaml.safe_load(config_path('planar4.yaml').read_text())
    document['/**/learner']['ros__parameters']['initial_theta'] = [1.0, 'one']  # mixed types
    config = tmp_path / 'unparsable.yaml'
    config.write_text(yaml.dump(document, Dumper=_Quoting))
    return config


@pytest.mark.ros
def test_run_node_exits_with_the_configuration_status_when_rcl_refuses_its_arguments(
        tmp_path):
    program = textwrap.dedent(f'''
        from paramlearn_ros.nodes.ros_common import run_node
        run_node(object, ['--ros-args', '--params-file', {str(_unparsable(tmp_path))!r}])
    ''')
    reason = tmp_path / 'node.reason'
    with ros_environment(OFFSET):
        result = subprocess.run([sys.executable, '-c', program], capture_output=True,
                                text=True, timeout=60,
                                env={**_environment(), REASON_VARIABLE: str(reason)})
    assert result.returncode == CONFIGURATION_EXIT, result.stderr
    assert "Couldn't parse params file" in reason.read_text()


@pytest.mark.ros
def test_up_stops_on_a_params_file_rcl_cannot_parse(tmp_path):
    result, took = _up(_unparsable(tmp_path), tmp_path)
    assert result.returncode == CONFIGURATION_EXIT, result.stdout + result.stderr
    assert took < UP_WITHIN_S
    assert "Couldn't parse params file" in result.stdout
    assert 'not started' in result.stdout and 'restarting' not in result.stdout


@pytest.mark.ros
def test_up_stops_on_a_configuration_error_with_the_nodes_reason(tmp_path):
    document = yaml.safe_load(config_path('planar4.yaml').read_text())
    document['/**']['ros__parameters']['final_time'] = -1.0
    config = tmp_path / 'bad.yaml'
    config.write_text(yaml.dump(document, Dumper=_Quoting))
    result, took = _up(config, tmp_path)
    assert result.returncode == CONFIGURATION_EXIT, result.stdout + result.stderr
    assert took < UP_WITHIN_S
    assert 'final time T must be positive and finite, got -1.0' in result.stdout
    assert 'not started' in result.stdout and 'restarting' not in result.stdout
    assert not (tmp_path / 'logs').exists()  # found before any node started


@pytest.mark.ros
def test_up_stops_on_a_learner_parameter_the_learner_refuses(tmp_path):
    document = yaml.safe_load(config_path('planar4.yaml').read_text())
    document['/**/learner']['ros__parameters']['trial_timeout'] = -1.0
    config = tmp_path / 'bad_learner.yaml'
    config.write_text(yaml.dump(document, Dumper=_Quoting))
    result, _ = _up(config, tmp_path)
    assert result.returncode == CONFIGURATION_EXIT, result.stdout + result.stderr
    assert "learner refused its configuration: parameters must be positive: " \
        "['trial_timeout']; not started" in result.stdout


def _bad(tmp_path, source, section, name, value):
    """The params file ``source`` with ``name: value`` in ``section``, written in
    ``tmp_path``."""
    document = yaml.safe_load(config_path(source).read_text())
    document[section]['ros__parameters'][name] = value
    path = tmp_path / f'bad_{name}.yaml'
    path.write_text(yaml.dump(document, Dumper=_Quoting))
    return path


@pytest.mark.parametrize('config, arm, section, name, value, node, reason', [
    ('planar4.yaml', None, '/**/simulator', 'step', -1.0, 'simulator',
     'need 0 < step <= 0.1 s'),
    ('planar4.yaml', None, '/**/simulator', 'velocity_filter', 1e4, 'simulator',
     None),  # below Nyquist only matters with a noisy encoder: accepted
    ('planar4.yaml', None, '/**/simulator', 'mass_scale', [1.0], 'simulator',
     'mass_scale'),
    ('planar4_jtc.yaml', 'planar4_jtc_arm.yaml', '/**/jtc_arm', 'physics_step', -1.0,
     'jtc_arm', 'physics_step must be in (0, 0.01] s, got -1.0'),
    ('planar4_jtc.yaml', 'planar4_jtc_arm.yaml', '/**/jtc_arm', 'command_interface',
     'velocity', 'jtc_arm', "command_interface must be one of ['position', 'effort']"),
    ('planar4_jtc.yaml', 'planar4_jtc_arm.yaml', '/**/jtc_arm', 'initial_positions',
     [9.0, 0.0, 0.0, 0.0], 'jtc_arm', 'initial_positions are outside the joint limits')])
def test_up_finds_the_simulators_and_jtc_arms_own_errors_before_starting_them(
        tmp_path, config, arm, section, name, value, node, reason):
    """The nodes' own checks (declare_simulator, declare_arm) on the params files' values,
    in up's process: the node's reason, no node started."""
    if arm:
        arm = _bad(tmp_path, arm, section, name, value)
    else:
        config = _bad(tmp_path, config, section, name, value)
    refused = System(config, arm_config=arm).refused_configuration()
    if reason is None:
        assert refused == {}
    else:
        assert list(refused) == [node] and reason in refused[node], refused


def test_up_accepts_every_shipped_configuration_and_scenario():
    """No false refusal: each config/*.yaml (with its jtc_arm file), and every scenario of
    config/scenarios.yaml on the simulator and on jtc_arm."""
    from paramlearn_ros.cli.commands import scenario_parameters
    from paramlearn_ros.core.sim.true_robot import load_scenarios
    for config, arm in (('planar4.yaml', None), ('panda.yaml', None), ('ur5.yaml', None),
                        ('planar4_jtc.yaml', 'planar4_jtc_arm.yaml'),
                        ('panda_jtc.yaml', 'panda_jtc_arm.yaml')):
        assert System(config, arm_config=arm).refused_configuration() == {}, config
    for scenario in load_scenarios():
        values = scenario_parameters(scenario)
        assert System('planar4.yaml', {'simulator': values}).refused_configuration() == {}
        assert System('planar4_jtc.yaml', {'jtc_arm': values},
                      arm_config='planar4_jtc_arm.yaml').refused_configuration() == {}


@pytest.mark.ros
def test_up_stops_on_a_jtc_arm_parameter_before_starting_a_node(tmp_path):
    arm = _bad(tmp_path, 'planar4_jtc_arm.yaml', '/**/jtc_arm', 'physics_step', -1.0)
    started = time.monotonic()
    with ros_environment(OFFSET):
        result = subprocess.run([sys.executable, '-m', 'paramlearn_ros.cli.main', 'up',
                                 '--config', 'planar4_jtc.yaml', '--arm', 'jtc',
                                 '--arm-config', str(arm), '--log-dir', str(tmp_path / 'logs')],
                                capture_output=True, text=True, timeout=60)
    took = time.monotonic() - started
    assert result.returncode == CONFIGURATION_EXIT, result.stdout + result.stderr
    assert took < UP_WITHIN_S
    assert ('jtc_arm refused its configuration: physics_step must be in (0, 0.01] s, got '
            '-1.0; not started') in result.stdout
    assert not (tmp_path / 'logs').exists()  # found before any node started
