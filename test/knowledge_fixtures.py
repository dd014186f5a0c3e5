"""Fixtures of the knowledge store's backends: a throwaway PostgreSQL cluster per module
(initdb into a temporary directory, a unix socket only; without the server binaries the
fixture fails, it never skips) and a new empty database of each backend per test."""

import itertools
import sys
from pathlib import Path

import psycopg
import pytest

from paramlearn_ros.bench.pgcluster import ThrowawayCluster

BACKENDS = ('sqlite', 'postgresql')

# The shared suite reuses the helpers of the SQLite store's own tests (test_knowledge.py),
# wherever the test tree keeps that module.
_HELPERS = next(Path(__file__).parent.rglob('test_knowledge.py')).parent
if str(_HELPERS) not in sys.path:
    sys.path.insert(0, str(_HELPERS))
_databases = itertools.count()


@pytest.fixture(scope='module')
def cluster():
    """The module's cluster; not durable (ThrowawayCluster): no test crashes the machine."""
    with ThrowawayCluster(durable=False) as running:
        yield running


def new_database(cluster, prefix='test'):
    """A new empty database in ``cluster``: its URL."""
    name = f'{prefix}_{next(_databases)}'
    with psycopg.connect(cluster.url, autocommit=True) as connection:
        connection.execute(f'CREATE DATABASE {name}')
    return cluster.url.rpartition('/')[0] + '/' + name


@pytest.fixture(params=BACKENDS)
def database(request, tmp_path):
    """A new empty database of each backend: an SQLite file path or a PostgreSQL URL."""
    if request.param == 'sqlite':
        return str(tmp_path / 'knowledge.db')
    return new_database(request.getfixturevalue('cluster'))
