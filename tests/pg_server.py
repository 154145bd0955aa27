"""A real PostgreSQL server for the farm's tests (Debian's ``postgresql``):
the ``postgres`` and ``farm_db`` fixtures (tests/conftest.py takes them in).

The server is made with ``initdb`` in a temporary folder and run with
``pg_ctl`` on a free port (its socket in that folder, trust authentication),
once per test process; each test gets a database of its own. initdb refuses
to run as root: under root (CI's containers) the folder belongs to the
``postgres`` system user and the commands run as it (``runuser``). A missing
PostgreSQL fails the test that asks, never skips it.
"""

from __future__ import annotations

import glob
import itertools
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import pytest


def _binary(name: str) -> str:
    found = shutil.which(name) or next(iter(sorted(
        glob.glob(f"/usr/lib/postgresql/*/bin/{name}"), reverse=True)), None)
    if not found:
        pytest.fail(f"PostgreSQL's {name} not found (apt-get install postgresql): the farm's "
                    f"tests need a real server")
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class PostgresServer:
    """One PostgreSQL server in ``root``: :meth:`start`, :meth:`stop`, :meth:`url`."""

    def __init__(self) -> None:
        self.root = Path(tempfile.mkdtemp(prefix="slicerd-pg-"))
        self.user = None
        if os.getuid() == 0:
            self.user = "postgres"
            entry = pwd.getpwnam(self.user)
            os.chown(self.root, entry.pw_uid, entry.pw_gid)
        self.data = self.root / "data"
        self.port = free_port()
        self._run(_binary("initdb"), "-D", str(self.data), "-A", "trust", "-U", "slicerd",
                  "--no-sync", "-E", "UTF8")
        self._databases = itertools.count(1)

    def _run(self, *command: str) -> None:
        if self.user:
            command = ("runuser", "-u", self.user, "--", *command)
        done = subprocess.run(command, capture_output=True, text=True, cwd=self.root)
        if done.returncode != 0:
            raise AssertionError(f"{' '.join(command)}: exit {done.returncode}\n{done.stdout}"
                                 f"\n{done.stderr}\n{self.log()}")

    def log(self) -> str:
        path = self.root / "server.log"
        return path.read_text(errors="replace")[-3000:] if path.exists() else ""

    def start(self, durable: bool = False) -> None:
        """The server; ``durable``: every commit on disk (fsync, as a farm runs
        it), else without (the tests: faster, nothing survives a crash)."""
        options = (f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 "
                   f"-c max_connections=200")
        if not durable:
            options += " -c fsync=off -c synchronous_commit=off -c full_page_writes=off"
        self._run(_binary("pg_ctl"), "-D", str(self.data), "-l", str(self.root / "server.log"),
                  "-o", options, "-w", "-t", "30", "start")

    def stop(self) -> None:
        self._run(_binary("pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "stop")

    def url(self, database: str = "postgres") -> str:
        return f"postgresql://slicerd@127.0.0.1:{self.port}/{database}"

    def new_database(self) -> str:
        """A fresh database's URL."""
        import psycopg

        name = f"farm{os.getpid()}_{next(self._databases)}"
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def close(self) -> None:
        try:
            self.stop()
        except AssertionError:
            pass
        shutil.rmtree(self.root, ignore_errors=True)


@pytest.fixture(scope="session")
def postgres():
    server = PostgresServer()
    server.start()
    yield server
    server.close()


@pytest.fixture
def farm_db(postgres) -> str:
    """The URL of an empty database on the test process's server."""
    return postgres.new_database()
