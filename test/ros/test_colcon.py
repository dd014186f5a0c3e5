"""``colcon build`` in a scratch workspace builds both packages: the ``ros2 run`` layout of
paramlearn_ros and the generated Python types of paramlearn_interfaces (ament_cmake)."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from paramlearn_ros.nodes.supervision import CONFIGURATION_EXIT
from ros_fixtures import domain_id

pytestmark = pytest.mark.ros

SOURCE = Path(__file__).resolve().parents[2]  # the repository (this file: test/ros/)
COLCON = Path(sys.executable).parent / 'colcon'
PACKAGE_FILES = ('setup.py', 'setup.cfg', 'package.xml', 'README.md', 'resource',
                 'paramlearn_ros', 'config')
EXECUTABLES = ('learner', 'knowledge_store', 'simulator', 'paramlearn')
INTERFACES = 'paramlearn_interfaces'


@pytest.fixture(scope='module')
def workspace(tmp_path_factory):
    """A workspace with a copy of both packages' source, built with colcon (ament_cmake
    and rosidl from the venv, which is the ROS prefix)."""
    root = tmp_path_factory.mktemp('colcon_ws')
    package = root / 'src' / 'paramlearn_ros'
    package.mkdir(parents=True)
    for name in PACKAGE_FILES:
        source = SOURCE / name
        if source.is_dir():
            shutil.copytree(source, package / name,
                            ignore=shutil.ignore_patterns('__pycache__', '*.pyc'))
        else:
            shutil.copy2(source, package / name)
    shutil.copytree(SOURCE / INTERFACES, root / 'src' / INTERFACES)
    prefix = str(COLCON.parent.parent)
    environment = dict(os.environ, PATH=f'{COLCON.parent}{os.pathsep}{os.environ["PATH"]}',
                       AMENT_PREFIX_PATH=prefix, CMAKE_PREFIX_PATH=prefix)
    result = subprocess.run([str(COLCON), 'build', '--base-paths', 'src'], cwd=root,
                            env=environment, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    return root


@pytest.mark.slow
def test_build_generates_and_installs_the_interfaces(workspace, tmp_path):
    """The install tree's paramlearn_interfaces is importable and its types load into rcl."""
    install = workspace / 'install' / INTERFACES
    share = install / 'share' / INTERFACES
    for name in ('srv/QueryKnowledge.srv', 'srv/StoreTask.srv', 'action/LearnGoal.action'):
        assert (share / name).is_file(), name
    site = next((install / 'lib').glob('python*/site-packages'))
    environment = dict(os.environ, PYTHONPATH=str(site), ROS_DOMAIN_ID=str(domain_id(3)),
                       ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                       LD_LIBRARY_PATH=f'{install / "lib"}{os.pathsep}'
                                       f'{os.environ.get("LD_LIBRARY_PATH", "")}')
    probe = subprocess.run([sys.executable, '-c', (
        'import rclpy, paramlearn_interfaces\n'
        'from paramlearn_interfaces.srv import QueryKnowledge\n'
        'from paramlearn_interfaces.action import LearnGoal\n'
        'from rclpy.action import ActionServer\n'
        'rclpy.init()\n'
        "node = rclpy.create_node('colcon_probe')\n"
        "node.create_service(QueryKnowledge, 'query', lambda request, response: response)\n"
        "ActionServer(node, LearnGoal, 'learn_goal', lambda handle: LearnGoal.Result())\n"
        'print(paramlearn_interfaces.__file__)\n')],
        env=environment, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.startswith(str(site))


def test_build_puts_the_executables_in_lib_paramlearn_ros(workspace):
    lib = workspace / 'install' / 'paramlearn_ros' / 'lib' / 'paramlearn_ros'
    for name in EXECUTABLES:
        path = lib / name
        assert path.is_file(), f'{name} missing from {lib}'
        assert os.access(path, os.X_OK)


def test_build_installs_the_configuration_and_the_ament_index(workspace):
    share = workspace / 'install' / 'paramlearn_ros' / 'share'
    assert (share / 'ament_index' / 'resource_index' / 'packages' / 'paramlearn_ros').is_file()
    assert (share / 'paramlearn_ros' / 'package.xml').is_file()
    assert (share / 'paramlearn_ros' / 'config' / 'planar4.yaml').is_file()
    assert (share / 'paramlearn_ros' / 'config' / 'urdf' / 'planar4.urdf').is_file()


@pytest.mark.slow
def test_installed_executable_runs_the_installed_package(workspace, tmp_path):
    """``knowledge_store`` from the install tree starts, and refuses a foreign file."""
    install = workspace / 'install' / 'paramlearn_ros'
    site = next((install / 'lib').glob('python*/site-packages'))
    foreign = tmp_path / 'foreign.db'
    foreign.write_bytes(b'not a database\n' * 64)
    environment = dict(os.environ, PYTHONPATH=str(site),
                       AMENT_PREFIX_PATH=str(install),
                       ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                       ROS_DOMAIN_ID=str(domain_id(3)))
    options = {'env': environment, 'cwd': tmp_path, 'capture_output': True, 'text': True,
               'timeout': 60}
    probe = subprocess.run([sys.executable, '-c', 'import paramlearn_ros; '
                            'print(paramlearn_ros.__file__)'], **options)
    assert probe.stdout.startswith(str(site))
    result = subprocess.run([str(install / 'lib' / 'paramlearn_ros' / 'knowledge_store'),
                             '--ros-args', '-p', f'database:={foreign}'], **options)
    assert result.returncode == CONFIGURATION_EXIT  # paramlearn up does not restart it
    assert 'not a usable SQLite database' in result.stderr
    assert foreign.read_bytes() == b'not a database\n' * 64
