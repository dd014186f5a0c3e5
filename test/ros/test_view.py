"""``paramlearn view`` and ``learner/markers`` against the system started as a user does.

``paramlearn up`` (the ``severe`` true robot: a goal takes more than one trial) and
``paramlearn view`` run as child processes; a client sends a goal on the action and
records what the system published. Then headless Chromium (Debian's ``chromium``; every
host but 127.0.0.1 resolves to nothing) opens the page and takes screenshots of it in real
time, until the scene and the panel are drawn, and the test looks for the robot's and the
goal's colours where the arm and the goal must be drawn, and counts the learning curve's
points. The screenshot is kept as ``docs/view.png`` when
``PARAMLEARN_VIEW_SCREENSHOT`` names a file.
"""

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from matplotlib.colors import rgb_to_hsv
from geometry_msgs.msg import PointStamped
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.task import Future
from trajectory_msgs.msg import JointTrajectory
from visualization_msgs.msg import Marker, MarkerArray

from core_fixtures import paper_setup, planar_fk
from paramlearn_ros.bench.browser import HEIGHT, WIDTH, Browser
from paramlearn_ros.bench.processes import free_port
from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.core.config import resolve_urdf
from paramlearn_ros.nodes import view_node
from paramlearn_ros.nodes.view_node import ViewNode
from paramlearn_ros.nodes.markers import COLORS, MARKERS_QOS
from paramlearn_ros.nodes.ros_common import TRIAL_REPLY_QOS
from paramlearn_ros.view.scene import (CURVE_COLORS, FOV, ROBOT_RGB, initial_camera,
                                       project)
from ros_fixtures import ros_environment

pytestmark = [pytest.mark.ros, pytest.mark.slow]

OFFSET = 1  # this module's ROS domain offset
GOAL = [2.0, 1.5]
GOAL_TIMEOUT = 90.0
REACH = 4.0  # [m] planar4: four links of 1 m (config/urdf/planar4.urdf)
PAGE_TIMEOUT = 120.0  # [s] the page has drawn its scene and filled its panel (swiftshader
# renders slowly on a shared 2-core machine)
SHOT_INTERVAL_S = 1.0  # [s] between screenshots while the page is not yet complete
NEAR = 12  # [px] colours are looked for this close to where a thing must be
HUE_TOLERANCE = 20.0  # [deg] robot (orange), goal (green) and paths (blue, magenta) differ more
FADED_PIXELS = 2000  # fewer saturated pixels left of the panel: the scene is still fading in
LATENCY_BOUND_S = 0.5  # [s] a trial drawn this soon after its report (target 0.2 s; the
# bound leaves room for a loaded shared machine)
PANEL_LEFT = 860  # [px] the floating panel (and its learning curve) is right of this


def _start(arguments, log):
    return subprocess.Popen([sys.executable, '-m', 'paramlearn_ros.cli.main'] + arguments,
                            stdout=log, stderr=subprocess.STDOUT)


def _stop(process):
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.wait(15.0)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


class Recorder:
    """A client that keeps learner/markers, trial_record and endpoint, in order."""

    def __init__(self):
        self.client = LearnerClient(name='test_view_probe')
        node = self.client.node
        self.markers, self.records, self.endpoints = [], [], []
        node.create_subscription(MarkerArray, 'learner/markers', self.markers.append,
                                 MARKERS_QOS)
        node.create_subscription(JointTrajectory, 'trial_record', self.records.append,
                                 TRIAL_REPLY_QOS)
        node.create_subscription(PointStamped, 'endpoint', self.endpoints.append,
                                 TRIAL_REPLY_QOS)


@pytest.fixture(scope='module')
def learned(tmp_path_factory):
    """The system and the view up, one goal learned: (recorder, result, statuses, port,
    logs)."""
    files = tmp_path_factory.mktemp('view')
    port = free_port()
    with ros_environment(OFFSET), open(files / 'up.log', 'wb') as up_log, \
            open(files / 'view.log', 'wb') as view_log:
        up = _start(['up', '--scenario', 'severe', '--database', str(files / 'k.db')], up_log)
        view = _start(['view', '--port', str(port)], view_log)
        recorder = Recorder()
        try:
            recorder.client.wait_for_system(timeout=60.0)
            assert recorder.client.learn(GOAL)
            result = recorder.client.wait(GOAL_TIMEOUT)
            statuses = [s for s in recorder.client.statuses
                        if s.get('goal_id') == recorder.client.goal_id]
            assert recorder.client.spin_until(
                lambda: len(recorder.markers) >= result['trials'], 10.0)
            yield recorder, result, statuses, port, files
        finally:
            recorder.client.close()
            _stop(view)
            _stop(up)


def test_markers_per_trial(learned):
    """One MarkerArray per trial: the goal, the tolerance sphere, the planned tip path of
    the trial's theta on the model, the measured path of its trial_record, the endpoint."""
    recorder, result, statuses, _, _ = learned
    setup = paper_setup()
    trials = [s for s in statuses if s['state'] in ('learning', 'optimizing')]
    assert result['state'] == 'converged' and result['trials'] >= 2
    assert len(recorder.markers) == len(trials) == result['trials']
    problem = setup.problem(np.array(GOAL))
    start = planar_fk(setup.q0)
    for number, (array, status) in enumerate(zip(recorder.markers, trials), start=1):
        by_kind = {(m.ns, m.id): m for m in array.markers if m.action == Marker.ADD}
        assert (array.markers[0].action == Marker.DELETEALL) == (number == 1)
        assert set(by_kind) == {('goal', 0), ('tolerance', 0), ('planned', number),
                                ('measured', number), ('endpoint', number)}
        assert all(m.header.frame_id == 'base_link' for m in array.markers)
        goal = by_kind[('goal', 0)].pose.position
        np.testing.assert_allclose([goal.x, goal.y, goal.z], GOAL + [0.0])
        assert by_kind[('tolerance', 0)].scale.x == pytest.approx(2e-4)  # 2 x tolerance
        planned = np.array([[p.x, p.y] for p in by_kind[('planned', number)].points])
        np.testing.assert_allclose(planned[0], start, atol=1e-9)
        np.testing.assert_allclose(planned[-1], problem.endpoint(np.array(status['theta'])),
                                   atol=1e-6)
        record = recorder.records[-len(trials) + number - 1]
        measured = np.array([[p.x, p.y] for p in by_kind[('measured', number)].points])
        assert len(measured) == len(record.points)
        for k in (0, len(measured) // 2, -1):
            np.testing.assert_allclose(measured[k], planar_fk(record.points[k].positions),
                                       atol=1e-9)
        endpoint = by_kind[('endpoint', number)].pose.position
        reported = recorder.endpoints[-len(trials) + number - 1].point
        np.testing.assert_allclose([endpoint.x, endpoint.y], [reported.x, reported.y],
                                   atol=1e-12)
        assert np.linalg.norm([endpoint.x - GOAL[0], endpoint.y - GOAL[1]]) == \
            pytest.approx(status['endpoint_error'], rel=1e-6)
        for (kind, _), marker in by_kind.items():
            colour = marker.color
            np.testing.assert_allclose([colour.r, colour.g, colour.b, colour.a], COLORS[kind],
                                       atol=1e-6)


def _hue(rgb):
    """Hue [deg] of 0..255 RGB."""
    return 360.0 * float(rgb_to_hsv(np.array(rgb, float) / 255.0)[0])


def _near(image, pixel, rgb, radius=NEAR):
    """Pixels within ``radius`` of ``pixel`` of the hue of ``rgb`` (within HUE_TOLERANCE;
    saturated, not dark), as a count: the scene's lights change a colour's brightness and
    saturation, not its hue."""
    u, v = (int(round(c)) for c in pixel)
    patch = image[max(v - radius, 0):v + radius + 1, max(u - radius, 0):u + radius + 1]
    hsv = rgb_to_hsv(patch / 255.0)
    difference = np.abs((360.0 * hsv[..., 0] - _hue(rgb) + 180.0) % 360.0 - 180.0)
    return int(np.sum((difference <= HUE_TOLERANCE) & (hsv[..., 1] >= 0.25) &
                      (hsv[..., 2] >= 0.3)))


def _saturated(image):
    """Pixels of saturated colour, as a count."""
    return int(np.sum(rgb_to_hsv(image / 255.0)[..., 1] >= 0.25))


def _blobs(mask):
    """Connected regions (4-neighbour) of a boolean image, as a count."""
    seen = np.zeros_like(mask)
    count = 0
    for v, u in zip(*np.nonzero(mask)):
        if seen[v, u]:
            continue
        count += 1
        stack = [(v, u)]
        seen[v, u] = True
        while stack:
            y, x = stack.pop()
            for dy, dx in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                ny, nx = y + dy, x + dx
                if 0 <= ny < mask.shape[0] and 0 <= nx < mask.shape[1] and \
                        mask[ny, nx] and not seen[ny, nx]:
                    seen[ny, nx] = True
                    stack.append((ny, nx))
    return count


def _css_rgb(text):
    return [int(v) for v in text[text.index('(') + 1:text.index(')')].split(',')[:3]]


def _points(image, series):
    """The points of ``series`` (a key of CURVE_COLORS) drawn on the panel, as a count."""
    colour = np.array(_css_rgb(CURVE_COLORS[series]))
    return _blobs(np.all(np.abs(image[:, PANEL_LEFT:] - colour) <= 40, axis=-1))


def _complete(image, trials):
    """The scene has faded in and both charts of the learning curve have ``trials`` points."""
    return _saturated(image[:, :PANEL_LEFT]) > FADED_PIXELS and \
        all(_points(image, series) == trials for series in ('error', 'cost'))


def _complete_page(url, path, trials, log_path):
    """A screenshot of ``url`` once the page is complete (see :func:`_complete`) or, at
    PAGE_TIMEOUT, the last one, kept at ``path``; and the page's console messages (its
    errors, for a failure's message). The page is shot in real time: it fades its scene in
    once connected and fills its panel as the view's messages arrive."""
    from PIL import Image
    with open(log_path, 'wb') as log:
        browser = Browser(url, log, flags=('--enable-logging=stderr', '--v=0'))
        try:
            browser.resize(WIDTH, HEIGHT)
            deadline = time.monotonic() + PAGE_TIMEOUT
            while True:
                path.write_bytes(browser.screenshot())
                image = np.asarray(Image.open(path).convert('RGB')).astype(int)
                assert image.shape == (HEIGHT, WIDTH, 3)
                if _complete(image, trials) or time.monotonic() > deadline:
                    break
                time.sleep(SHOT_INTERVAL_S)
        finally:
            browser.close()
    console = [line for line in log_path.read_text(errors='replace').splitlines()
               if 'CONSOLE' in line]
    return image, console


def test_view_draws_robot_goal_and_learning_curve(learned):
    """The page shows the arm in its last measured pose, the goal, and one point per trial
    on the learning curve (error and J_c)."""
    recorder, result, _, port, files = learned
    time.sleep(1.5)  # the last trial's motion (T = 1 s) plays to its end
    path = files / 'view.png'
    image, console = _complete_page(f'http://127.0.0.1:{port}/', path, result['trials'],
                                    files / 'chromium.log')
    keep = os.environ.get('PARAMLEARN_VIEW_SCREENSHOT')
    if keep:
        shutil.copy(path, keep)
    camera = initial_camera(REACH, planar=True)
    goal_px = project(GOAL + [0.0], camera, WIDTH, HEIGHT, FOV)
    goal_rgb = [int(round(255 * c)) for c in COLORS['goal'][:3]]
    assert _near(image, goal_px, goal_rgb, radius=6) >= 20, 'no goal drawn at the goal'
    q = np.asarray(recorder.records[-1].points[-1].positions)
    joints = [np.zeros(2)] + [planar_fk(q[:k + 1]) for k in range(len(q))]
    for k in range(len(q)):  # the middle of every link is drawn in the robot's colour
        middle = np.append((joints[k] + joints[k + 1]) / 2.0, 0.0)
        assert _near(image, project(middle, camera, WIDTH, HEIGHT, FOV), ROBOT_RGB) >= 10, \
            f'link {k + 1} is not drawn where the last pose puts it'
    elsewhere = project([-3.0, -3.5, 0.0], camera, WIDTH, HEIGHT, FOV)  # nothing there
    assert _near(image, elsewhere, ROBOT_RGB) == 0
    assert _near(image, elsewhere, goal_rgb) == 0
    drawn = re.findall(r'trial (\d+) drawn ([0-9.]+) ms after', (files / 'view.log').read_text())
    assert [int(n) for n, _ in drawn] == list(range(1, result['trials'] + 1))
    assert max(float(ms) for _, ms in drawn) < 1e3 * LATENCY_BOUND_S
    for series in ('error', 'cost'):
        assert _points(image, series) == result['trials'], \
            f'{series}: one point per trial; the page\'s console: {console}'


@contextlib.contextmanager
def _view_node():
    """A ViewNode on a private Context on this module's domain, its page on a free port;
    destroyed and the context shut down after."""
    with ros_environment(OFFSET):
        context = Context()
        rclpy.init(context=context)
        node = ViewNode(context=context,
                        parameter_overrides=[Parameter('port', value=free_port())])
        try:
            yield node
        finally:
            node.destroy_node()
            rclpy.try_shutdown(context=context)


def test_the_page_sends_a_goal_and_cancels_it(learned):
    """The panel's Learn sends its goal on learn_goal; Cancel ends it ``canceled``; the
    store's learned goals reach the page (knowledge_store/goals)."""
    with _view_node() as node:
        executor = SingleThreadedExecutor(context=node.context)
        executor.add_node(node)

        def spin_until(predicate, timeout):
            deadline = time.monotonic() + timeout
            while not predicate() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            return predicate()
        try:
            assert spin_until(node.action.server_is_ready, 20.0)
            assert spin_until(lambda: len(node.scene.learned) >= 1, 20.0)  # the first goal
            assert list(node.scene.learned)[0][:2] == pytest.approx(GOAL)
            node.scene.goal_input.value = (1.5, 1.2, 0.0)
            node.scene._send(node.scene.goal_input.value)  # what Learn does
            assert spin_until(lambda: node._handle is not None, 20.0)
            handle = node._handle
            node._cancel()  # what Cancel does
            result = handle.get_result_async()
            assert spin_until(result.done, GOAL_TIMEOUT)
            assert result.result().result.state == 'canceled'
            assert result.result().result.trials <= 1  # at most the trial in flight ran
        finally:
            executor.shutdown()


class _GoneServer:
    """A learn_goal server that is listed but answers nothing: a killed learner's, within
    its lease."""

    def server_is_ready(self):
        return True

    def send_goal_async(self, request):
        return Future()

    def destroy(self):
        pass


def test_a_goal_no_learner_answers_is_reported_on_the_page(monkeypatch):
    """A goal from the page whose request no learner answers: after GOAL_ANSWER_S the page
    says so (the user can send it again); an answered one is not reported."""
    with _view_node() as node:
        node.action.destroy()
        node.action = _GoneServer()
        assert node._send_goal((1.5, 1.2, 0.0))
        node._ask()  # within GOAL_ANSWER_S: nothing said
        assert 'no answer' not in node.scene.status.content
        monkeypatch.setattr(view_node, 'GOAL_ANSWER_S', 0.0)
        node._ask()
        assert node.scene.status.content.startswith('**no answer**')
        node.scene.set_status('')
        answered = Future()
        node.action.send_goal_async = lambda request: answered
        assert node._send_goal((1.5, 1.2, 0.0))
        answered.set_result(None)  # answered (here: refused)
        node._ask()
        assert 'no answer' not in node.scene.status.content


def _status(**values):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    return DiagnosticArray(status=[DiagnosticStatus(name='learner', hardware_id='planar4', values=[
        KeyValue(key=k, value=str(v)) for k, v in values.items()])])


def test_malformed_messages_leave_the_view_working():
    """Bad URDF, markers, statuses and records are logged and ignored; a good trial after
    them is drawn."""
    from std_msgs.msg import String
    from geometry_msgs.msg import Point
    from trajectory_msgs.msg import JointTrajectoryPoint
    with _view_node() as node:
        node.on_description(String(data='<robot name="x"><link name='))
        node.on_description(String(data=resolve_urdf('planar4.urdf').read_text()))
        strip = Marker(ns='planned', id=1, type=Marker.LINE_STRIP, action=Marker.ADD)
        node.on_markers(MarkerArray(markers=[strip]))  # no points, no goal
        node.on_status(_status(goal_id='a', goal='[2.0', state='learning', trials='x'))
        node.on_status(_status(goal_id='a', goal='nan', state='converged', trials='[1',
                               endpoint_error='oops', cost='nan'))
        node.on_record(JointTrajectory(joint_names=['joint1'], points=[
            JointTrajectoryPoint(positions=[0.0, 1.0])]))
        assert node.scene.trials == []
        good = [Marker(ns='goal', id=0, type=Marker.SPHERE, action=Marker.ADD),
                Marker(ns='tolerance', id=0, type=Marker.SPHERE, action=Marker.ADD),
                Marker(ns='planned', id=1, type=Marker.LINE_STRIP, action=Marker.ADD,
                       points=[Point(x=4.0), Point(x=3.0, y=1.0)]),
                Marker(ns='endpoint', id=1, type=Marker.SPHERE, action=Marker.ADD)]
        good[1].scale.x = 2e-4
        node.on_markers(MarkerArray(markers=[Marker(action=Marker.DELETEALL)] + good))
        node.on_status(_status(goal_id='b', goal=[2.0, 1.5], state='learning', trials=1,
                               endpoint_error=0.1, cost=5.0))
        assert len(node.scene.trials) == 1 and node.scene.trials[0]['error'] == 0.1
        assert node.scene.error_curve.data[0].tolist() == [1.0]
        assert node.scene.cost_curve.data[0].tolist() == [1.0]
