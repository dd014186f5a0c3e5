"""Robots on several machines, as network namespaces this test makes: two robots, each its
own simulator, learner and store node in a namespace of its own, and one PostgreSQL in a
third, reached over veth pairs on a private subnet made here (no route anywhere else).

Each robot's ROS graph stays inside its namespace (ROS_AUTOMATIC_DISCOVERY_RANGE
LOCALHOST: its own loopback); the robots share only the database. Robot 2 answers a goal
robot 1 learned from the knowledge robot 1 stored, and learns a goal near it from it."""

import json
import os
import subprocess
import sys
import time

import psycopg
import pytest

from paramlearn_ros.bench.pgcluster import ThrowawayCluster
from paramlearn_ros.cli.commands import System
from ros_fixtures import ros_environment

pytestmark = [pytest.mark.ros, pytest.mark.slow]

OFFSET = 4  # this module's ROS domain offset (modules run one after the other)
CONFIG = 'planar4.yaml'
GOAL = [2.0, 1.5]
NEAR = [2.02, 1.5]  # 2 cm from GOAL
STARTUP_TIMEOUT = 90.0  # [s] the robots' nodes are up within this (a loaded machine)
COMMAND_TIMEOUT = 150.0  # [s] a client command in a namespace (a cold start included)
SUBNET = f'10.{200 + os.getpid() % 50}'  # 10.2xx.<robot>.0/24: private, made by this test


def ip(*arguments):
    subprocess.run(['ip', *arguments], check=True, capture_output=True, timeout=10)


class Namespaces:
    """The database's namespace and one per robot, joined by veth pairs: robot k is
    SUBNET.k.2/24, the database SUBNET.k.1 on the other end of its pair."""

    def __init__(self, robots):
        tag = os.getpid() % 100000
        self.db, self.robots = f'pldb{tag}', [f'plr{k}_{tag}' for k in range(1, robots + 1)]
        self.made = []

    def __enter__(self):
        try:
            for name in [self.db] + self.robots:
                ip('netns', 'add', name)
                self.made.append(name)
                ip('-n', name, 'link', 'set', 'lo', 'up')
            for k, robot in enumerate(self.robots, start=1):
                a, b = f'pla{k}_{os.getpid() % 1000}', f'plb{k}_{os.getpid() % 1000}'
                ip('link', 'add', a, 'type', 'veth', 'peer', 'name', b)
                ip('link', 'set', a, 'netns', self.db)
                ip('link', 'set', b, 'netns', robot)
                ip('-n', self.db, 'addr', 'add', f'{SUBNET}.{k}.1/24', 'dev', a)
                ip('-n', robot, 'addr', 'add', f'{SUBNET}.{k}.2/24', 'dev', b)
                ip('-n', self.db, 'link', 'set', a, 'up')
                ip('-n', robot, 'link', 'set', b, 'up')
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc):
        for name in self.made:  # its veth ends go with it
            subprocess.run(['ip', 'netns', 'del', name], capture_output=True, timeout=10)
        self.made = []


class NamespacedSystem(System):
    """A System whose nodes run in network namespace ``netns``."""

    def __init__(self, netns, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.netns = netns

    def command(self, node):
        return ['ip', 'netns', 'exec', self.netns] + super().command(node)


def client(netns, *arguments):
    """A paramlearn client command run in ``netns``: its stdout (it must succeed; run again
    while the nodes it needs are still starting, for STARTUP_TIMEOUT)."""
    deadline = time.monotonic() + STARTUP_TIMEOUT
    while True:
        done = subprocess.run(['ip', 'netns', 'exec', netns, sys.executable, '-m',
                               'paramlearn_ros.cli.main', *arguments], capture_output=True,
                              text=True, timeout=COMMAND_TIMEOUT)
        starting = 'not available' in done.stderr or 'did not answer' in done.stderr
        if done.returncode == 0 or not starting or time.monotonic() > deadline:
            break
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def last_json(text):
    return json.loads(text[text.rindex('{\n'):])


def test_two_robots_in_their_own_namespaces_share_knowledge_through_postgresql(tmp_path):
    if os.geteuid() != 0:
        pytest.fail('network namespaces need root (ip netns add)')
    with ros_environment(OFFSET), Namespaces(2) as spaces, ThrowawayCluster(
            listen=f'{SUBNET}.1.1,{SUBNET}.2.1', netns=spaces.db,
            trust=f'{SUBNET}.0.0/16', durable=False) as cluster:
        systems = []
        try:
            for k, netns in enumerate(spaces.robots, start=1):
                url = cluster.tcp_url(f'{SUBNET}.{k}.1')
                overrides = {'knowledge_store': {'database': url},
                             'learner': {'outbox_file': str(tmp_path / f'outbox{k}.db')}}
                systems.append(NamespacedSystem(netns, CONFIG, overrides,
                                                log_dir=tmp_path / f'robot{k}').start())
            first = last_json(client(spaces.robots[0], 'goal', *map(str, GOAL), '--wait',
                                     '--json', '--timeout', str(COMMAND_TIMEOUT - 10)))
            assert first['state'] == 'converged' and first['stored'] is True
            assert first['knowledge'] == []  # a cold start: nothing known yet
            known = json.loads(client(spaces.robots[1], 'query', *map(str, GOAL),
                                      '--timeout', '30'))
            assert known.get('neighbours'), known  # learned by robot 1
            assert known['neighbours'][0]['distance'] == pytest.approx(0.0, abs=1e-12)
            second = last_json(client(spaces.robots[1], 'goal', *map(str, NEAR), '--wait',
                                      '--json', '--timeout', str(COMMAND_TIMEOUT - 10)))
            assert second['state'] == 'converged' and second['stored'] is True
            assert second['knowledge'], second  # robot 1's task, through the database
        finally:
            for system in systems:
                system.stop()
        with psycopg.connect(cluster.url) as connection:
            rows, = connection.execute('SELECT COUNT(*) FROM tasks').fetchone()
            goals = sorted(json.loads(g) for g, in connection.execute('SELECT goal FROM tasks'))
        assert rows == 2 and goals == sorted([GOAL, NEAR])
