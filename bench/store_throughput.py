"""Lease+submit throughput of the store, as annotators drive it.

    .venv/bin/python -m bench.store_throughput [--cycles 300] [--backends sqlite,postgresql]

Prints cycles per second and p50/p99 latency of one lease+submit cycle for 1 and 16 client
processes on SQLite and PostgreSQL, and the ratio against a baseline measured in the same run:
the same clients each committing one trivial write transaction per cycle (the floor any
transactional operation pays on that database); beside them the database round trips of one
cycle (``round_trips_per_cycle``) and the machine's load average.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from sqlalchemy import create_engine, text

from bench.lease_load import run_clients, seed_pool
from store.blobs import LocalBlobStore
from store.db import Database
from store.leasing import lease_next_sample, submit_annotation
from store.migrate import upgrade
from store.models import AuditEvent

POSTGRES_ADMIN = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


def _fresh(backend: str, folder: Path) -> tuple[str, callable]:
    """A migrated empty database; its URL and a function that drops it."""
    if backend == "sqlite":
        url = f"sqlite:///{folder / uuid.uuid4().hex}.db"
        upgrade(url)
        return url, lambda: None
    name = f"foldloop_bench_{uuid.uuid4().hex[:8]}"
    admin = create_engine(POSTGRES_ADMIN, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    url = POSTGRES_ADMIN.rsplit("/", 1)[0] + "/" + name
    upgrade(url)

    def drop() -> None:
        with admin.connect() as connection:
            connection.execute(text(f'DROP DATABASE "{name}" WITH (FORCE)'))
        admin.dispose()

    return url, drop


def baseline_client(url: str, cycles: int, start: Any) -> tuple[float, float]:
    """One client committing a single-row write transaction per cycle, once every client is
    ready (``start``, a barrier); the wall-clock seconds its cycles began and ended."""
    db = Database(url)
    start.wait()
    began = time.time()
    for cycle in range(cycles):
        with db.transaction() as session:
            session.add(AuditEvent(actor="bench", action="noop", object_type="bench", object_id=str(cycle)))
    ended = time.time()
    db.dispose()
    return began, ended


def _run_baseline(url: str, clients: int, cycles: int) -> float:
    import multiprocessing

    context = multiprocessing.get_context("spawn")
    with context.Manager() as manager, context.Pool(clients) as pool:
        start = manager.Barrier(clients)
        spans = pool.starmap(baseline_client, [(url, cycles, start)] * clients)
    return clients * cycles / (max(ended for _, ended in spans) - min(began for began, _ in spans))


def round_trips_per_cycle(url: str, blobs: LocalBlobStore, user_id: int, cycles: int = 20) -> float:
    """Database round trips of one lease+submit cycle as the store makes them (checkouts with
    their pre-ping, BEGIN, statements, COMMIT; ``bench.http_annotation.RoundTrips``), over
    ``cycles`` cycles of one client in this process."""
    from bench.http_annotation import RoundTrips
    from bench.lease_load import ANSWER

    db = Database(url)
    trips = RoundTrips(db.engine)
    try:
        for cycle in range(cycles):
            grant = lease_next_sample(db, user_id)
            submit_annotation(db, blobs, grant.token, user_id, ANSWER, f"round-trips-{cycle}")
    finally:
        trips.stop()
        db.dispose()
    return sum(trips.counts.values()) / cycles


def measure(backend: str, clients: int, cycles: int, folder: Path) -> dict[str, float]:
    url, drop = _fresh(backend, folder)
    try:
        db, blobs = Database(url), LocalBlobStore(folder / f"blobs-{uuid.uuid4().hex}")
        users = seed_pool(db, blobs, samples=clients * cycles + 100, annotators=clients)
        db.dispose()
        trips = round_trips_per_cycle(url, blobs, users[0])
        results = run_clients(url, blobs.root, users, cycles)
        elapsed = max(result.ended for result in results) - min(result.began for result in results)  # not the start-up
        latencies = sorted(latency for result in results for latency in result.latencies)
        baseline = _run_baseline(url, clients, cycles)
    finally:
        drop()
    rate = len(latencies) / elapsed
    return {
        "cycles_per_s": rate,
        "p50_ms": 1000 * statistics.median(latencies),
        "p99_ms": 1000 * latencies[int(0.99 * (len(latencies) - 1))],
        "baseline_tx_per_s": baseline,
        "ratio": rate / baseline,
        "round_trips": trips,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=300, help="lease+submit cycles per client")
    parser.add_argument("--clients", default="1,16")
    parser.add_argument("--backends", default="sqlite,postgresql")
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    print(f"{'backend':<11} {'clients':>7} {'cycles/s':>9} {'p50 ms':>8} {'p99 ms':>8} {'baseline tx/s':>14} {'ratio':>6} "
          f"{'trips/cycle':>11}")
    with tempfile.TemporaryDirectory() as folder:
        for backend in args.backends.split(","):
            for clients in map(int, args.clients.split(",")):
                row = measure(backend, clients, args.cycles, Path(folder))
                print(f"{backend:<11} {clients:>7} {row['cycles_per_s']:>9.1f} {row['p50_ms']:>8.1f} {row['p99_ms']:>8.1f} "
                      f"{row['baseline_tx_per_s']:>14.1f} {row['ratio']:>6.2f} {row['round_trips']:>11.1f}  "
                      f"(load {os.getloadavg()[0]:.2f})", flush=True)


if __name__ == "__main__":
    main()
