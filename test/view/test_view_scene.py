"""The view's scene helpers against independent references: yourdfpy's kinematics, SciPy's
quaternions, a pinhole by hand; and the page's state after a goal (no browser, no ROS)."""

import math
import socket
import time
from types import SimpleNamespace

import numpy as np
import pytest
import yourdfpy
from scipy.spatial.transform import Rotation

from paramlearn_ros.core.config import resolve_urdf
from paramlearn_ros.view.scene import (FRAME_HZ, Motion, ViewScene, cost_colors, initial_camera,
                                       joint_transform, package_file, project, robot_reach,
                                       rotation_wxyz, segments)

PLANAR = resolve_urdf('planar4.urdf')


def _urdfs():
    paths = [PLANAR]
    try:
        paths.append(resolve_urdf('example-robot-data://panda_description/urdf/panda.urdf'))
    except (ValueError, FileNotFoundError, ImportError):
        pass  # the optional robots are not installed: the planar arm only
    return paths


@pytest.mark.parametrize('path', _urdfs())
def test_joint_transforms_are_yourdfpys(path):
    urdf = yourdfpy.URDF.load(str(path), load_meshes=False, build_scene_graph=True)
    rng = np.random.default_rng(3)
    q = rng.uniform(-1.0, 1.0, len(urdf.actuated_joint_names)) * 0.04
    urdf.update_cfg(q)
    values = dict(zip(urdf.actuated_joint_names, q))
    for joint in urdf.robot.joints:
        value = values.get(joint.name, 0.0)
        if joint.mimic is not None:  # the Panda's second finger follows the first
            value = joint.mimic.multiplier * values[joint.mimic.joint] + joint.mimic.offset
        np.testing.assert_allclose(joint_transform(joint, value),
                                   urdf.get_transform(joint.child, joint.parent), atol=1e-12)


def test_quaternions_are_scipys():
    for rotation in Rotation.random(50, random_state=1):
        x, y, z, w = rotation.as_quat()
        wxyz = np.array(rotation_wxyz(rotation.as_matrix()))
        assert min(np.linalg.norm(wxyz - [w, x, y, z]),
                   np.linalg.norm(wxyz + [w, x, y, z])) < 1e-9


def test_projection_is_a_pinhole():
    camera = ((1.0, 0.0, 10.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))  # from above, y up
    fov = math.radians(60.0)
    assert project((1.0, 0.0, 0.0), camera, 1000, 800, fov) == pytest.approx((500.0, 400.0))
    focal = 400.0 / math.tan(fov / 2)
    assert project((2.0, 0.5, 0.0), camera, 1000, 800, fov) == pytest.approx(
        (500.0 + focal / 10.0, 400.0 - 0.5 * focal / 10.0))
    position, look_at, _ = initial_camera(4.0, planar=True)
    assert position[2] > 4.0 and look_at[2] == 0.0 and position[:2] == look_at[:2]


def test_helpers():
    assert robot_reach(yourdfpy.URDF.load(str(PLANAR), load_meshes=False)) == \
        pytest.approx(4.0)  # four links of 1 m
    assert package_file('mesh.stl') == 'mesh.stl'
    assert package_file('package://no_such_package/a.dae') == 'package://no_such_package/a.dae'
    path = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    np.testing.assert_array_equal(segments(path), [[[0, 0, 0], [1, 0, 0]],
                                                   [[1, 0, 0], [1, 1, 0]]])
    colours = cost_colors([1.0, 3.0, 2.0])
    assert colours[0].tolist() == [68, 1, 84] and colours[1].tolist() == [253, 231, 37]
    motion = Motion(['a', 'b'], [0.0, 0.5, 1.0], [[0, 0], [1, 2], [2, 4]])
    assert motion.at(0.4) == {'a': 1.0, 'b': 2.0} and motion.at(5.0) == {'a': 2.0, 'b': 4.0}
    with pytest.raises(ValueError):
        Motion(['a'], [0.0, 1.0], [[0.0]])


def test_the_page_state_after_a_goal():
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        port = sock.getsockname()[1]
    scene = ViewScene(port)
    try:
        scene.set_robot(PLANAR.read_text())
        assert scene.reach == pytest.approx(4.0) and len(scene.joint_names) == 4
        frames = scene.frames
        for k in range(100):  # a fast arm's joint_states: the page gets FRAME_HZ of them
            scene.show_joints(scene.joint_names, [0.001 * k] * 4)
        time.sleep(0.2)
        assert scene._pose['joint1'] == pytest.approx(0.099)
        assert 1 <= scene.frames - frames <= 0.2 * FRAME_HZ + 1
        scene.new_goal([2.0, 1.5, 0.0], 1e-4)
        path = np.array([[4.0, 0.0, 0.0], [3.0, 1.0, 0.0], [2.0, 1.5, 0.0]])
        for k, error in enumerate((0.3, 1e-3, 1e-6), start=1):
            scene.add_trial({'trial': k, 'phase': 'learning', 'error': error, 'cost': 5.0 + k,
                             'planned': path, 'measured': path, 'endpoint': path[-1],
                             'motion': Motion(scene.joint_names[:1], [0.0, 10.0], [[0], [1]])})
        numbers, errors = scene.error_curve.data
        np.testing.assert_array_equal(numbers, [1, 2, 3])
        np.testing.assert_array_equal(scene.cost_curve.data[0], [1, 2, 3])
        costs = scene.cost_curve.data[1]
        np.testing.assert_allclose(errors, np.log10([0.3, 1e-3, 1e-6]))
        np.testing.assert_array_equal(costs, [6, 7, 8])
        assert scene.trial_slider.max == 3 and scene.trial_slider.value == 3
        assert scene._motion is scene.trials[2]['motion']  # the last trial plays
        scene._select(1)  # what the Replay slider and button do
        assert scene._motion is scene.trials[0]['motion']
        scene.finish_goal([2.0, 1.5, 0.0], 'converged', 3, 8.0)
        scene.finish_goal([9.0, 9.0, 0.0], 'rejected', 0, float('nan'))
        assert scene.learned == {(2.0, 1.5, 0.0): 8.0}
        np.testing.assert_array_equal(scene.per_goal.data[1], [3, 0])
    finally:
        scene.close()


def test_a_click_on_the_plane_sends_the_goal_there():
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        port = sock.getsockname()[1]
    sent, clicks = [], []
    scene = ViewScene(port, on_goal=sent.append)
    try:
        scene.server.scene.on_pointer_event = lambda event_type: clicks.append
        scene.server.scene.remove_pointer_callback = lambda: None
        scene.goal_input.value = (0.0, 0.0, 0.5)  # the plane z = 0.5
        scene._pick()  # what "Pick the goal by a click" does
        clicks[0](SimpleNamespace(ray_origin=(0.0, 0.0, 8.5),
                                  ray_direction=(0.6, 0.0, -0.8)))
        assert sent == [pytest.approx([6.0, 0.0, 0.5])]
        assert scene.goal_input.value == pytest.approx((6.0, 0.0, 0.5))
    finally:
        scene.close()
