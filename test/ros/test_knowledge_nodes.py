"""Two knowledge_store nodes (robots /arm1 and /arm2 of one kind) started at once on one new
database: both serve, each answers from what the other stored, both storing one goal at
the same moment leave one task, and a task learned before the stored one of its goal does
not replace it."""

import time

import numpy as np
import pytest
from geometry_msgs.msg import PointStamped
from paramlearn_interfaces.srv import QueryKnowledge, StoreTask

from core_fixtures import paper_setup
import knowledge_fixtures
from paramlearn_ros.cli.client import LearnerClient
from paramlearn_ros.cli.commands import System
from paramlearn_ros.core.knowledge.postgres import open_store
from paramlearn_ros.nodes.ros_common import theta_labels
from ros_fixtures import ros_environment

cluster, database = knowledge_fixtures.cluster, knowledge_fixtures.database  # fixtures

pytestmark = [pytest.mark.ros, pytest.mark.slow]

OFFSET = 4  # this module's ROS domain offset (shared with test_bench_ros: run one after other)
CONFIG = 'planar4.yaml'
ROBOTS = ('/arm1', '/arm2')
CALL_TIMEOUT = 20.0  # [s] a freshly started store is found and answers within this


def learned_requests(setup, count, seed):
    """Plausible StoreTask requests: random thetas, their model endpoints as goals, J_c."""
    rng = np.random.default_rng(seed)
    requests = []
    for _ in range(count):
        theta = rng.uniform(-1.0, 1.0, setup.structure.dim)
        problem = setup.problem(np.zeros(len(setup.robot.task_axes)))
        goal = problem.endpoint(theta)
        problem = setup.problem(goal)
        request = StoreTask.Request(
            knowledge_key=setup.knowledge_key,
            theta_names=theta_labels(setup.robot.joint_names, setup.structure),
            theta=theta.tolist(), goal=goal.tolist(), q0=setup.q0.tolist(),
            qd0=setup.qd0.tolist(), final_time=float(setup.structure.T),
            cost=float(setup.criterion(problem).value(theta)), trials=3, compute_s=0.1)
        requests.append(request)
    return requests


def call(client, service_client, request, timeout=CALL_TIMEOUT):
    assert client.spin_until(service_client.service_is_ready, timeout), 'no service'
    future = service_client.call_async(request)
    assert client.spin_until(future.done, timeout), 'no answer'
    return future.result()


def test_two_store_nodes_started_at_once_share_one_new_database(database, tmp_path):
    setup = paper_setup()
    with ros_environment(OFFSET):
        systems = [System(CONFIG, {'knowledge_store': {'database': str(database)}},
                          namespace=robot, log_dir=tmp_path / robot.strip('/'))
                   for robot in ROBOTS]
        for system in systems:  # at once: neither waits for the other
            system.start(['knowledge_store'])
        processes = [system.processes['knowledge_store'] for system in systems]
        clients = [LearnerClient(robot, name='test_fleet') for robot in ROBOTS]
        try:
            stores = [c.node.create_client(StoreTask, 'knowledge_store/store') for c in clients]
            queries = [c.node.create_client(QueryKnowledge, 'knowledge_store/query')
                       for c in clients]
            first, second = learned_requests(setup, 4, 1), learned_requests(setup, 3, 2)
            for k, request in enumerate(first + second):
                robot = 0 if k < len(first) else 1
                answer = call(clients[robot], stores[robot], request)
                assert answer.stored, answer.reason
            for robot, others in ((1, first), (0, second)):  # each knows the other's goals
                for request in others:
                    answer = call(clients[robot], queries[robot], QueryKnowledge.Request(
                        goal=_point(request.goal)))
                    assert answer.known
                    assert answer.neighbour_distances[0] == pytest.approx(0.0, abs=1e-12)
            both = learned_requests(setup, 1, 3)[0]  # one goal stored by both at once
            futures = [s.call_async(both) for s in stores]
            deadline = time.monotonic() + CALL_TIMEOUT
            for client, future in zip(clients, futures):
                assert client.spin_until(future.done, max(0.0, deadline - time.monotonic()))
                assert future.result().stored, future.result().reason
            assert futures[0].result().task_id == futures[1].result().task_id
            _older_then_ahead(setup, clients, stores, queries, first[0])
            for client in clients:
                summary = client.summary()
                assert summary['tasks'] == summary['tasks_in_database'] == 8
        finally:
            for client in clients:
                client.close()
            for system in systems:
                system.stop()
        codes = [process.wait(10.0) for process in processes]
        assert codes == [0, 0], [(tmp_path / r.strip('/') / 'knowledge_store.log').read_text()
                                 for r in ROBOTS]
    store = open_store(database)
    assert store.count() == 8 and len({tuple(t.goal) for t in store.tasks()}) == 8
    store.close()


def _older_then_ahead(setup, clients, stores, queries, stored):
    """A task of ``stored``'s goal learned before it (an outbox's late retry) is acknowledged
    by /arm2's store with the stored task's id and a reason saying it is not kept, and both
    stores still answer the stored theta; one learned an hour ahead of the clock is refused."""
    late = learned_requests(setup, 1, 1)[0]
    late.theta = (np.array(stored.theta) + 1e-3).tolist()
    late.cost = float(setup.criterion(setup.problem(np.array(late.goal))).value(
        np.array(late.theta)))
    late.learned_at.sec = int(time.time()) - 3600  # learned an hour ago, stored at arrival
    stored_id = call(clients[0], queries[0], QueryKnowledge.Request(
        goal=_point(stored.goal))).neighbour_ids[0]
    answer = call(clients[1], stores[1], late)
    assert answer.stored and answer.task_id == stored_id, answer.reason
    assert 'not kept' in answer.reason and 'newer' in answer.reason
    for client, query in zip(clients, queries):
        found = call(client, query, QueryKnowledge.Request(goal=_point(stored.goal)))
        np.testing.assert_array_equal(found.theta, stored.theta)
    late.learned_at.sec = int(time.time()) + 3600
    answer = call(clients[0], stores[0], late)
    assert not answer.stored and 'ahead' in answer.reason


def _point(goal):
    point = PointStamped()
    point.point.x, point.point.y = goal
    return point
