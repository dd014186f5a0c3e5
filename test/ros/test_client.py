"""The client side without a running system: what it imports and how the CLI parses."""

import os
import subprocess
import sys

import pytest

from paramlearn_ros.cli import main as cli
from paramlearn_ros.nodes.dds_profile import PROFILE, PROFILE_VARIABLES, use_discovery_profile
from ros_fixtures import domain_id

pytestmark = pytest.mark.ros


def _modules_loaded(code):
    result = subprocess.run([sys.executable, '-c', code + 'print(sorted(set(names) & set('
                             'sys.modules)))\n'], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    return result.stdout.strip()


def test_client_commands_import_neither_pinocchio_nor_matplotlib():
    """``paramlearn goal | query | save | load | summary`` load only client.py's imports, and
    parsing their arguments (``--help``) loads no ROS module at all."""
    parse = ('import sys\n'
             'from paramlearn_ros.cli import main as cli\n'
             "for name in ('goal', 'query', 'save', 'load', 'summary'):\n"
             '    cli.build_parser([name])\n'
             "names = ('pinocchio', 'matplotlib', 'scipy', 'numpy', 'rclpy')\n")
    assert _modules_loaded(parse) == '[]'
    run = ('import sys\n'
           'from paramlearn_ros.cli import client\n'
           "names = ('pinocchio', 'matplotlib', 'scipy', 'yaml', 'paramlearn_ros.core')\n")
    assert _modules_loaded(run) == "['yaml']"  # yaml: rclpy.parameter's own import


def test_discovery_profile_is_used_unless_the_user_names_one(tmp_path):
    own = tmp_path / 'mine.xml'
    for variable in PROFILE_VARIABLES:
        assert use_discovery_profile({variable: str(own)}) == {variable: str(own)}
    assert use_discovery_profile({}) == {PROFILE_VARIABLES[0]: str(PROFILE)}


def test_fast_dds_loads_the_discovery_profile_without_errors(tmp_path):
    """A node created with the profile: Fast DDS parses it (its XML parser logs errors and
    falls back to the defaults)."""
    code = ('import rclpy\n'
            'rclpy.init()\n'
            "rclpy.create_node('profile_check').destroy_node()\n"
            'rclpy.shutdown()\n')
    environment = use_discovery_profile({k: v for k, v in os.environ.items()
                                         if k not in PROFILE_VARIABLES})
    environment['ROS_DOMAIN_ID'] = str(domain_id(3))
    broken = tmp_path / 'broken.xml'
    broken.write_text(PROFILE.read_text().replace('</profiles>', ''))
    logs = []
    for path in (PROFILE, broken):
        result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                                timeout=60, env=dict(environment, **{
                                    PROFILE_VARIABLES[0]: str(path)}))
        assert result.returncode == 0, result.stderr
        logs.append(result.stdout + result.stderr)
    # the XML parser's errors, not others (a shared-memory port still locked by another
    # process on the machine logs RTPS_TRANSPORT_SHM errors and changes nothing here)
    assert 'XMLPARSER' not in logs[0] and 'XML' not in logs[0], logs[0]
    assert 'XMLPARSER' in logs[1]  # what the check of the profile would see


def test_goal_command_parses_point_frame_and_waiting():
    args = cli.build_parser(['goal']).parse_args(
        ['goal', '1.7', '1.6', '--frame', 'base_link', '--wait', '--timeout', '30',
         '--namespace', '/arm1'])
    assert args.handler == ('client', 'run_goal')
    assert (args.coordinates, args.frame, args.wait, args.timeout, args.namespace) == (
        [1.7, 1.6], 'base_link', True, 30.0, '/arm1')
    query = cli.build_parser(['query']).parse_args(['query', '1.0', '2.0'])
    assert query.handler == ('client', 'run_query') and query.frame == ''


def test_the_empty_ports_a_killed_participant_left_are_removed_before_a_run(tmp_path):
    """conftest.remove_stale_ports: an empty Fast DDS port older than STALE_PORT_S and
    open nowhere goes; one being made (fresh), one in use (open here), a sized one and a
    port's lock file stay."""
    from conftest import STALE_PORT_S, remove_stale_ports
    now, old = 1e9, 1e9 - 2 * STALE_PORT_S
    files = {name: tmp_path / name for name in (
        'fastrtps_port7001', 'fastrtps_port7003', 'fastrtps_port7005', 'fastrtps_port7007',
        'fastrtps_port7001_el')}
    for name, path in files.items():
        path.write_bytes(b'x' * 8 if name == 'fastrtps_port7005' else b'')
        os.utime(path, (now if name == 'fastrtps_port7003' else old,) * 2)
    with open(files['fastrtps_port7007'], 'rb'):
        remove_stale_ports(now, str(tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        'fastrtps_port7001_el', 'fastrtps_port7003', 'fastrtps_port7005', 'fastrtps_port7007']
