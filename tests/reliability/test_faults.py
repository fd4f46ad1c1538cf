"""Faults: the web server killed with SIGKILL mid-submit, the database unreachable, the blob
store unwritable.

- ``foldloop web`` runs as a real process on PostgreSQL; HTTP annotator clients work through
  it and resend a request whose connection dropped, with the same idempotency keys (lease and
  submit). The server is killed ``KILLS`` times (x FOLDLOOP_RELIABILITY_SCALE), each time at a
  random moment within 60 ms after a submit went on the wire, and started again. Afterwards:
  exactly one annotation per acknowledged submit, none unacknowledged beyond those the kills
  cut off, and no live lease left behind.
- A PostgreSQL server of the test's own (a throwaway cluster on a free port, never the shared
  one on 5432) stopped with ``pg_ctl stop -m fast`` and started again while HTTP annotators
  work: requests answer 503 with a JSON message while it is down (never a traceback), the app
  reconnects by itself when it is back (pool pre-ping), and nothing acknowledged is lost.
- The database behind a TCP relay that the test cuts (the network gone, the server up): the
  same 503 answers and the same reconnection.
- A read-only blob folder: logging a sample fails with a clear error and writes no row.
"""

from __future__ import annotations

import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from factories import make_accounts, make_garment, make_samples
from reliability.world import scaled
from sqlalchemy import create_engine, func, select, text

from bench.http_annotation import AnnotatorClient, Tally, audit, run_clients, serve
from store.accounts import create_token
from store.blobs import LocalBlobStore
from store.db import Database
from store.enums import LeaseStatus
from store.models import Lease, Sample

KILLS = 3
CLIENTS = 3
ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class WebProcess:
    """``foldloop web`` on a port of its own, started again after each kill."""

    def __init__(self, database_url: str, blob_dir: Path, port: int, log: Path) -> None:
        self.port, self.log = port, log
        self.env = {**os.environ, "FOLDLOOP_DATABASE_URL": database_url, "FOLDLOOP_BLOB_DIR": str(blob_dir),
                    "FOLDLOOP_SECRET_KEY": "faults", "FOLDLOOP_GOLD_RATE": "0"}
        self.process: subprocess.Popen | None = None

    def start(self, tries: int = 3) -> None:
        """Start it and wait until it accepts connections; a start that fails (the port not
        yet free after the kill) is tried again."""
        for _ in range(tries):
            with self.log.open("ab") as log:
                self.process = subprocess.Popen(
                    [str(Path(sys.executable).parent / "foldloop"), "web", "--no-viewer", "--port", str(self.port),
                     "--threads", "8"], cwd=ROOT, env=self.env, stdout=log, stderr=log)
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and self.process.poll() is None:
                try:
                    with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                        return
                except OSError:
                    time.sleep(0.1)
            self.stop()
            time.sleep(1.0)
        raise AssertionError(f"foldloop web did not start; its log ends: {self.log.read_text()[-800:]}")

    def kill(self) -> None:
        assert self.process is not None
        self.process.send_signal(signal.SIGKILL)
        self.process.wait()

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)


def test_sigkill_mid_submit_loses_and_duplicates_nothing(tmp_path, request):
    from conftest import make_database

    db = make_database("postgresql", tmp_path, request)
    kills = scaled(KILLS)
    cycles = 2 * kills + 2
    accounts = make_accounts(db, annotators=CLIENTS)
    blob_dir = tmp_path / "blobs"
    make_samples(db, LocalBlobStore(blob_dir), CLIENTS * cycles, points=400)
    tokens = [create_token(db, user.username, "faults")[1] for user in accounts.annotators]
    server = WebProcess(db.url, blob_dir, _free_port(), tmp_path / "web.log")
    server.start()
    in_submit, finished = threading.Event(), threading.Event()
    killed: list[float] = []
    trouble: list[BaseException] = []

    def killer() -> None:
        rng = random.Random(18)
        try:
            for _ in range(kills):
                in_submit.clear()
                if not in_submit.wait(timeout=120) or finished.is_set():
                    return
                time.sleep(rng.uniform(0.0, 0.06))  # somewhere in the submit: parsing, checking, committing, replying
                server.kill()
                killed.append(time.monotonic())
                server.start()
        except BaseException as error:  # noqa: BLE001 - reported by the test below
            trouble.append(error)

    chaos = threading.Thread(target=killer)
    chaos.start()
    tally = Tally()
    try:
        run_clients(server.port, tokens, cycles, tally, patience_s=150.0, in_submit=in_submit)
    finally:
        finished.set()
        in_submit.set()
        chaos.join()
        server.stop()

    result = audit(db, tally)
    with db.session() as session:
        live = session.scalar(select(func.count(Lease.id)).where(Lease.status == LeaseStatus.live))
        room = session.scalar(select(func.sum(Sample.leases_live)))
    print(f"\nSIGKILL x{len(killed)}: {tally.cycles} cycles, {result}, live leases {live}, errors {dict(tally.errors)}")
    assert not trouble, trouble
    assert len(killed) == kills
    assert tally.cycles == CLIENTS * cycles
    assert not any(kind.startswith("5") for kind in tally.errors), tally.errors
    assert result.lost == 0 and result.duplicated == 0
    assert result.annotations == result.acknowledged == CLIENTS * cycles  # one annotation per acknowledged submit
    assert live == 0 and room == 0  # no orphaned lease: a lease whose reply was lost was granted again
    db.dispose()


# the PostgreSQL server binaries (initdb, pg_ctl), newest version first
PG_BINS = sorted(Path("/usr/lib/postgresql").glob("*/bin"), key=lambda path: int(path.parent.name), reverse=True)


class ThrowawayPostgres:
    """A PostgreSQL cluster of the test's own in a temporary folder, on a free loopback port,
    that the test may stop and start (the shared server on 5432 serves other tests). As root
    (these machines) the server runs as the ``postgres`` user, since PostgreSQL refuses root."""

    def __init__(self, bin_dir: Path) -> None:
        self.bin_dir, self.port = bin_dir, _free_port()
        self.folder = Path(tempfile.mkdtemp(prefix="foldloop-pg-"))  # not under pytest's root-only tmp
        self.data, self.log = self.folder / "data", self.folder / "server.log"
        self.as_server = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self.as_server:
            shutil.chown(self.folder, "postgres")
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "--auth=trust", "--no-locale", "-E", "UTF8")

    def _run(self, tool: str, *args: str) -> None:
        done = subprocess.run([*self.as_server, str(self.bin_dir / tool), *args], capture_output=True, text=True,
                              timeout=180)
        assert done.returncode == 0, f"{tool} failed: {done.stdout[-600:]} {done.stderr[-600:]}"

    def start(self) -> None:
        options = f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1 -c fsync=off"
        self._run("pg_ctl", "start", "-w", "-t", "120", "-D", str(self.data), "-l", str(self.log), "-o", options)

    def stop(self) -> None:
        self._run("pg_ctl", "stop", "-w", "-t", "120", "-m", "fast", "-D", str(self.data))

    def url(self, database: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def remove(self) -> None:
        if (self.data / "postmaster.pid").exists():
            self.stop()
        shutil.rmtree(self.folder, ignore_errors=True)


@pytest.fixture
def own_postgres() -> Iterator[ThrowawayPostgres]:
    """A migrated ``foldloop`` database on a PostgreSQL server of this test's own."""
    if not PG_BINS or not (PG_BINS[0] / "pg_ctl").exists():
        pytest.skip("no PostgreSQL server binaries under /usr/lib/postgresql/*/bin; the relay test stands in")
    server = ThrowawayPostgres(PG_BINS[0])
    try:
        server.start()
        admin = create_engine(server.url("postgres"), isolation_level="AUTOCOMMIT")
        with admin.connect() as connection:
            connection.execute(text('CREATE DATABASE "foldloop"'))
        admin.dispose()
        from store.migrate import upgrade

        upgrade(server.url("foldloop"))
        yield server
    finally:
        server.remove()


def test_postgres_restart_under_load_gives_503_json_and_loses_nothing(own_postgres, tmp_path):
    from app import create_app

    url = own_postgres.url("foldloop")
    db = Database(url)
    cycles = scaled(2)  # the restart waits for the first finished cycle, so most of the 6 run across it
    accounts = make_accounts(db, annotators=CLIENTS)
    app = create_app({"DATABASE_URL": url, "BLOB_DIR": str(tmp_path / "blobs"), "SECRET_KEY": "faults",
                      "GOLD_RATE": 0.0})
    make_samples(db, app.extensions["foldloop.store"][1], CLIENTS * cycles, points=400)
    tokens = [create_token(db, user.username, "faults")[1] for user in accounts.annotators]
    server = serve(app)
    port = server.effective_port
    tally, probe_tally = Tally(), Tally()
    probe = AnnotatorClient(port, tokens[0], probe_tally)
    while_down: list[tuple[int, object]] = []
    trouble: list[BaseException] = []

    def restarter() -> None:
        try:
            deadline = time.monotonic() + 300
            while tally.cycles < 1 and time.monotonic() < deadline:  # the clients are well under way
                time.sleep(0.05)
            own_postgres.stop()
            while_down.extend(probe.call(method, path, body) for method, path, body in (
                ("GET", "/api/progress", None), ("GET", "/api/whoami", None), ("POST", "/api/lease", {})))
            own_postgres.start()
        except BaseException as error:  # noqa: BLE001 - reported by the test below
            trouble.append(error)

    chaos = threading.Thread(target=restarter)
    chaos.start()
    try:
        run_clients(port, tokens, cycles, tally, patience_s=30.0)
    finally:
        chaos.join()
        after_restart = probe.call("GET", "/api/progress")
        server.close()
        app.extensions["foldloop.store"][0].dispose()
    result = audit(db, tally)
    db.dispose()
    print(f"\nPostgreSQL restart: {tally.cycles} cycles, {result}, errors {dict(tally.errors)}, while down {while_down}")
    assert not trouble, trouble
    assert [status for status, _ in while_down] == [503, 503, 503]
    assert all("database is unavailable" in reply["error"] for _, reply in while_down)  # JSON saying what is wrong
    assert after_restart[0] == 200  # the app reconnected by itself
    assert tally.cycles == CLIENTS * cycles  # every client finished its cycles after the restart
    assert not any(kind == "500" for kind in tally.errors), tally.errors
    assert result.lost == 0 and result.duplicated == 0
    assert result.samples_with_two_live_leases == 0 and result.room_mismatches == 0


class Relay:
    """A TCP relay on loopback in front of PostgreSQL that the test can cut and restore."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = self.listener.getsockname()[1]
        self.up = threading.Event()
        self.up.set()
        self.connections: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            if not self.up.is_set():
                client.close()
                continue
            upstream = socket.create_connection(self.target)
            self.connections += [client, upstream]
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pipe, args=(source, sink), daemon=True).start()

    @staticmethod
    def _pipe(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            for end in (source, sink):
                try:
                    end.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def cut(self) -> None:
        self.up.clear()
        for connection in self.connections:
            try:
                connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self.connections = []

    def restore(self) -> None:
        self.up.set()

    def close(self) -> None:
        self.cut()
        self.listener.close()


def test_database_down_gives_503_json_and_the_app_reconnects(tmp_path, request):
    from conftest import make_database

    from app import create_app

    db = make_database("postgresql", tmp_path, request)
    make_accounts(db)
    _, token = create_token(db, "annotator0", "faults")
    url = db.url
    host_port = url.split("@", 1)[1].split("/", 1)[0]
    host, port = host_port.rsplit(":", 1)
    relay = Relay((host, int(port)))
    relayed = url.replace(host_port, f"127.0.0.1:{relay.port}")
    app = create_app({"TESTING": True, "DATABASE_URL": relayed, "BLOB_DIR": str(tmp_path / "blobs"),
                      "SECRET_KEY": "faults"})
    client = app.test_client()
    headers = {"Authorization": f"Bearer {token}"}
    try:
        assert client.get("/api/progress", headers=headers).status_code == 200
        relay.cut()
        for _ in range(3):
            response = client.get("/api/progress", headers=headers)
            assert response.status_code == 503, response.get_data(as_text=True)[:300]
            assert "database" in response.get_json()["error"]
            assert response.headers["Retry-After"]
        page = client.get("/operate/", headers=headers)
        assert page.status_code == 503 and b"Traceback" not in page.data
        relay.restore()
        assert client.get("/api/progress", headers=headers).status_code == 200  # reconnected by itself
    finally:
        relay.close()
        app.extensions["foldloop.store"][0].dispose()
        db.dispose()


def test_unwritable_blob_store_gives_a_clear_error_and_writes_no_row(db, tmp_path):
    """The blob folder turned into something no write can go through (a file where the
    folder was: unlike a read-only folder, that holds for root too, as on these machines)."""
    garment = make_garment(db)
    make_samples(db, LocalBlobStore(tmp_path / "blobs"), 1, points=300, garment=garment)
    with db.session() as session:
        before = session.scalar(select(func.count(Sample.id)))
    broken = LocalBlobStore(tmp_path / "broken")  # its folder is made at its first write
    (tmp_path / "broken").write_text("not a folder")
    with pytest.raises(OSError) as raised:
        make_samples(db, broken, 1, points=300, seed=5, garment=garment)
    assert str(tmp_path / "broken") in str(raised.value)  # the error says where it could not write
    with db.session() as session:
        assert session.scalar(select(func.count(Sample.id))) == before  # no row names a missing blob
