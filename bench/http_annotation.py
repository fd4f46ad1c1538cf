"""Throughput of the annotation path over real HTTP: 1, 8 and 32 annotator clients against the
served app (waitress, real sockets) on SQLite and PostgreSQL.

Each client does what the annotation page does for a fling sample: lease (with an idempotency
key), fetch the sample, one 3D-view update per judgement (the page shows each comparison's
pairs), submit (retried with the same idempotency key if the connection drops). Printed per
database and client count: cycles/s, p50/p99 per endpoint; against two baselines from the same
run: ``GET /api/whoami`` (the HTTP overhead) and the store's own lease+submit cycles/s with as
many client processes (``bench.store_throughput.measure``, no HTTP).

    .venv/bin/python -m bench.http_annotation [--cycles 6] [--clients 1,8,32] [--databases sqlite,postgresql]
        [--threads 8] [--profile 25]

``--profile N`` runs cProfile in every server thread around each request and prints the N
functions with the most cumulative time over all requests, to say where the server's time goes.

The load test of tests/reliability drives the same clients (``annotate``) and checks the
store afterwards with ``audit``.
"""

from __future__ import annotations

import argparse
import cProfile
import http.client
import json
import logging
import os
import pstats
import sys
import tempfile
import threading
import time
import uuid
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import event, func, select
from waitress.server import create_server

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.append(str(ROOT / "tests"))  # after the root, so tests/app never shadows app

from store.db import Database  # noqa: E402
from store.enums import LeaseStatus  # noqa: E402
from store.models import Annotation, Lease, Sample  # noqa: E402

PATIENCE_S = 2.0  # how long a client keeps resending a request whose connection dropped


@dataclass
class Tally:
    """What the clients saw: latency per endpoint, acknowledged annotations, errors by kind."""

    seconds: dict[str, list[float]] = field(default_factory=dict)
    acknowledged: list[tuple[int, int]] = field(default_factory=list)  # (annotation id, sample id)
    errors: Counter[str] = field(default_factory=Counter)
    cycles: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def add(self, endpoint: str, seconds: float) -> None:
        with self.lock:
            self.seconds.setdefault(endpoint, []).append(seconds)

    def merge_errors(self, kind: str) -> None:
        with self.lock:
            self.errors[kind] += 1


class AnnotatorClient:
    """One annotator's keep-alive HTTP connection with their API token. A dropped connection
    is reopened and the request sent again for up to ``patience_s`` (requests that change state
    carry idempotency keys, so a resent one is harmless). ``in_submit`` is set while a submit
    is on the wire (the fault test kills the server then)."""

    def __init__(self, port: int, token: str, tally: Tally, patience_s: float = PATIENCE_S,
                 in_submit: threading.Event | None = None) -> None:
        self.port, self.tally, self.patience_s, self.in_submit = port, tally, patience_s, in_submit
        self.headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/json"}
        self.connection = http.client.HTTPConnection("127.0.0.1", port, timeout=60)

    def call(self, method: str, path: str, body: dict | None = None, endpoint: str | None = None,
             **headers: str) -> tuple[int, Any]:
        payload = None if body is None else json.dumps(body)
        deadline = time.monotonic() + self.patience_s
        while True:
            start = time.perf_counter()
            try:
                if self.in_submit is not None and path == "/api/submit":
                    self.in_submit.set()
                self.connection.request(method, path, body=payload, headers={**self.headers, **headers})
                response = self.connection.getresponse()
                data = response.read()
            except (ConnectionError, http.client.HTTPException, TimeoutError, OSError):
                self.tally.merge_errors("connection")
                self.connection.close()
                self.connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=60)
                if time.monotonic() > deadline:
                    raise ConnectionError(f"{method} {path}: no answer within {self.patience_s} s") from None
                time.sleep(0.1)
                continue
            self.tally.add(endpoint or path.split("?")[0], time.perf_counter() - start)
            if response.status >= 500:
                self.tally.merge_errors(f"{response.status}")
            return response.status, json.loads(data) if data else None


def annotate(client: AnnotatorClient, cycles: int, *, view: str | None = None, patience_s: float = 20.0) -> None:
    """``cycles`` lease -> sample -> judgements -> submit cycles, as the annotation page runs them."""
    done, waited_since = 0, None
    while done < cycles:
        key = uuid.uuid4().hex
        status, reply = client.call("POST", "/api/lease", {"idempotency_key": key, **({"view": view} if view else {})})
        grant = (reply or {}).get("lease") if status == 200 else None
        if grant is None:  # the queue is empty for now: the worker is still logging samples
            waited_since = waited_since or time.monotonic()
            if time.monotonic() - waited_since > patience_s:
                return
            time.sleep(0.05)
            continue
        waited_since = None
        status, sample = client.call("GET", "/api/sample?arrays=xyz,rgb", **{"X-Lease-Token": grant["token"]})
        if status != 200:
            client.tally.merge_errors(f"sample {status}")
            continue
        comparisons = []
        for question in sample["comparisons"]:
            if view:
                overlay = {"pairs": [{"name": "A", "xyz": question["first"]["xyz"]},
                                     {"name": "B", "xyz": question["second"]["xyz"]}]}
                client.call("POST", f"/api/view/{view}", {"token": grant["token"], "overlay": overlay},
                            endpoint="/api/view (judgement)")
            comparisons.append({"first": question["first"], "second": question["second"], "label": "first_better",
                                "shown_first": question["shown_first"], "source": "ranking"})
        answer = {"action": "fling", "action_points": sample["suggested_points"]["fling"],
                  "comparisons": comparisons, "best_vs_all": True, "seconds_spent": 3.0}
        body = {"token": grant["token"], "idempotency_key": key, "annotation": answer}
        status, reply = client.call("POST", "/api/submit", body)
        if status == 200:
            with client.tally.lock:
                client.tally.acknowledged.append((reply["annotation_id"], reply["sample_id"]))
                client.tally.cycles += 1
            done += 1
        else:
            client.tally.merge_errors(f"submit {status}: {(reply or {}).get('error', '')[:60]}")


def run_clients(port: int, tokens: list[str], cycles: int, tally: Tally, views: list[str] | None = None,
                **client_options: Any) -> float:
    """Each token's client runs ``cycles`` cycles in its own thread; the wall seconds taken."""
    clients = [AnnotatorClient(port, token, tally, **client_options) for token in tokens]
    threads = [threading.Thread(target=annotate, args=(client, cycles), kwargs={"view": views[i] if views else None})
               for i, client in enumerate(clients)]
    start = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return time.perf_counter() - start


class RoundTrips:
    """The database round trips the served app makes, by kind, counted on its engine: pool
    checkouts (each pays a pre-ping), BEGIN, statements, COMMIT and ROLLBACK. A connection in
    autocommit (PostgreSQL's read sessions) sends no BEGIN, COMMIT or ROLLBACK, though the
    engine still reports them: those are not counted."""

    KINDS = ("checkout", "begin", "before_cursor_execute", "commit", "rollback")

    def __init__(self, engine: Any) -> None:
        self.engine, self.counts, self.lock = engine, Counter(), threading.Lock()
        self.listeners = [(kind, self._counter("statement" if kind == "before_cursor_execute" else kind))
                          for kind in self.KINDS]
        for kind, listener in self.listeners:
            event.listen(engine, kind, listener)

    def _counter(self, name: str) -> Any:
        def count(*args: Any) -> None:
            if name in {"begin", "commit", "rollback"} and \
                    args[0].get_execution_options().get("isolation_level") == "AUTOCOMMIT":
                return
            with self.lock:  # the server's threads all count here
                self.counts[name] += 1
        return count

    def stop(self) -> None:
        for kind, listener in self.listeners:
            event.remove(self.engine, kind, listener)


class Profiled:
    """A WSGI app under cProfile: each server thread profiles its own requests (cProfile sees
    only the thread it runs in); ``stats`` merges the threads' profiles."""

    def __init__(self, wsgi_app: Any) -> None:
        self.wsgi_app, self.profiles, self.lock = wsgi_app, {}, threading.Lock()

    def __call__(self, environ: dict[str, Any], start_response: Any) -> Any:
        with self.lock:
            profile = self.profiles.setdefault(threading.get_ident(), cProfile.Profile())
        return profile.runcall(self._whole, environ, start_response)

    def _whole(self, environ: dict[str, Any], start_response: Any) -> list[bytes]:
        body = self.wsgi_app(environ, start_response)
        try:
            return list(body)  # the body too: building a streamed one is work of the request
        finally:
            getattr(body, "close", lambda: None)()

    def stats(self) -> pstats.Stats:
        first, *rest = self.profiles.values()
        stats = pstats.Stats(first)
        for profile in rest:
            stats.add(profile)
        return stats


def serve(app: Any, threads: int = 8) -> Any:
    """The app served by waitress on a free loopback port, in a daemon thread."""
    logging.getLogger("waitress.queue").setLevel(logging.ERROR)  # "task queue depth" is expected under load
    server = create_server(app, host="127.0.0.1", port=0, threads=threads)
    threading.Thread(target=server.run, daemon=True).start()
    return server


@dataclass(frozen=True)
class Audit:
    """The store's state after a run, counted from the database."""

    samples_with_two_live_leases: int
    room_mismatches: int  # samples whose leases_live differs from their live lease rows
    lost: int  # acknowledged annotations missing from the database
    duplicated: int  # annotations beyond one per (annotator, sample) or per idempotency key
    annotations: int
    acknowledged: int


def audit(db: Database, tally: Tally) -> Audit:
    with db.session() as session:
        live = dict(session.execute(select(Lease.sample_id, func.count(Lease.id))
                                    .where(Lease.status == LeaseStatus.live).group_by(Lease.sample_id)).all())
        room = dict(session.execute(select(Sample.id, Sample.leases_live)).all())
        rows = session.execute(select(Annotation.id, Annotation.sample_id, Annotation.user_id,
                                      Annotation.idempotency_key)).all()
    by_id = {row.id: row.sample_id for row in rows}
    pairs = Counter((row.user_id, row.sample_id) for row in rows)
    keys = Counter((row.user_id, row.idempotency_key) for row in rows)
    acknowledged = set(tally.acknowledged)
    return Audit(
        samples_with_two_live_leases=sum(1 for count in live.values() if count > 1),
        room_mismatches=sum(1 for sample_id, count in room.items() if count != live.get(sample_id, 0)),
        lost=sum(1 for annotation_id, sample_id in acknowledged if by_id.get(annotation_id) != sample_id),
        duplicated=sum(count - 1 for count in pairs.values() if count > 1) + sum(c - 1 for c in keys.values() if c > 1),
        annotations=len(rows),
        acknowledged=len(acknowledged),
    )


def percentiles(tally: Tally) -> dict[str, tuple[float, float, int]]:
    """Per endpoint: (p50 ms, p99 ms, calls)."""
    return {endpoint: (float(np.percentile(values, 50) * 1000), float(np.percentile(values, 99) * 1000), len(values))
            for endpoint, values in sorted(tally.seconds.items())}


# --- the benchmark ----------------------------------------------------------------------------


def bench_one(kind: str, clients: int, cycles: int, points: int, threads: int, profile_top: int) -> None:
    from factories import make_accounts, make_samples

    from app import create_app
    from app.viewer import start_viewer
    from bench.store_throughput import _fresh, measure
    from store.accounts import create_token

    folder = Path(tempfile.mkdtemp(prefix="foldloop-bench-http-"))
    url, drop = _fresh(kind, folder)
    db = Database(url)
    app = create_app({"DATABASE_URL": url, "BLOB_DIR": str(folder / "blobs"), "SECRET_KEY": "bench", "GOLD_RATE": 0.0})
    accounts = make_accounts(db, annotators=clients)
    make_samples(db, app.extensions["foldloop.store"][1], clients * cycles, points=points)
    tokens = [create_token(db, user.username, "bench")[1] for user in accounts.annotators]
    viewer = start_viewer(app, "127.0.0.1", 0)
    profiled = Profiled(app.wsgi_app) if profile_top else None
    server = serve(profiled or app, threads=threads)
    port = server.effective_port
    whoami = Tally()
    probe = AnnotatorClient(port, tokens[0], whoami)
    for _ in range(100):
        probe.call("GET", "/api/whoami")
    views = [viewer.open_view(user.id)[0] for user in accounts.annotators]
    tally = Tally()
    trips = RoundTrips(app.extensions["foldloop.store"][0].engine)
    if profiled is not None:
        profiled.profiles.clear()  # the whoami probe above is not the annotation path
    seconds = run_clients(port, tokens, cycles, tally, views)
    trips.stop()
    after = audit(db, tally)
    server.close()
    viewer.server.stop()
    app.extensions["foldloop.store"][0].dispose()
    db.dispose()
    drop()
    store = measure(kind, clients, max(cycles, 10), folder)  # the store's own cycle, in processes, no HTTP
    http_rate = tally.cycles / seconds
    print(f"\n{kind}, {clients} clients, {threads} server threads, {tally.cycles} cycles: {http_rate:.1f} cycles/s over HTTP; "
          f"store alone {store['cycles_per_s']:.1f} cycles/s (HTTP = {http_rate / store['cycles_per_s']:.2f} x store); "
          f"GET /api/whoami p50 {np.median(whoami.seconds['/api/whoami']) * 1000:.2f} ms; errors {dict(tally.errors) or 0}")
    for endpoint, (p50, p99, calls) in percentiles(tally).items():
        print(f"  {endpoint:<24} p50 {p50:7.2f} ms  p99 {p99:7.2f} ms  ({calls} calls)")
    per_cycle = {kind: count / max(tally.cycles, 1) for kind, count in sorted(trips.counts.items())}
    print(f"  database round trips per cycle: {sum(per_cycle.values()):.1f} "
          f"({', '.join(f'{kind} {count:.1f}' for kind, count in per_cycle.items())})")
    print(f"  store afterwards: {after}")
    if profiled is not None:
        print(f"  server profile over {len(profiled.profiles)} threads, by cumulative time:")
        profiled.stats().sort_stats("cumulative").print_stats(profile_top)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=6, help="cycles per client")
    parser.add_argument("--clients", default="1,8,32")
    parser.add_argument("--databases", default="sqlite,postgresql")
    parser.add_argument("--points", type=int, default=20_000, help="points per sample cloud")
    parser.add_argument("--threads", type=int, default=8, help="waitress threads (foldloop web runs 8)")
    parser.add_argument("--profile", type=int, default=0, metavar="N",
                        help="profile the server's requests and print the top N functions")
    args = parser.parse_args()
    os.environ.setdefault("FOLDLOOP_PASSWORD_HASH_METHOD", "pbkdf2:sha256:1000")
    print(f"load: {os.getloadavg()}")
    for kind in args.databases.split(","):
        for clients in (int(n) for n in args.clients.split(",")):
            bench_one(kind, clients, args.cycles, args.points, args.threads, args.profile)
    print(f"load: {os.getloadavg()}")


if __name__ == "__main__":
    main()
