"""``paramlearn view``: the browser page of the running system (:mod:`..nodes.view_node`).

Its arguments are here apart from the node so that ``paramlearn view --help`` imports no
ROS module."""


def add_view_arguments(parser):
    parser.add_argument('--port', type=int, default=8080, help='TCP port of the page')
    parser.add_argument('--host', default='127.0.0.1',
                        help='address to serve on (default: this machine only)')
    parser.add_argument('--namespace', default='', help='ROS namespace of the system.')


def run_view(args):
    """Serve the page until Ctrl-C (the view node in this process)."""
    from ..nodes.view_node import ViewNode
    from ..nodes.ros_common import run_node
    ros_args = ['--ros-args', '-p', f'port:={args.port}', '-p', f'host:={args.host}']
    if args.namespace:
        ros_args += ['-r', f'__ns:={args.namespace}']
    print(f'paramlearn: the view is on http://{args.host}:{args.port}; Ctrl-C stops it',
          flush=True)
    run_node(ViewNode, ['paramlearn-view'] + ros_args)
    return 0
