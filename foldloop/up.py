"""``foldloop up``: the whole system on one machine, as child processes of one command.

The web app, N simulator workers, the learner and (optionally) the simulated annotator each
run as their own ``foldloop`` process, exactly as they would on separate machines: they share
nothing but the store. This module only supervises them:

- every line a child prints comes out prefixed with its name (``worker-0 | ...``);
- a child that exits with an error is restarted after a backoff (1 s, 2 s, 4 s, ...), at most
  ``max_restarts`` times in a row (a child that ran for ``STABLE_SECONDS`` starts counting
  afresh); then the supervisor says why it gave up (exit code and the child's last lines) and
  lets the others go on. A child that exits 0 has finished and is not restarted;
- Ctrl-C or SIGTERM stops them all: SIGINT first (each command finishes or gives back what it
  holds), SIGTERM after a grace period, SIGKILL last. Each child runs in its own process group,
  so the supervisor decides the order and a signal reaches whatever a child started itself.
  (Killed with SIGKILL, the supervisor cannot stop them: stop it with Ctrl-C or SIGTERM.)
"""

from __future__ import annotations

import collections
import logging
import os
import secrets
import shutil
import signal
import shlex
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import IO

import click

from store.enums import GarmentCategory

log = logging.getLogger(__name__)

STABLE_SECONDS = 60.0  # a child that ran this long before crashing gets a fresh restart budget
TAIL_LINES = 5  # of a child's output, quoted when giving up on it
ANNOTATOR_USER = "sim-annotator"


@dataclass(frozen=True)
class Child:
    """A command to keep running: its name (the log prefix), argv, extra environment, and the
    (host, port) that must accept connections before it starts (a client of the web app waits
    for it, as a person would, instead of crashing through its restarts while it starts)."""

    name: str
    argv: Sequence[str]
    env: dict[str, str] = field(default_factory=dict)
    wait_for: tuple[str, int] | None = None

    def ready(self) -> bool:
        if self.wait_for is None:
            return True
        try:
            with socket.create_connection(self.wait_for, timeout=0.5):
                return True
        except OSError:
            return False


@dataclass
class _Running:
    child: Child
    process: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    restarts: int = 0  # consecutive restarts after crashes
    start_at: float | None = 0.0  # when the child is due to start (again); None: not to be started
    tail: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=TAIL_LINES))
    reader: threading.Thread | None = None


class Supervisor:
    """Runs ``children``, prefixes their output onto ``out``, restarts crashed ones and stops
    them all when ``stop()`` is called (from a signal handler or another thread)."""

    def __init__(self, children: Sequence[Child], *, max_restarts: int = 3, backoff: float = 1.0,
                 grace: float = 20.0, out: IO[str] | None = None) -> None:
        names = [child.name for child in children]
        if len(set(names)) != len(names):
            raise ValueError(f"child names must differ: {names}")
        self.max_restarts = max_restarts
        self.backoff = backoff
        self.grace = grace
        self.out = out or sys.stdout
        self.width = max((len(name) for name in names), default=0)
        self.running = [_Running(child) for child in children]
        self.gave_up: list[str] = []
        self._stopping = threading.Event()
        self._lock = threading.Lock()

    # ---- output ----------------------------------------------------------------------------
    def say(self, name: str, line: str) -> None:
        """One prefixed line; when the output is gone (a closed pipe) lines are dropped, so
        stopping the children never fails for want of somewhere to say so."""
        with self._lock:
            try:
                self.out.write(f"{name:<{self.width}} | {line}\n")
                self.out.flush()
            except (OSError, ValueError):
                pass

    def _pump(self, entry: _Running, stream: IO[bytes]) -> None:
        for raw in stream:
            line = raw.decode(errors="replace").rstrip("\n")
            entry.tail.append(line)
            self.say(entry.child.name, line)
        stream.close()

    # ---- lifecycle -------------------------------------------------------------------------
    def _start(self, entry: _Running) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **entry.child.env}
        entry.process = subprocess.Popen(
            list(entry.child.argv), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
            env=env, start_new_session=True,
        )
        entry.started, entry.start_at = time.monotonic(), None
        entry.tail.clear()  # the last lines quoted on giving up are this run's
        assert entry.process.stdout is not None
        entry.reader = threading.Thread(target=self._pump, args=(entry, entry.process.stdout), daemon=True,
                                        name=f"output-{entry.child.name}")
        entry.reader.start()
        self.say("up", f"started {entry.child.name} (pid {entry.process.pid}): {' '.join(entry.child.argv)}")

    def _exited(self, entry: _Running, code: int) -> None:
        """Decide what happens to a child that exited on its own."""
        assert entry.reader is not None
        entry.reader.join(timeout=5)  # its last lines first
        entry.process = None
        if code == 0:
            self.say("up", f"{entry.child.name} finished")
            return
        if time.monotonic() - entry.started >= STABLE_SECONDS:
            entry.restarts = 0
        if entry.restarts >= self.max_restarts:
            last = " / ".join(entry.tail) or "(no output)"
            self.gave_up.append(entry.child.name)
            self.say("up", f"giving up on {entry.child.name}: it exited with code {code} "
                           f"{entry.restarts + 1} times in a row; its last lines: {last}")
            return
        delay = self.backoff * 2 ** entry.restarts
        entry.restarts += 1
        entry.start_at = time.monotonic() + delay
        self.say("up", f"{entry.child.name} exited with code {code}; restart {entry.restarts}/{self.max_restarts} "
                       f"in {delay:.1f} s")

    def run(self, poll: float = 0.2) -> int:
        """Run until stopped or until no child is left; 1 when any child was given up on."""
        try:
            while not self._stopping.is_set():
                now = time.monotonic()
                for entry in self.running:
                    if entry.process is not None and (code := entry.process.poll()) is not None:
                        self._exited(entry, code)
                    elif entry.process is None and entry.start_at is not None and now >= entry.start_at \
                            and entry.child.ready():
                        self._start(entry)
                if all(entry.process is None and entry.start_at is None for entry in self.running):
                    break
                self._stopping.wait(poll)
        finally:
            self._stop_all()
        return 1 if self.gave_up else 0

    def stop(self) -> None:
        self._stopping.set()

    def _stop_all(self) -> None:
        """SIGINT to every child's group, then SIGTERM, then SIGKILL, each after ``grace`` s."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            alive = [entry for entry in self.running if entry.process is not None and entry.process.poll() is None]
            if not alive:
                break
            self.say("up", f"stopping {', '.join(entry.child.name for entry in alive)} ({sig.name})")
            for entry in alive:
                assert entry.process is not None
                try:
                    os.killpg(entry.process.pid, sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + self.grace
            for entry in alive:
                assert entry.process is not None
                try:
                    entry.process.wait(timeout=max(deadline - time.monotonic(), 0.01))
                except subprocess.TimeoutExpired:
                    pass
        for entry in self.running:
            if entry.process is not None:
                entry.process.wait()
            if entry.reader is not None:
                entry.reader.join(timeout=5)


def foldloop_command() -> list[str]:
    """How to run ``foldloop`` itself: the console script beside this Python, else the module."""
    script = shutil.which("foldloop", path=os.path.dirname(sys.executable)) or shutil.which("foldloop")
    return [script] if script else [sys.executable, "-c", "from foldloop.cli import main; main()"]


@dataclass(frozen=True)
class UpConfig:
    """What runs: ``workers`` simulator workers, the learner for ``category`` and the web app on
    ``host:port`` (the simulated annotator runs when ``children`` is given its token); ``*_args``
    are extra options of each role's own command (``foldloop worker --help`` and so on), passed
    through unchanged."""

    workers: int = 1
    category: str = "long_sleeve"
    host: str = "127.0.0.1"
    port: int = 5000
    viser_port: int = 8080
    worker_args: Sequence[str] = ()
    learner_args: Sequence[str] = ()
    annotator_args: Sequence[str] = ()


def children(config: UpConfig, annotator_token: str | None = None) -> list[Child]:
    """The processes of the whole system, each the same command a lab would run on its own."""
    foldloop = foldloop_command()
    listed = [Child("web", [*foldloop, "web", "--host", config.host, "--port", str(config.port),
                            "--viser-port", str(config.viser_port)])]
    listed += [Child(f"worker-{i}", [*foldloop, "worker", "--backend", "sim", *config.worker_args])
               for i in range(config.workers)]
    listed.append(Child("learner", [*foldloop, "learner", "--category", config.category, *config.learner_args]))
    if annotator_token is not None:
        url = f"http://{config.host}:{config.port}"
        listed.append(Child("annotator", [*foldloop, "annotate-sim", "--url", url, *config.annotator_args],
                            env={"FOLDLOOP_API_TOKEN": annotator_token}, wait_for=(config.host, config.port)))
    return listed


# the first-run checkpoint of ``--prepare``: tiny UFONet on a few expert episodes, a few minutes
FIRST_PRETRAIN = ("--config", "tiny", "--episodes", "6", "--steps", "200", "--minutes", "2", "--eval-episodes", "0",
                  "--fling-states", "8", "--fling-pairs", "4")
FIRST_ROUND_EPISODES = 100  # about 40 minutes of samples for one worker: time to annotate


def prepare_store(db, category: str, say: Callable[[str], None]) -> None:  # noqa: ANN001 - store.db.Database
    """Make a fresh store ready to run: a tiny stage-1 checkpoint for ``category`` when it has
    none yet (then reused), and a collection round of the category when none is running. Each
    is the command an operator would type, run in the foreground (with its progress bar)."""
    from sqlalchemy import select

    from store.checkpoints import current_checkpoint
    from store.enums import GarmentCategory, RoundPolicy, RoundStatus
    from store.models import CollectionRound

    foldloop = foldloop_command()
    garment_category = GarmentCategory(category)
    if current_checkpoint(db, garment_category) is None:
        say(f"no {category} checkpoint yet: pretraining a tiny one on expert episodes (once, a few minutes)")
        _step([*foldloop, "pretrain", "--category", category, *FIRST_PRETRAIN])
    with db.session() as session:
        running = session.scalar(select(CollectionRound.id).where(
            CollectionRound.category == garment_category, CollectionRound.status == RoundStatus.running,
            CollectionRound.policy == RoundPolicy.checkpoint).limit(1))
    if running is None:
        _step([*foldloop, "rounds", "start", "--category", category, "--episodes", str(FIRST_ROUND_EPISODES)])
    else:
        say(f"round {running} is running; workers go on with it")


def annotator_token(db) -> tuple[int, str]:  # noqa: ANN001 - store.db.Database, imported lazily
    """A fresh API token for the simulated annotator's account (created once, random password)."""
    from store import accounts
    from store.enums import Role
    from store.errors import NotFound

    try:
        accounts.get_user(db, ANNOTATOR_USER)
    except NotFound:
        accounts.create_user(db, ANNOTATOR_USER, secrets.token_urlsafe(16), Role.annotator, actor="up")
    token, plaintext = accounts.create_token(db, ANNOTATOR_USER, f"foldloop up {time.strftime('%Y-%m-%d %H:%M')}",
                                             actor="up")
    return token.id, plaintext


def install_stop_signals(stop: Callable[[], None]) -> None:
    """Ctrl-C and SIGTERM stop the supervisor (and through it every child)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda _signum, _frame: stop())


def _step(argv: list[str]) -> None:
    """Run one preparation command in the foreground; its failure stops ``up`` with one line."""
    code = subprocess.run(argv).returncode
    if code:
        raise click.ClickException(f"'foldloop {' '.join(argv[len(foldloop_command()):])}' failed (exit {code})")


def _split(_context: click.Context, _parameter: click.Parameter, value: str) -> list[str]:
    try:
        return shlex.split(value)
    except ValueError as error:
        raise click.BadParameter(str(error)) from None


@click.command()
@click.option("--workers", type=click.IntRange(0, 64), default=1, show_default=True, help="Simulator workers.")
@click.option("--with-sim-annotator", is_flag=True, help="Also run the simulated annotator against the web app.")
@click.option("--category", type=click.Choice([c.value for c in GarmentCategory]), default="long_sleeve",
              show_default=True, help="The garment category the learner fine-tunes.")
@click.option("--host", default="127.0.0.1", show_default=True, help="Where the web app listens.")
@click.option("--port", default=5000, show_default=True, type=click.IntRange(1, 65535))
@click.option("--viser-port", default=8080, show_default=True, type=click.IntRange(0, 65535))
@click.option("--worker-args", default="", callback=_split, help="Extra options of each 'foldloop worker'.")
@click.option("--learner-args", default="", callback=_split, help="Extra options of 'foldloop learner'.")
@click.option("--annotator-args", default="", callback=_split, help="Extra options of 'foldloop annotate-sim'.")
@click.option("--max-restarts", type=click.IntRange(0, 100), default=3, show_default=True,
              help="Restarts in a row after which a crashing child is given up on.")
@click.option("--prepare", is_flag=True,
              help="First pretrain a tiny checkpoint if the category has none, and start a round if none runs.")
def up(workers: int, with_sim_annotator: bool, category: str, host: str, port: int, viser_port: int,
       worker_args: list[str], learner_args: list[str], annotator_args: list[str], max_restarts: int,
       prepare: bool) -> None:
    """Run the web app, N simulator workers and the learner (and the simulated annotator) as
    child processes on this machine; Ctrl-C stops them all."""
    from store.db import open_database

    config = UpConfig(workers, category, host, port, viser_port, worker_args, learner_args, annotator_args)
    database = open_database()
    if prepare:
        prepare_store(database, category, lambda line: click.echo(f"up | {line}"))
    token_id, token = annotator_token(database) if with_sim_annotator else (None, None)
    supervisor = Supervisor(children(config, token), max_restarts=max_restarts)
    install_stop_signals(supervisor.stop)
    try:
        code = supervisor.run()
    finally:
        if token_id is not None:
            from store.accounts import revoke_token

            revoke_token(database, token_id, actor="up")  # the token lives as long as this run
    if code:
        raise click.ClickException(f"gave up on {', '.join(supervisor.gave_up)}; see the lines above")
