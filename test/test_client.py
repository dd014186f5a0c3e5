"""The client side without a running system: what it imports and how the CLI parses."""

import subprocess
import sys

from paramlearn_ros.cli import main as cli


def test_client_commands_import_neither_pinocchio_nor_matplotlib():
    """``paramlearn goal | query | save | load | summary`` load only client.py's imports."""
    code = ('import sys\n'
            'from paramlearn_ros.cli import main as cli\n'
            "for name in ('goal', 'query', 'save', 'load', 'summary'):\n"
            '    cli.build_parser([name])\n'
            "heavy = [m for m in ('pinocchio', 'matplotlib', 'scipy') if m in sys.modules]\n"
            'print(heavy)\n')
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == '[]'


def test_goal_command_parses_point_frame_and_waiting():
    args = cli.build_parser(['goal']).parse_args(
        ['goal', '1.7', '1.6', '--frame', 'base_link', '--wait', '--timeout', '30',
         '--namespace', '/arm1'])
    assert args.handler == ('client', 'run_goal')
    assert (args.coordinates, args.frame, args.wait, args.timeout, args.namespace) == (
        [1.7, 1.6], 'base_link', True, 30.0, '/arm1')
    query = cli.build_parser(['query']).parse_args(['query', '1.0', '2.0'])
    assert query.handler == ('client', 'run_query') and query.frame == ''
