"""control_msgs as a Jazzy joint trajectory controller's peers see it.

The RIHS01 type hashes of the imported control_msgs -- on its DDS endpoints, from a node's
``~/get_type_description`` service and in its installed type descriptions -- against those of
the complete upstream Jazzy package built with the same rosidl wheels
(test/data/control_msgs_jazzy_hashes.json, written by control_msgs/reference_hashes.py);
messages that round-trip through serialization, a topic, a service and the action; and the
Makefile, which never builds ours over a sourced control_msgs.
"""

import json
import os
import pathlib
import subprocess
import threading
import time

import pytest
import rclpy
from builtin_interfaces.msg import Duration, Time
from control_msgs.action import FollowJointTrajectory
from control_msgs.msg import (JointComponentTolerance, JointTolerance,
                              JointTrajectoryControllerState)
from control_msgs.srv import QueryTrajectoryState
from geometry_msgs.msg import Quaternion, Transform, Twist, Vector3
from rclpy.action import ActionClient, ActionServer
from rclpy.context import Context
from rclpy.executors import MultiThreadedExecutor
from rclpy.qos import qos_profile_services_default
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.service_introspection import ServiceIntrospectionState
from std_msgs.msg import Header
from trajectory_msgs.msg import (JointTrajectory, JointTrajectoryPoint,
                                 MultiDOFJointTrajectory, MultiDOFJointTrajectoryPoint)
from type_description_interfaces.srv import GetTypeDescription

from ros_fixtures import domain_id, ros_environment, wait_for

REPO = pathlib.Path(__file__).resolve().parents[2]
REFERENCE = json.loads((REPO / 'test' / 'data' / 'control_msgs_jazzy_hashes.json').read_text())
# The hashes a real Jazzy joint_trajectory_controller (control_msgs 5.8.0) shows for its
# follow_joint_trajectory action and its controller_state (issue 17): an independent check
# of the reference build.
JAZZY_JTC_HASHES = {
    'control_msgs/action/FollowJointTrajectory':
        'RIHS01_738ebcb7a2d7cfa42f9f1001cc99ce3a4383d1cfe508015d9be8485e4b1c66f6',
    'control_msgs/msg/JointTrajectoryControllerState':
        'RIHS01_51d8dd89cc624cbe9daaeeb4d80d6de9b86168ffdc3be41fefc0953e3c26e480',
}
# The interfaces the joint trajectory controller uses, by their class.
INTERFACES = {
    'control_msgs/action/FollowJointTrajectory': FollowJointTrajectory,
    'control_msgs/msg/JointTolerance': JointTolerance,
    'control_msgs/msg/JointComponentTolerance': JointComponentTolerance,
    'control_msgs/msg/JointTrajectoryControllerState': JointTrajectoryControllerState,
    'control_msgs/srv/QueryTrajectoryState': QueryTrajectoryState,
}
# The types these interfaces put on DDS (a message's topic; a service's request, reply and
# introspection event; an action's goal and result services and its feedback topic).
WIRE_TYPES = {
    'control_msgs/msg/JointTolerance',
    'control_msgs/msg/JointComponentTolerance',
    'control_msgs/msg/JointTrajectoryControllerState',
    'control_msgs/srv/QueryTrajectoryState_Request',
    'control_msgs/srv/QueryTrajectoryState_Response',
    'control_msgs/srv/QueryTrajectoryState_Event',
    'control_msgs/action/FollowJointTrajectory_SendGoal_Request',
    'control_msgs/action/FollowJointTrajectory_SendGoal_Response',
    'control_msgs/action/FollowJointTrajectory_GetResult_Request',
    'control_msgs/action/FollowJointTrajectory_GetResult_Response',
    'control_msgs/action/FollowJointTrajectory_FeedbackMessage',
}
# The types rosidl generates for a service and for an action, as suffixes of its name.
SERVICE_PARTS = ('', '_Request', '_Response', '_Event')
ACTION_PARTS = ('', '_Goal', '_Result', '_Feedback', '_FeedbackMessage',
                *(f'_{service}{part}' for service in ('SendGoal', 'GetResult')
                  for part in SERVICE_PARTS))
OFFSET = 5  # this module's ROS domain offset, shared with test_ros_configurations
TIMEOUT = 10.0  # [s] for every wait on the graph, a future or a message
RESEND_S = 2.0  # [s] a request unanswered this long is sent again (below)
ANSWER_TIMEOUT = 30.0  # [s] for an answer to a request sent again and again


def answered(send):
    """The first done of the futures of ``send()``, called again every RESEND_S until one
    is done; None after ANSWER_TIMEOUT. A service's discovery can be asymmetric on a loaded
    machine: the client's wait_for_service holds while the server's side has not yet
    matched the client's request writer or its response reader, and DDS drops the request
    or the answer (ros2/rmw_fastrtps#418); these tests are of the types on the wire, so a
    request lost so is sent again."""
    futures = []
    deadline = time.monotonic() + ANSWER_TIMEOUT
    while time.monotonic() < deadline:
        futures.append(send())
        if wait_for(lambda: any(f.done() for f in futures), RESEND_S):
            return next(f for f in futures if f.done())
    return None


def reference_hash(type_name):
    """The reference build's RIHS01 string of ``type_name``."""
    assert type_name in REFERENCE['type_hashes'], f'{type_name} not in the reference'
    return REFERENCE['type_hashes'][type_name]


def ros_type_name(dds_type_name):
    """'control_msgs::msg::dds_::JointTolerance_' -> 'control_msgs/msg/JointTolerance'."""
    return dds_type_name.replace('::dds_::', '::').removesuffix('_').replace('::', '/')


def interface_parts():
    """Every type of INTERFACES: each message, each service and action with its parts."""
    parts = {'srv': SERVICE_PARTS, 'action': ACTION_PARTS, 'msg': ('',)}
    return {name + part for name in INTERFACES for part in parts[name.split('/')[1]]}


def imported_share():
    """share/control_msgs of the prefix whose control_msgs Python imports."""
    import control_msgs
    # <prefix>/lib/pythonX.Y/site-packages/control_msgs/__init__.py
    return pathlib.Path(control_msgs.__file__).resolve().parents[4] / 'share' / 'control_msgs'


# -- the reference data -------------------------------------------------------------------

def test_the_reference_is_the_jazzy_release_our_package_builds():
    assert REFERENCE['repository'] == 'https://github.com/ros-controls/control_msgs'
    assert REFERENCE['branch'] == 'jazzy'
    assert REFERENCE['release_tag'] == REFERENCE['version']
    assert len(REFERENCE['commit']) == 40
    ours = (REPO / 'control_msgs' / 'package.xml').read_text()
    assert f'<version>{REFERENCE["version"]}</version>' in ours
    assert REFERENCE['commit'] in ours


def test_the_reference_gives_the_hashes_of_a_real_jazzy_controller():
    for type_name, type_hash in JAZZY_JTC_HASHES.items():
        assert reference_hash(type_name) == type_hash


# -- the imported control_msgs against the reference ---------------------------------------

def test_the_installed_type_descriptions_have_the_reference_hashes():
    share = imported_share()
    installed = {}
    for description in share.glob('*/*.json'):
        for entry in json.loads(description.read_text())['type_hashes']:
            installed[entry['type_name']] = entry['hash_string']
    assert WIRE_TYPES <= interface_parts() <= set(installed), share
    control_msgs_types = {name for name in installed if name.startswith('control_msgs/')}
    assert interface_parts() <= control_msgs_types
    for type_name in control_msgs_types:
        assert installed[type_name] == reference_hash(type_name), type_name


@pytest.fixture(scope='module')
def ros():
    """A server node with every interface on the wire, a client node, an executor thread."""
    with ros_environment(OFFSET):
        context = Context()
        rclpy.init(context=context, domain_id=domain_id(OFFSET))
        executor = MultiThreadedExecutor(num_threads=3, context=context)
        server = rclpy.create_node('control_msgs_server', context=context)
        client = rclpy.create_node('control_msgs_client', context=context)
        received = {'goals': [], 'queries': []}
        feedback = feedback_message()

        def execute(goal_handle):
            received['goals'].append(goal_handle.request)
            wait_for(lambda: server.count_subscribers('follow_joint_trajectory/_action/feedback')
                     > 0, TIMEOUT)
            goal_handle.publish_feedback(feedback)
            goal_handle.abort()
            return FollowJointTrajectory.Result(
                error_code=FollowJointTrajectory.Result.GOAL_TOLERANCE_VIOLATED,
                error_string='j2 goal position error 0.2 > 0.01')

        def query(request, response):
            received['queries'].append(request)
            response.success = True
            response.message = 'sampled'
            response.name = ['j1', 'j2']
            response.position = [0.5, -0.25]
            response.velocity = [0.0, 0.125]
            response.acceleration = [1.0, -1.0]
            return response

        action_server = ActionServer(server, FollowJointTrajectory, 'follow_joint_trajectory',
                                     execute)
        service = server.create_service(QueryTrajectoryState, 'query_state', query)
        service.configure_introspection(server.get_clock(), qos_profile_services_default,
                                        ServiceIntrospectionState.METADATA)
        publishers = {message_type: server.create_publisher(message_type, topic, 10)
                      for message_type, topic in [
                          (JointTrajectoryControllerState, 'controller_state'),
                          (JointTolerance, 'tolerance'),
                          (JointComponentTolerance, 'component_tolerance')]}
        for node in (server, client):
            executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        try:
            yield {'server': server, 'client': client, 'publishers': publishers,
                   'received': received, 'feedback': feedback}
        finally:
            executor.shutdown()
            spinner.join(timeout=5.0)
            action_server.destroy()
            for node in (server, client):
                node.destroy_node()
            rclpy.try_shutdown(context=context)


def wire_hashes(node):
    """{ROS type name: {RIHS01 string}} of the control_msgs endpoints in ``node``'s graph."""
    hashes = {}
    for topic, types in node.get_topic_names_and_types(no_demangle=True):
        if not any(t.startswith('control_msgs::') for t in types):
            continue
        endpoints = (node.get_publishers_info_by_topic(topic, no_mangle=True)
                     + node.get_subscriptions_info_by_topic(topic, no_mangle=True))
        for endpoint in endpoints:
            hashes.setdefault(ros_type_name(endpoint.topic_type), set()).add(
                str(endpoint.topic_type_hash))
    return hashes


@pytest.mark.ros
def test_the_types_on_dds_have_the_reference_hashes(ros):
    client = ros['client']
    assert wait_for(lambda: WIRE_TYPES <= set(wire_hashes(client)), TIMEOUT), \
        WIRE_TYPES - set(wire_hashes(client))
    for type_name, hashes in wire_hashes(client).items():
        assert hashes == {reference_hash(type_name)}, type_name


@pytest.mark.ros
def test_the_type_description_service_knows_the_reference_hashes(ros):
    """A peer asks the node for each interface by name and reference hash: the node uses
    exactly that type; asked with one digit changed, it has no such type."""
    client = ros['client']
    service = client.create_client(GetTypeDescription, '/control_msgs_server/get_type_description')
    try:
        assert service.wait_for_service(timeout_sec=TIMEOUT)

        def ask(type_name, type_hash):
            future = answered(lambda: service.call_async(GetTypeDescription.Request(
                type_name=type_name, type_hash=type_hash, include_type_sources=False)))
            assert future is not None
            return future.result()

        for type_name in INTERFACES:
            type_hash = reference_hash(type_name)
            answer = ask(type_name, type_hash)
            assert answer.successful, (type_name, answer.failure_reason)
            assert answer.type_description.type_description.type_name == type_name
            altered = type_hash[:-1] + ('0' if type_hash[-1] != '0' else '1')
            assert not ask(type_name, altered).successful, type_name
    finally:
        client.destroy_client(service)


# -- messages round-trip -------------------------------------------------------------------

def point(positions, velocities, accelerations, seconds):
    """A JointTrajectoryPoint at ``seconds`` [s] from the start."""
    return JointTrajectoryPoint(
        positions=positions, velocities=velocities, accelerations=accelerations,
        time_from_start=Duration(sec=int(seconds), nanosec=int(round(seconds % 1 * 1e9))))


def multi_dof_point(x, seconds):
    """A MultiDOFJointTrajectoryPoint of one joint at x [m], turning about z."""
    return MultiDOFJointTrajectoryPoint(
        transforms=[Transform(translation=Vector3(x=x, y=0.5, z=0.0),
                              rotation=Quaternion(x=0.0, y=0.0, z=0.6, w=0.8))],
        velocities=[Twist(linear=Vector3(x=0.1), angular=Vector3(z=-0.2))],
        time_from_start=Duration(sec=int(seconds), nanosec=int(round(seconds % 1 * 1e9))))


def goal():
    """A FollowJointTrajectory goal with every field set, tolerances included."""
    return FollowJointTrajectory.Goal(
        trajectory=JointTrajectory(
            header=Header(frame_id='base'), joint_names=['j1', 'j2'],
            points=[point([0.0, 0.1], [0.2, 0.3], [0.4, 0.5], 0.01),
                    point([0.5, -0.25], [0.0, 0.0], [0.0, 0.0], 1.5)]),
        multi_dof_trajectory=MultiDOFJointTrajectory(
            joint_names=['base_joint'], points=[multi_dof_point(0.25, 1.0)]),
        path_tolerance=[JointTolerance(name='j1', position=0.1, velocity=-1.0,
                                       acceleration=0.0)],
        component_path_tolerance=[JointComponentTolerance(
            joint_name='base_joint', component=JointComponentTolerance.TRANSLATION,
            position=0.05, velocity=0.5, acceleration=-1.0)],
        goal_tolerance=[JointTolerance(name='j1', position=0.01, velocity=0.02),
                        JointTolerance(name='j2', position=0.01, velocity=0.02)],
        component_goal_tolerance=[JointComponentTolerance(
            joint_name='base_joint', component=JointComponentTolerance.ROTATION,
            position=0.02)],
        goal_time_tolerance=Duration(sec=0, nanosec=500_000_000))


def controller_state():
    """A JointTrajectoryControllerState with every field set."""
    return JointTrajectoryControllerState(
        header=Header(stamp=Time(sec=12, nanosec=345), frame_id='base'),
        joint_names=['j1', 'j2'],
        reference=point([0.5, -0.25], [0.1, 0.2], [0.0, 1.0], 0.5),
        feedback=point([0.49, -0.24], [0.09, 0.21], [], 0.5),
        error=point([0.01, -0.01], [0.01, -0.01], [], 0.5),
        output=point([], [], [], 0.5),
        multi_dof_joint_names=['base_joint'],
        multi_dof_reference=multi_dof_point(0.25, 0.5),
        multi_dof_feedback=multi_dof_point(0.24, 0.5),
        multi_dof_error=multi_dof_point(0.01, 0.5),
        multi_dof_output=multi_dof_point(0.0, 0.5),
        speed_scaling_factor=0.75)


def feedback_message():
    """A FollowJointTrajectory feedback with every field set."""
    state = controller_state()
    return FollowJointTrajectory.Feedback(
        header=state.header, joint_names=state.joint_names, desired=state.reference,
        actual=state.feedback, error=state.error,
        multi_dof_joint_names=state.multi_dof_joint_names,
        multi_dof_desired=state.multi_dof_reference, multi_dof_actual=state.multi_dof_feedback,
        multi_dof_error=state.multi_dof_error)


def test_messages_round_trip_through_serialization():
    for message in (goal(), controller_state(), feedback_message(),
                    QueryTrajectoryState.Request(time=Time(sec=3, nanosec=7))):
        copy = deserialize_message(serialize_message(message), type(message))
        assert copy == message
    changed = goal()
    changed.goal_tolerance[1].position = 0.02
    assert deserialize_message(serialize_message(changed), FollowJointTrajectory.Goal) != goal()


@pytest.mark.ros
def test_the_controller_state_round_trips_on_a_topic(ros):
    received = []
    subscription = ros['client'].create_subscription(
        JointTrajectoryControllerState, '/controller_state', received.append, 10)
    publisher = ros['publishers'][JointTrajectoryControllerState]
    try:
        assert wait_for(lambda: publisher.get_subscription_count() > 0, TIMEOUT)
        publisher.publish(controller_state())
        assert wait_for(lambda: received, TIMEOUT)
        assert received[0] == controller_state()
        assert received[0].speed_scaling_factor == 0.75
    finally:
        ros['client'].destroy_subscription(subscription)


@pytest.mark.ros
def test_a_query_round_trips_through_the_service(ros):
    service = ros['client'].create_client(QueryTrajectoryState, '/query_state')
    try:
        assert service.wait_for_service(timeout_sec=TIMEOUT)
        request = QueryTrajectoryState.Request(time=Time(sec=3, nanosec=7))
        future = answered(lambda: service.call_async(request))
        assert future is not None
        assert ros['received']['queries'][-1] == request
        response = future.result()
        assert (response.success, response.message, list(response.name)) == \
            (True, 'sampled', ['j1', 'j2'])
        assert list(response.velocity) == [0.0, 0.125]
    finally:
        ros['client'].destroy_client(service)


@pytest.mark.ros
def test_a_goal_with_tolerances_round_trips_through_the_action(ros):
    """The server receives the goal as sent; its feedback and result reach the client."""
    client = ActionClient(ros['client'], FollowJointTrajectory, '/follow_joint_trajectory')
    feedbacks = []
    try:
        assert client.wait_for_server(timeout_sec=TIMEOUT)
        sent = goal()
        future = answered(lambda: client.send_goal_async(sent,
                                                         feedback_callback=feedbacks.append))
        assert future is not None
        handle = future.result()
        assert handle.accepted
        result_future = answered(handle.get_result_async)
        assert result_future is not None
        assert ros['received']['goals'][-1] == sent
        assert ros['received']['goals'][-1].component_goal_tolerance[0].component == \
            JointComponentTolerance.ROTATION
        outcome = result_future.result()
        assert outcome.status == 6  # action_msgs/GoalStatus STATUS_ABORTED
        assert outcome.result.error_code == FollowJointTrajectory.Result.GOAL_TOLERANCE_VIOLATED
        assert outcome.result.error_string == 'j2 goal position error 0.2 > 0.01'
        assert wait_for(lambda: feedbacks, TIMEOUT)
        assert feedbacks[0].feedback == ros['feedback']
    finally:
        client.destroy()


# -- the Makefile never builds ours over a sourced control_msgs -----------------------------

def make_dry_run(ament_prefix_path):
    """``make -n control_msgs`` (print the commands, run none) with AMENT_PREFIX_PATH."""
    environment = dict(os.environ, AMENT_PREFIX_PATH=ament_prefix_path)
    result = subprocess.run(['make', '--no-print-directory', '-n', '-C', str(REPO),
                             'control_msgs'], env=environment, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_the_makefile_skips_ours_where_a_sourced_prefix_has_control_msgs(tmp_path):
    sourced = tmp_path / 'opt_ros_jazzy'
    (sourced / 'share' / 'control_msgs').mkdir(parents=True)
    empty = tmp_path / 'other'
    (empty / 'share').mkdir(parents=True)
    commands = make_dry_run(f'{empty}:{sourced}')
    assert 'ours is not built' in commands and str(sourced) in commands
    assert 'cmake' not in commands


@pytest.mark.parametrize('prefixes', ['', 'venv', 'other'])
def test_the_makefile_builds_ours_where_no_other_prefix_has_control_msgs(tmp_path, prefixes):
    other = tmp_path / 'other'
    (other / 'share').mkdir(parents=True)
    venv = REPO / '.venv'  # the Makefile's prefix, which may hold ours already
    path = {'': '', 'venv': f'{venv}:{venv}/', 'other': f'{other}:{venv}'}[prefixes]
    commands = make_dry_run(path)
    assert 'ours is not built' not in commands
    assert 'cmake -S control_msgs' in commands and 'cmake --install build/control_msgs' in commands
