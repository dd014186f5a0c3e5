"""The ``paramlearn`` command line: bring the system up, send goals, run benchmarks.

Sub-commands are implemented in their own modules, imported only when used:

- ``up``, ``demo`` — :mod:`.commands`; ``goal``, ``cancel``, ``query``, ``save``, ``load``,
  ``summary`` — :mod:`.client` (their arguments: :mod:`.client_arguments`, so that ``--help``
  is quick);
  ``view`` — :mod:`.view`
- ``bench paper``, ``bench ros``, ``bench compare``, ``bench goals``, ``bench robust``,
  ``bench arm``, ``bench compute``, ``bench view`` — :mod:`paramlearn_ros.bench.paper`,
  ``.ros``, ``.compare``, ``.goals``, ``.robust``, ``.arm``, ``.compute``, ``.view``
"""

import argparse
import importlib
import os
import sys

from ..nodes.dds_profile import use_discovery_profile

COMMANDS = {  # name: (module of run_<name>, module of add_<name>_arguments, help)
    'up': ('commands', 'commands',
           'Start knowledge_store, simulator and learner; Ctrl-C stops them.'),
    'goal': ('client', 'client_arguments',
             'Send a goal (learn_goal action); --wait prints trials and result.'),
    'cancel': ('client', 'client_arguments', 'Cancel a goal by its id (learner/cancel).'),
    'query': ('client', 'client_arguments', "Ask the knowledge store for a goal's first theta."),
    'save': ('client', 'client_arguments', 'Write a snapshot of the knowledge store to its file.'),
    'load': ('client', 'client_arguments', 'Reload the knowledge store from its file.'),
    'summary': ('client', 'client_arguments', 'Print what the knowledge store holds.'),
    'demo': ('commands', 'commands', "Run the whole system on the paper's example."),
    'view': ('view', 'view', 'A live 3-D view of the running system in the browser.'),
}
BENCHES = {  # name: (module of run and add_arguments, help)
    'paper': ('..bench.paper', "The paper's example with the paper's methods and ours."),
    'ros': ('..bench.ros', 'Trial round trip and knowledge-store query latency over ROS.'),
    'compare': ('..bench.compare', 'Baselines side by side: local pseudoinverse, paper, ours.'),
    'goals': ('..bench.goals', 'Goals from a CSV file through the full ROS system.'),
    'robust': ('..bench.robust', 'A robot unlike its model: ours, plain, paper per case.'),
    'arm': ('..bench.arm', 'Ours against plain on jtc_arm (a joint_trajectory_controller).'),
    'fleet': ('..bench.fleet', 'Robots sharing a PostgreSQL store: carry-over, outage.'),
    'compute': ('..bench.compute', "The learner's own compute per goal and trial, by phase."),
    'view': ('..bench.view', 'The view: page frame rate, draw latency, learner unchanged.'),
}


def _module(name):
    """A module of this package by name, or by a relative name (``..bench.paper``)."""
    return importlib.import_module(name if name.startswith('.') else f'.{name}', __package__)


def build_parser(argv=()):
    """The parser; only the chosen sub-command's module is imported for its arguments."""
    words = [w for w in argv if not w.startswith('-')]
    parser = argparse.ArgumentParser(prog='paramlearn', description=__doc__.splitlines()[0])
    commands = parser.add_subparsers(dest='command', required=True)
    for name, (module, arguments, help_text) in COMMANDS.items():
        sub = commands.add_parser(name, help=help_text, description=help_text)
        if words[:1] == [name]:
            getattr(_module(arguments), f'add_{name}_arguments')(sub)
        sub.set_defaults(handler=(module, f'run_{name}'))
    bench = commands.add_parser('bench', help='Benchmarks that measure and write JSON.')
    benches = bench.add_subparsers(dest='bench', required=True)
    for name, (module, help_text) in BENCHES.items():
        sub = benches.add_parser(name, help=help_text, description=help_text)
        if words[:2] == ['bench', name]:
            _module(module).add_arguments(sub)
        sub.set_defaults(handler=(module, 'run'))
    return parser


def main(argv=None):
    """Run a command; as the program (``argv`` None) a client command then ends the process
    at once (:func:`_exit_now`)."""
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    program = argv is None
    argv = sys.argv[1:] if program else list(argv)
    args = build_parser(argv).parse_args(argv)
    module, function = args.handler
    use_discovery_profile()  # before the first rclpy context of this process
    try:
        code = getattr(_module(module), function)(args) or 0
    except KeyboardInterrupt:
        code = 130
    except (ValueError, FileNotFoundError, RuntimeError) as error:
        print(f'paramlearn: error: {error}', file=sys.stderr)
        code = 2
    if program and module == 'client':
        _exit_now(code)
    return code


def _exit_now(code):
    """End the process without the interpreter's teardown: the client has closed its ROS
    context (its participant is gone and its peers told), and Fast DDS's static destructors
    would only sleep 100 ms more."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


if __name__ == '__main__':
    sys.exit(main())
