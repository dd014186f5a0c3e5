"""A throwaway PostgreSQL cluster for tests and benchmarks: ``initdb`` into a new private
directory as an unprivileged user, ``pg_ctl start`` listening on a unix socket in that
directory only (or on given addresses), one database, stopped and removed at the end.

Debian's ``postgresql`` package puts its server binaries in /usr/lib/postgresql/<v>/bin.
Root may not run the server: as root, the cluster belongs to ``nobody`` (``runuser``)."""

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path
from urllib.parse import quote

BIN_GLOB = '/usr/lib/postgresql/*/bin'
START_TIMEOUT_S = 30  # [s] pg_ctl waits this long for the server to accept connections
STOP_TIMEOUT_S = 30  # [s] and for a fast shutdown
UNPRIVILEGED = 'nobody'  # the cluster's owner when we are root
DATABASE = 'paramlearn'


class ClusterError(RuntimeError):
    """The binaries are missing or the cluster could not be made or started."""


def server_binaries():
    """The directory of initdb, pg_ctl and postgres (the newest version installed), or
    ClusterError saying how to install them."""
    for directory in sorted(glob.glob(BIN_GLOB), reverse=True):
        if all(Path(directory, name).is_file() for name in ('initdb', 'pg_ctl', 'postgres')):
            return Path(directory)
    found = shutil.which('initdb')
    if found and shutil.which('pg_ctl'):
        return Path(found).parent
    raise ClusterError('the PostgreSQL server binaries are missing (Debian: apt-get install '
                       'postgresql)')


def _free_port(host='127.0.0.1'):
    with socket.socket() as probe:
        probe.bind((host, 0))
        return probe.getsockname()[1]


class ThrowawayCluster:
    """``with ThrowawayCluster() as cluster: cluster.url`` -- a new cluster and database.

    ``listen``: TCP addresses to listen on besides the unix socket ('' for none: no
    network at all); ``port``: its port (a free one by default); ``netns``: a network
    namespace to run the server in (``ip netns exec``); ``trust``: the CIDR whose TCP
    clients are let in without a password (the cluster is private to its test);
    ``durable``: the server fsyncs its writes (``fsync = on``, as a real server; the
    benchmarks' figures). A cluster with ``durable=False`` keeps every committed write
    through a kill of the server or of any client (the WAL is written at each commit,
    only not forced to the disk), and loses them only to a crash of the machine, which
    a test's throwaway cluster never outlives; its shutdown checkpoint does not wait on
    the disk (seconds on a busy disk).
    """

    def __init__(self, listen='', port=None, netns=None, trust='127.0.0.1/32', durable=True):
        self.bin = server_binaries()
        self.listen, self.netns, self.trust = listen, netns, trust
        self.durable = durable
        self.port = port or _free_port()
        self.root = self.data = self.user = None
        self._owner = None

    # ------------------------------------------------------------- life
    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.stop()
        return False

    def start(self):
        """initdb, configure, start and create the database (first start only)."""
        if self.root is None:
            self._initdb()
        command = [str(self.bin / 'pg_ctl'), 'start', '-D', str(self.data), '-w', '-t',
                   str(START_TIMEOUT_S), '-l', str(self.root / 'server.log')]
        if self.netns:
            command = ['ip', 'netns', 'exec', self.netns] + self._as_owner(command)
        else:
            command = self._as_owner(command)
        self._run(command, 'pg_ctl start')
        if not self._created:
            self._run(self._as_owner([str(self.bin / 'psql'), '-h', str(self.root), '-p',
                                      str(self.port), '-d', 'postgres', '-q', '-c',
                                      f'CREATE DATABASE {DATABASE}']), 'CREATE DATABASE')
            self._created = True
        return self

    def stop(self, remove=True):
        """Fast shutdown; with ``remove`` the cluster's directory goes too."""
        if self.root is None:
            return
        if (self.data / 'postmaster.pid').exists():
            subprocess.run(self._as_owner([str(self.bin / 'pg_ctl'), 'stop', '-D',
                                           str(self.data), '-m', 'fast', '-w', '-t',
                                           str(STOP_TIMEOUT_S)]),
                           capture_output=True, timeout=STOP_TIMEOUT_S + 5)
        if remove:
            shutil.rmtree(self.root, ignore_errors=True)
            self.root = None

    def running(self):
        return self.root is not None and (self.data / 'postmaster.pid').exists()

    # ------------------------------------------------------------- where
    @property
    def url(self):
        """postgresql://user@host:port/db on the cluster's unix socket directory."""
        return f'postgresql://{self.user}@{quote(str(self.root), safe="")}:{self.port}/{DATABASE}'

    def tcp_url(self, host):
        return f'postgresql://{self.user}@{host}:{self.port}/{DATABASE}'

    def log(self):
        path = self.root / 'server.log' if self.root else None
        return path.read_text(errors='replace') if path and path.exists() else ''

    # ------------------------------------------------------------- making
    def _initdb(self):
        root = Path(tempfile.mkdtemp(prefix='paramlearn-pg-'))
        self.root, self.data, self._created = root, root / 'data', False
        if os.geteuid() == 0:
            self._owner = pwd.getpwnam(UNPRIVILEGED)
            os.chown(root, self._owner.pw_uid, self._owner.pw_gid)
            self.user = UNPRIVILEGED
        else:
            self.user = pwd.getpwuid(os.geteuid()).pw_name
        os.chmod(root, 0o700)
        self._run(self._as_owner([str(self.bin / 'initdb'), '-D', str(self.data), '-U',
                                  self.user, '--auth=trust', '--no-sync', '-E', 'UTF8',
                                  '--no-instructions']), 'initdb')
        settings = {'listen_addresses': f"'{self.listen}'", 'port': str(self.port),
                    'unix_socket_directories': f"'{root}'",
                    'fsync': 'on' if self.durable else 'off',
                    'max_connections': '100', 'shared_buffers': "'128MB'",
                    'log_min_messages': 'warning'}
        with open(self.data / 'postgresql.conf', 'a') as conf:
            conf.writelines(f'{key} = {value}\n' for key, value in settings.items())
        with open(self.data / 'pg_hba.conf', 'w') as hba:
            hba.write('local all all trust\n')
            if self.listen:
                hba.write(f'host all all {self.trust} trust\n')

    def _as_owner(self, command):
        if self._owner is None:
            return command
        return ['runuser', '-u', self._owner.pw_name, '--'] + command

    def _run(self, command, what):
        try:
            done = subprocess.run(command, capture_output=True, text=True, cwd=self.root,
                                  timeout=START_TIMEOUT_S + 30)
        except (OSError, subprocess.TimeoutExpired) as error:
            raise ClusterError(f'{what} failed: {error}') from error
        if done.returncode != 0:
            raise ClusterError(f'{what} failed ({done.returncode}): {done.stderr.strip()} '
                               f'{self.log()[-2000:]}')
