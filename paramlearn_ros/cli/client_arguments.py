"""Arguments of the client commands (goal, cancel, query, save, load, summary), apart from
:mod:`.client` so that ``paramlearn goal --help`` imports no ROS module."""


def _namespace(parser):
    parser.add_argument('--namespace', default='', help='ROS namespace of the system.')


def _goal_point(parser):
    parser.add_argument('coordinates', nargs='+', type=float, metavar='X',
                        help='goal coordinates along the task axes [m]')
    parser.add_argument('--frame', default='', help='goal frame_id (empty: the base frame)')


def add_goal_arguments(parser):
    _goal_point(parser)
    parser.add_argument('--wait', action='store_true',
                        help='print each trial as it ends (trial, phase, error, cost), then '
                             'the result')
    parser.add_argument('--json', action='store_true',
                        help='print JSON: a line per trial, then the result')
    parser.add_argument('--timeout', type=float, default=120.0, help='wait at most [s]')
    _namespace(parser)


def add_cancel_arguments(parser):
    parser.add_argument('goal_id', help="the goal's id in learner/status (a topic goal's "
                                        "stamp, an action goal's UUID in hex)")
    parser.add_argument('--timeout', type=float, default=5.0)
    _namespace(parser)


def add_query_arguments(parser):
    _goal_point(parser)
    parser.add_argument('--timeout', type=float, default=5.0)
    _namespace(parser)


def add_service_arguments(parser):
    """save, load and summary: a std_srvs/Trigger of the store."""
    parser.add_argument('--timeout', type=float, default=10.0)
    _namespace(parser)


add_save_arguments = add_load_arguments = add_summary_arguments = add_service_arguments
