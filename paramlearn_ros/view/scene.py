"""The page of ``paramlearn view``: a viser scene and panel, fed by the view node.

Nothing here imports rclpy: the node (:mod:`paramlearn_ros.nodes.view_node`) converts
messages to numpy and calls :class:`ViewScene`, which draws

- the robot from its URDF (viser's ViserUrdf: the URDF's meshes and primitive shapes) and a
  skeleton of lines between its joints (so a URDF whose meshes are not found still shows),
  animated with each trial's joint motion and replayable;
- the goal, the tolerance sphere, each trial's planned and measured tip path and endpoint
  (colours of :data:`paramlearn_ros.nodes.markers.COLORS`);
- the learning curve of the current goal (log10 of the endpoint error, and J_c, per trial,
  on two charts),
  the trials per goal since the view started, and the learned goals coloured by cost;
- a panel: status text, the goal's coordinates, Learn and Cancel, pick a goal by a click.
"""

import io
import math
import os
import site
import sys
import threading
import time

import numpy as np
import viser
import yourdfpy
from viser.extras import ViserUrdf

from ..nodes.markers import COLORS

FRAME_HZ = 30.0  # [Hz] robot pose updates while a motion plays: the page's target frame rate
ROBOT_RGB = (230, 120, 30)  # the robot's links (orange: unlike every path colour)
SKELETON_RGB = (120, 60, 15)
OLD_PATH_BLEND = 0.65  # earlier trials' paths: their colour this far towards white
GOAL_SIZE = 0.02  # the goal's sphere radius per metre of reach: ~8 px at the first view
ENDPOINT_SIZE = 0.008  # the endpoint's, per metre of reach: a dot on the goal when reached
LEARNED_SIZE = 0.025  # a learned goal's point diameter per metre of reach
PATH_THICKNESS = 3.0  # [px] tip paths, screen units: visible at any zoom
VIEW_MARGIN = 1.1  # the camera frames the reach times this (vertically)
PANEL_SHIFT = 0.45  # the view's centre this many reaches right of the base: the panel
# floats over the page's right part, the arm stays left of it
FOV = math.radians(50.0)  # vertical field of view of the initial camera [rad]
CURVE_COLORS = {'error': 'rgb(220, 40, 40)', 'cost': 'rgb(40, 90, 220)',
                'trials': 'rgb(30, 150, 60)'}
ERROR_FLOOR = 1e-12  # [m] errors are drawn on log10 at least this (a zero error has no log)
POINT_SIZE = 9.0  # [px] a learning-curve point: points ~15 px apart stay apart at 20 trials
AMBIENT_INTENSITY = 1.0  # the ambient light in place of the environment map's: the links'
# sides away from the default lights stay their colour, not dark
CURVE_ASPECT = 2.2  # width / height of the error and the J_c chart: both fit the panel of a
# 800 px high page. Each has a chart of its own: on one chart with two auto-scaled axes,
# points of equal rank on both coincide and one hides the other
LINE_ALPHA = 0.35  # the opacity of the line joining a chart's points (the points opaque)


def _curve(gui, series, label, axis_label):
    """A chart of one value per trial: points of CURVE_COLORS[series], joined by a line of
    that colour at LINE_ALPHA."""
    colour = CURVE_COLORS[series]
    line = f'rgba({colour[colour.index("(") + 1:-1]}, {LINE_ALPHA})'
    return gui.add_uplot(
        data=(np.zeros(0), np.zeros(0)),
        series=({'label': 'trial'},
                {'label': label, 'stroke': line, 'width': 1,
                 'points': {'show': True, 'size': POINT_SIZE, 'fill': colour,
                            'stroke': colour}}),
        scales={'x': {'time': False}}, axes=({'label': 'trial'}, {'label': axis_label}),
        cursor={'show': False}, aspect=CURVE_ASPECT)


def rgb(name, blend=0.0):
    """0..255 RGB of a markers colour, blended ``blend`` towards white."""
    r, g, b, _ = COLORS[name]
    return tuple(int(round(255 * (c + (1.0 - c) * blend))) for c in (r, g, b))


def robot_reach(urdf):
    """The sum of joint offsets from the root along the URDF's chains [m]: a bound of how far
    the arm reaches, for framing the camera."""
    return max(sum(float(np.linalg.norm(joint.origin[:3, 3])) if joint.origin is not None
                   else 0.0 for joint in urdf.robot.joints), 0.1)


def is_planar(urdf, axis=(0.0, 0.0, 1.0)):
    """True when every moving joint turns about ``axis`` (a planar arm, seen from above)."""
    moving = [j for j in urdf.robot.joints if j.type in ('revolute', 'continuous')]
    return bool(moving) and all(
        np.allclose(np.abs(np.asarray(j.axis, float)), np.abs(axis)) and
        (j.origin is None or np.allclose(j.origin[:3, :3], np.eye(3))) for j in moving)


def initial_camera(reach, planar):
    """(position, look_at, up) [m] of the first view: from above for a planar arm (the base
    frame's x to the right, y up), else from the front right, framing ``reach``."""
    distance = VIEW_MARGIN * reach / math.tan(FOV / 2.0)
    if planar:
        shift = PANEL_SHIFT * reach
        return (shift, 0.0, distance), (shift, 0.0, 0.0), (0.0, 1.0, 0.0)
    direction = np.array([1.0, -1.2, 0.9]) / np.linalg.norm([1.0, -1.2, 0.9])
    look_at = np.array([0.0, 0.0, 0.3 * reach])
    return tuple(look_at + distance * direction), tuple(look_at), (0.0, 0.0, 1.0)


def project(point, camera, width, height, fov=FOV):
    """Pixel (u, v) of a 3-D ``point`` [m] in a ``width`` x ``height`` view of ``camera``
    (position, look_at, up), a pinhole with vertical field of view ``fov`` [rad]."""
    position, look_at, up = (np.asarray(v, float) for v in camera)
    forward = look_at - position
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    relative = np.asarray(point, float) - position
    depth = relative @ forward
    focal = (height / 2.0) / math.tan(fov / 2.0)
    return (width / 2.0 + focal * (relative @ right) / depth,
            height / 2.0 - focal * (relative @ true_up) / depth)


def segments(path):
    """A polyline (k, 3) as viser line segments (k - 1, 2, 3)."""
    path = np.asarray(path, float).reshape(-1, 3)
    if len(path) < 2:
        return np.zeros((0, 2, 3))
    return np.stack([path[:-1], path[1:]], axis=1)


def cost_colors(costs):
    """0..255 RGB per cost: the cheapest blue, the dearest yellow (viridis' ends)."""
    costs = np.asarray(costs, float)
    low, high = (np.nanmin(costs), np.nanmax(costs)) if len(costs) else (0.0, 1.0)
    s = np.zeros_like(costs) if high <= low else (costs - low) / (high - low)
    s = np.nan_to_num(s)[:, None]
    return ((1.0 - s) * np.array([68, 1, 84]) + s * np.array([253, 231, 37])).astype(np.uint8)


def package_roots():
    """Directories that hold ROS packages here: ``share`` of every AMENT_PREFIX_PATH
    prefix, of the interpreter's prefix and of its cmeel prefix (example-robot-data)."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes += [sys.prefix] + [os.path.join(p, 'cmeel.prefix') for p in site.getsitepackages()]
    return [os.path.join(p, 'share') for p in prefixes]


def package_file(fname):
    """A mesh file name of a URDF: ``package://<package>/<path>`` as the first existing
    ``<root>/<package>/<path>`` of :func:`package_roots`; other names as they are."""
    if not fname.startswith('package://'):
        return fname
    relative = fname[len('package://'):]
    for root in package_roots():
        candidate = os.path.join(root, relative)
        if os.path.exists(candidate):
            return candidate
    return fname


def joint_transform(joint, value):
    """The 4 x 4 transform of a URDF joint's child in its parent at ``value`` [rad or m]."""
    origin = np.eye(4) if joint.origin is None else np.asarray(joint.origin, float)
    motion = np.eye(4)
    axis = np.asarray(joint.axis if joint.axis is not None else (1.0, 0.0, 0.0), float)
    axis = axis / np.linalg.norm(axis)
    if joint.type in ('revolute', 'continuous'):
        x, y, z = axis
        c, s, t = math.cos(value), math.sin(value), 1.0 - math.cos(value)
        motion[:3, :3] = [[t * x * x + c, t * x * y - s * z, t * x * z + s * y],
                          [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
                          [t * x * z - s * y, t * y * z + s * x, t * z * z + c]]
    elif joint.type == 'prismatic':
        motion[:3, 3] = axis * value
    return origin @ motion


def rotation_wxyz(matrix):
    """The unit quaternion (w, x, y, z) of a rotation matrix."""
    m = np.asarray(matrix, float)
    w = math.sqrt(max(0.0, 1.0 + m[0, 0] + m[1, 1] + m[2, 2])) / 2.0
    x = math.copysign(math.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2])) / 2.0,
                      m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] + m[1, 1] - m[2, 2])) / 2.0,
                      m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1.0 - m[0, 0] - m[1, 1] + m[2, 2])) / 2.0,
                      m[1, 0] - m[0, 1])
    return (w, x, y, z)


class Motion:
    """One trial's joint motion: times [s] (k,) and positions [rad] (k, n) by joint name."""

    def __init__(self, names, t, q):
        self.names, self.t, self.q = list(names), np.asarray(t, float), np.asarray(q, float)
        if self.q.shape != (len(self.t), len(self.names)) or len(self.t) == 0:
            raise ValueError(f'a motion needs (k, {len(self.names)}) positions for k times')

    def at(self, elapsed):
        """{joint: position} at ``elapsed`` [s] from the start (the last after the end)."""
        k = min(int(np.searchsorted(self.t, self.t[0] + elapsed)), len(self.t) - 1)
        return dict(zip(self.names, self.q[k]))

    @property
    def duration(self):
        return float(self.t[-1] - self.t[0])


class ViewScene:
    """The viser server and everything it shows; thread-safe (one lock)."""

    def __init__(self, port, host='127.0.0.1', on_goal=None, on_cancel=None):
        self.server = viser.ViserServer(host=host, port=port, label='paramlearn view',
                                        verbose=False)
        self._lock = threading.RLock()
        self._on_goal, self._on_cancel = on_goal, on_cancel
        self.urdf = self.robot = self._urdf_text = None
        self.camera, self.reach = None, 1.0
        self.goal, self.trials, self.goal_trials = None, [], []  # the current goal's trials
        self.learned = {}  # tuple(goal) -> cost
        self._motion, self._motion_start, self._pose = None, 0.0, {}
        self._live = None  # the last live joint state not drawn yet
        self.frames = 0  # robot poses drawn (frame rate: frames / time)
        self._build_panel()
        self.server.scene.set_up_direction('+z')
        self._configure_lighting()
        self.server.scene.add_grid('/grid', width=10.0, height=10.0, cell_size=0.5,
                                   position=(0.0, 0.0, -0.001))
        self._running = True
        self._thread = threading.Thread(target=self._animate, name='view-animation',
                                        daemon=True)
        self._thread.start()

    def _configure_lighting(self):
        """viser's default lights without their shadows and without the environment map,
        an ambient light instead: a browser that renders in software (headless Chromium on
        swiftshader, a machine without a GPU) spends seconds per frame on the map's
        prefiltering and the three shadow cascades (bench view: ~0.5 fps with them,
        ~50 without, at load 10 on 2 cores); a top view of the arm needs neither."""
        scene = self.server.scene
        scene.configure_environment_map(None)
        scene.configure_default_lights(True, cast_shadow=False)
        scene.add_light_ambient('/ambient', intensity=AMBIENT_INTENSITY)

    # ------------------------------------------------------------------ panel
    def _build_panel(self):
        gui = self.server.gui
        gui.configure_theme(control_layout='floating', control_width='large', show_logo=False,
                            show_share_button=False)
        self.status = gui.add_markdown('**waiting for the learner** (robot_description)')
        with gui.add_folder('Goal'):
            self.goal_input = gui.add_vector3('goal [m]', (1.7, 1.6, 0.0), step=0.01)
            self.learn_button = gui.add_button('Learn')
            self.cancel_button = gui.add_button('Cancel', disabled=True)
            self.pick_button = gui.add_button('Pick the goal by a click')
        self.learn_button.on_click(lambda _: self._send(self.goal_input.value))
        self.cancel_button.on_click(lambda _: self._on_cancel and self._on_cancel())
        self.pick_button.on_click(lambda _: self._pick())
        with gui.add_folder('Learning curve'):
            self.error_curve = _curve(gui, 'error', 'log10 endpoint error [m]',
                                      'log10 err [m]')
            self.cost_curve = _curve(gui, 'cost', 'J_c', 'J_c')
            self.per_goal = gui.add_uplot(
                data=(np.zeros(0), np.zeros(0)),
                series=({'label': 'goal'},
                        {'label': 'trials per goal', 'stroke': CURVE_COLORS['trials'],
                         'width': 1, 'points': {'show': True, 'size': 6,
                                                'fill': CURVE_COLORS['trials']}}),
                scales={'x': {'time': False}}, cursor={'show': False}, aspect=2.5)
        with gui.add_folder('Replay'):
            self.trial_slider = gui.add_slider('trial', 1, 1, 1, 1, disabled=True)
            self.replay_button = gui.add_button('Replay the trial', disabled=True)
        self.trial_slider.on_update(lambda _: self._select(int(self.trial_slider.value)))
        self.replay_button.on_click(lambda _: self._select(int(self.trial_slider.value)))

    def _send(self, goal):
        if self._on_goal is not None:
            self._on_goal([float(v) for v in goal])

    def _pick(self):
        """The next click on the plane z = the goal input's z becomes the goal, sent."""
        plane_z = float(self.goal_input.value[2])

        @self.server.scene.on_pointer_event('click')
        def clicked(event):
            self.server.scene.remove_pointer_callback()
            if event.ray_origin is None or event.ray_direction is None:
                return
            origin = np.asarray(event.ray_origin, float)
            direction = np.asarray(event.ray_direction, float)
            if abs(direction[2]) < 1e-9:
                return
            point = origin + direction * (plane_z - origin[2]) / direction[2]
            self.goal_input.value = tuple(round(float(v), 4) for v in point)
            self._send(point)

    # ------------------------------------------------------------------ robot
    def set_robot(self, urdf_text):
        """Draw the robot of a URDF document (str); ValueError when it does not parse."""
        try:
            urdf = yourdfpy.URDF.load(io.BytesIO(urdf_text.encode('utf-8')),
                                      filename_handler=package_file,
                                      build_scene_graph=True, load_meshes=True,
                                      build_collision_scene_graph=False,
                                      load_collision_meshes=False)
        except Exception as error:  # yourdfpy raises many kinds on a bad document
            raise ValueError(f'robot_description does not parse: {error}') from error
        with self._lock:
            if urdf_text == self._urdf_text:
                return
            self._urdf_text = urdf_text
            if self.robot is not None:
                self.robot.remove()
            self.urdf = urdf
            self.robot = ViserUrdf(self.server, urdf, root_node_name='/robot',
                                   mesh_color_override=ROBOT_RGB)
            self.joint_names = list(self.robot.get_actuated_joint_names())
            # ViserUrdf's frame per joint (its own update_cfg recomputes yourdfpy's whole
            # scene graph, ~10 ms a pose: too slow for FRAME_HZ)
            self._frame_joints = list(self.robot._joint_map_values)
            self._frames = list(self.robot._joint_frames)
            self._add_skeleton(urdf)
            self.set_status(f'**{urdf.robot.name}**: waiting for a trial')
            self.reach = reach = robot_reach(urdf)
            self.camera = initial_camera(reach, is_planar(urdf))
            camera = self.server.initial_camera
            camera.position, camera.look_at, camera.up = self.camera
            camera.fov = FOV
            for client in self.server.get_clients().values():
                client.camera.position, client.camera.look_at = self.camera[:2]
            self._show_pose({})

    def _add_skeleton(self, urdf):
        """A line from every link's origin to each child joint's, fixed in the link's frame
        (it moves with the link): the arm shows even where the URDF's meshes are missing."""
        frames = {joint.child: frame.name for joint, frame in
                  zip(self._frame_joints, self._frames)}
        frames[urdf.base_link] = '/robot/visual'  # ViserUrdf's root frame
        for link, name in frames.items():
            children = [j for j in urdf.robot.joints if j.parent == link]
            ends = [np.zeros(3) if j.origin is None else np.asarray(j.origin)[:3, 3]
                    for j in children]
            if ends:
                lines = np.array([[np.zeros(3), end] for end in ends])
                self.server.scene.add_line_segments(f'{name}/skeleton', lines, SKELETON_RGB,
                                                    thickness=2.0, thickness_units='screen')

    def _show_pose(self, pose):
        """Joint positions by name (missing joints: their last, else 0): every joint frame
        of the URDF and the skeleton, in one batch of scene updates."""
        if self.robot is None:
            return
        self._pose.update(pose)
        with self.server.atomic():
            for joint, frame in zip(self._frame_joints, self._frames):
                local = joint_transform(joint, self._joint_value(joint))
                frame.wxyz = rotation_wxyz(local[:3, :3])
                frame.position = local[:3, 3]
        self.frames += 1

    def _joint_value(self, joint):
        """A joint's position [rad or m]: its own, or its mimicked joint's."""
        if joint.mimic is not None:
            return (joint.mimic.multiplier or 1.0) * self._pose.get(joint.mimic.joint, 0.0) + (
                joint.mimic.offset or 0.0)
        return self._pose.get(joint.name, 0.0)

    def show_joints(self, names, positions):
        """A live joint state: drawn by the next frame unless a motion plays (an arm's
        joint_states may come at hundreds of Hz; the page gets FRAME_HZ poses)."""
        with self._lock:
            self._live = dict(zip(names, map(float, positions)))

    def _animate(self):
        period = 1.0 / FRAME_HZ
        while self._running:
            started = time.monotonic()
            with self._lock:
                if self._motion is not None:
                    elapsed = started - self._motion_start
                    self._show_pose(self._motion.at(elapsed))
                    if elapsed > self._motion.duration:
                        self._motion = None
                    self._live = None
                elif self._live is not None:
                    self._show_pose(self._live)
                    self._live = None
            time.sleep(max(0.0, period - (time.monotonic() - started)))

    def play(self, motion):
        """Animate a Motion from now."""
        with self._lock:
            self._motion, self._motion_start = motion, time.monotonic()

    # ------------------------------------------------------------------ learning
    def new_goal(self, goal, tolerance):
        """A goal's first trial: clear the paths, draw the goal and its tolerance sphere."""
        with self._lock:
            self.goal, self.trials = np.asarray(goal, float), []
            scene = self.server.scene
            scene.remove_by_name('/trials')
            scene.add_icosphere('/goal', GOAL_SIZE * self.reach, rgb('goal'),
                                position=self.goal,
                                cast_shadow=False, receive_shadow=False)
            scene.add_icosphere('/tolerance', max(float(tolerance), 1e-6), rgb('goal'),
                                opacity=COLORS['tolerance'][3], position=self.goal,
                                cast_shadow=False, receive_shadow=False)
            self.goal_input.value = tuple(round(float(v), 4) for v in self.goal)
            self.cancel_button.disabled = False
            self._update_curve()

    def add_trial(self, trial):
        """A trial of the current goal: dict with ``trial``, ``phase``, ``error`` [m],
        ``cost``, ``planned`` (k, 3), ``measured`` (k, 3) or None, ``endpoint`` (3,) [m],
        ``motion`` (Motion or None). Draws it, plays its motion, extends the curve."""
        with self._lock:
            self.trials.append(trial)
            n = len(self.trials)
            self.trial_slider.max = n
            self.trial_slider.disabled = n < 2
            self.replay_button.disabled = False
            self.trial_slider.value = n
            self._select(n)
            self._update_curve()

    def _select(self, number):
        """Show trial ``number`` (1-based) bright, the others faded; play its motion."""
        with self._lock:
            if not 1 <= number <= len(self.trials):
                return
            scene = self.server.scene
            for k, trial in enumerate(self.trials, start=1):
                blend = 0.0 if k == number else OLD_PATH_BLEND
                for kind in ('planned', 'measured'):
                    if trial.get(kind) is not None:
                        scene.add_line_segments(f'/trials/{kind}/{k}', segments(trial[kind]),
                                                rgb(kind, blend), thickness=PATH_THICKNESS
                                                * (1.0 if k == number else 0.5),
                                                thickness_units='screen')
                lift = np.array([0.0, 0.0, GOAL_SIZE * self.reach])  # above the goal sphere
                scene.add_icosphere(f'/trials/endpoint/{k}', ENDPOINT_SIZE * self.reach,
                                    rgb('endpoint', blend),
                                    position=np.asarray(trial['endpoint']) + lift,
                                    cast_shadow=False, receive_shadow=False)
            motion = self.trials[number - 1].get('motion')
            if motion is not None:
                self.play(motion)

    def _update_curve(self):
        numbers = np.arange(1, len(self.trials) + 1, dtype=float)
        errors = np.log10([max(t['error'], ERROR_FLOOR) for t in self.trials])
        costs = np.array([t['cost'] for t in self.trials])
        self.error_curve.data = (numbers, errors)
        self.cost_curve.data = (numbers, costs)

    def finish_goal(self, goal, state, trials, cost):
        """A goal's final state: trials per goal, and a converged goal among the learned."""
        with self._lock:
            self.goal_trials.append(int(trials))
            self.per_goal.data = (np.arange(1, len(self.goal_trials) + 1, dtype=float),
                                  np.array(self.goal_trials, dtype=float))
            self.cancel_button.disabled = True
            if state == 'converged' and math.isfinite(cost):
                self.learned[tuple(np.round(np.asarray(goal, float), 9))] = float(cost)
                self._draw_learned()

    def set_learned(self, points, costs):
        """The knowledge store's learned goals: 3-D points [m] (k, 3) and their costs."""
        with self._lock:
            self.learned = {tuple(np.round(p, 9)): float(c)
                            for p, c in zip(np.asarray(points, float).reshape(-1, 3), costs)}
            self._draw_learned()

    def _draw_learned(self):
        if not self.learned:
            self.server.scene.remove_by_name('/learned')
            return
        points = np.array(list(self.learned), dtype=float).reshape(-1, 3)
        costs = np.array(list(self.learned.values()))
        self.server.scene.add_point_cloud('/learned', points, cost_colors(costs),
                                          point_size=LEARNED_SIZE * self.reach,
                                          point_shape='circle')

    def set_status(self, text):
        self.status.content = text

    def close(self):
        self._running = False
        self._thread.join(timeout=1.0)
        self.server.stop()
