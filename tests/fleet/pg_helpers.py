"""A throwaway PostgreSQL server for the PostgreSQL map store tests (tests/fleet/test_store_pg.py).

:class:`PgServer` runs Debian's server binaries (``/usr/lib/postgresql/<version>/bin``): ``initdb`` of a
fresh cluster (UTF-8, trust authentication for the unix socket and 127.0.0.1 only), ``pg_ctl start``
listening on 127.0.0.1 at a free port with its unix socket in the cluster's own directory, and ``pg_ctl
stop`` at the end. ``initdb`` refuses to run as root, so as root the cluster lives in a fresh directory
under the system temp dir owned by the ``postgres`` OS user (pytest's ``/tmp/pytest-of-root`` is mode 0700,
closed to that user), and the server runs as that user through ``runuser``; as any other user it lives in
the pytest tmp dir and runs as that user. Durability is off (``fsync``, ``synchronous_commit``): the tests
check the store's logic, not the disk.

The session fixture ``pg_server`` (import it into a test module: ``from pg_helpers import
pg_server_fixture  # noqa: F401``) skips with the reason when the binaries are absent (``apt-get install
-y postgresql``). ``writer_process`` is the body of the concurrent-writer test's worker processes
(importable by spawned children). ``psql`` is there for poking at a server by hand while debugging.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from roadstream.io.zenoh_session import free_loopback_port

SERVER_USER = "postgres"  # the OS user the server runs as when the tests run as root


def pg_bindir() -> Path | None:
    """The newest ``/usr/lib/postgresql/<version>/bin`` that has initdb, pg_ctl and postgres, else None."""
    found = []
    for d in glob.glob("/usr/lib/postgresql/*/bin"):
        p = Path(d)
        version = p.parent.name
        if version.isdigit() and all((p / b).is_file() for b in ("initdb", "pg_ctl", "postgres")):
            found.append((int(version), p))
    return max(found)[1] if found else None


class PgServer:
    """One PostgreSQL cluster on 127.0.0.1:``port``; ``url(db)`` to connect, ``stop()`` (idempotent)."""

    def __init__(self, bindir: Path, workdir: Path) -> None:
        self.bindir = bindir
        self.root = geteuid() == 0
        if self.root:
            try:
                pw = pwd.getpwnam(SERVER_USER)
            except KeyError:
                raise RuntimeError(f"running as root and there is no {SERVER_USER!r} OS user to run the "
                                   "server as (initdb refuses root); the postgresql package creates it"
                                   ) from None
            self.base = Path(tempfile.mkdtemp(prefix="roadstream-pg-"))
            os.chown(self.base, pw.pw_uid, pw.pw_gid)
        else:
            self.base = workdir
        self.data = self.base / "data"
        self.sock = self.base / "sock"
        self.log = self.base / "server.log"
        self.port = free_loopback_port()
        self.user = "roadstream"
        self._started = False
        self._run(["mkdir", "-p", str(self.sock)])
        self._run([str(bindir / "initdb"), "-D", str(self.data), "-U", self.user, "-E", "UTF8", "--locale=C",
                   "-A", "trust", "--no-sync"])
        # loopback only: the unix socket (in our own directory) and 127.0.0.1, nothing else
        hba = self.data / "pg_hba.conf"
        hba.write_text("local all all trust\nhost all all 127.0.0.1/32 trust\n")
        if self.root:
            st = self.data.stat()
            os.chown(hba, st.st_uid, st.st_gid)
        opts = (f"-c listen_addresses=127.0.0.1 -c port={self.port} -c unix_socket_directories={self.sock} "
                "-c fsync=off -c synchronous_commit=off -c full_page_writes=off -c max_connections=40 "
                "-c shared_buffers=32MB")
        self._run([str(bindir / "pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-o", opts, "-w",
                   "-t", "60", "start"])
        self._started = True

    def _run(self, cmd: list[str]) -> str:
        if self.root:
            cmd = ["runuser", "-u", SERVER_USER, "--", *cmd]
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
        if p.returncode != 0:
            log = self.log.read_text()[-2000:] if self.log.exists() else ""
            raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}: {p.stderr[-2000:]}{log}")
        return p.stdout

    def url(self, db: str = "postgres") -> str:
        return f"postgresql://{self.user}@127.0.0.1:{self.port}/{db}"

    def psql(self, sql: str, db: str = "postgres") -> str:
        """Run SQL with the server's own psql (as the test user, over TCP)."""
        p = subprocess.run([str(self.bindir / "psql"), "-X", "-q", "-At", "-v", "ON_ERROR_STOP=1",
                            "-d", self.url(db), "-c", sql], capture_output=True, text=True, timeout=60,
                           check=False)
        if p.returncode != 0:
            raise RuntimeError(f"psql {sql!r}: {p.stderr}")
        return p.stdout

    def restart(self) -> None:
        """``pg_ctl restart -m fast``: every client connection is cut."""
        self._run([str(self.bindir / "pg_ctl"), "-D", str(self.data), "-l", str(self.log), "-m", "fast", "-w",
                   "-t", "60", "restart"])

    def stop(self) -> None:
        if self._started:
            self._started = False
            try:
                self._run([str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "-t", "30",
                           "stop"])
            except (RuntimeError, subprocess.TimeoutExpired):
                self._run([str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "stop"])
        if self.root:
            shutil.rmtree(self.base, ignore_errors=True)


def geteuid() -> int:
    return os.geteuid() if hasattr(os, "geteuid") else -1


@pytest.fixture(scope="session", name="pg_server")
def pg_server_fixture(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PgServer]:
    """A PostgreSQL server for the session (skips when Debian's postgresql package is not installed)."""
    bindir = pg_bindir()
    if bindir is None:
        pytest.skip("PostgreSQL server binaries not found under /usr/lib/postgresql/*/bin "
                    "(apt-get install -y postgresql)")
    server = PgServer(bindir, tmp_path_factory.mktemp("pg"))
    try:
        yield server
    finally:
        server.stop()


# ---- the concurrent-writer test's worker ---------------------------------------------------------
def cache_view(cells: Any) -> list[tuple[Any, ...]]:
    """A map's segments with their sums and vehicle sums, exactly (to compare two stores' maps in memory)."""
    return [(c.key, c.passes, sorted(c.vehicles), c.sw, c.swx, c.swxx, c.sc, c.sclg, list(c.votes), c.trimmed,
             c.first_ns, c.last_ns, sorted((v, vc.to_row()) for v, vc in c.contribs.items())) for c in cells]


def writer_process(url: str, schema: str, batches: list[list[Any]], barrier: Any, out: Any) -> None:
    """Open the store, wait for the other writers, ingest ``batches`` one call each, wait until every writer
    is done and refresh; put ("ok", statuses, (vehicle, key) of the passes it fused, retries, its map)."""
    from roadstream.fleet.store import open_store

    try:
        with open_store(url, schema=schema) as st:
            barrier.wait(timeout=60)
            statuses: list[str] = []
            fused: list[tuple[str, str]] = []
            for batch in batches:
                for item, r in zip(batch, st.ingest(batch), strict=True):
                    statuses.append(r.status)
                    if r.status == "fused":
                        fused.append((item[0], str(r.key)))
            barrier.wait(timeout=60)
            st.refresh()  # its map in memory, made of its own commits and incremental catch-ups
            out.put(("ok", statuses, fused, st.stats()["retries"], cache_view(st.cells())))
    except BaseException as exc:  # noqa: BLE001 - reported to the test, which fails on it
        out.put(("error", f"{type(exc).__name__}: {exc}", [], 0, []))
