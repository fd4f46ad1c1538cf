"""Many annotator processes leasing and submitting at once: nothing is double-leased, lost or
duplicated. They print their figures. At the CI scale each process runs 150 cycles (16 x 150 on
PostgreSQL, 4 x 150 on SQLite); the store issue's acceptance runs of 500 cycles a process are
``FOLDLOOP_RELIABILITY_SCALE=3.34``, as for the reliability suites."""

from __future__ import annotations

import datetime as dt
from collections import Counter

import pytest
from sqlalchemy import func, select

from bench.lease_load import run_clients, seed_pool
from reliability.world import scaled
from store.enums import LeaseStatus
from store.models import Annotation, Lease, Sample

CYCLES = 150  # lease + submit cycles per process at the CI scale


def _max_overlapping_live_leases(db) -> int:
    """The most leases any sample had live at the same instant, from their open/close times."""
    with db.session() as session:
        rows = session.execute(select(Lease.sample_id, Lease.created_at, Lease.closed_at)).all()
    events: dict[int, list[tuple[dt.datetime, int]]] = {}
    for sample_id, opened, closed in rows:
        events.setdefault(sample_id, []).extend([(opened, 1), (closed, -1)])
    worst = 0
    for timeline in events.values():
        live = 0
        for _, change in sorted(timeline, key=lambda event: (event[0], event[1])):
            live += change
            worst = max(worst, live)
    return worst


def _check(db, results, cycles, clients):
    reported = [pair for result in results for pair in result.annotations]
    with db.session() as session:
        stored = session.execute(select(Annotation.id, Annotation.sample_id, Annotation.user_id)).all()
        over_full = session.scalar(select(func.count()).where(Sample.annotations_done > Sample.annotations_needed))
        live = session.scalar(select(func.count()).where(Lease.status == LeaseStatus.live))
        counters_off = session.scalar(select(func.count()).where(Sample.leases_live != 0))
    double_held = _max_overlapping_live_leases(db) - 1
    lost = len({annotation_id for _, annotation_id in reported} - {row.id for row in stored})
    duplicated = sum(count - 1 for count in Counter((row.sample_id, row.user_id) for row in stored).values() if count > 1)
    duplicated += len(stored) - len(reported)
    retried = sum(result.retried_same for result in results)
    print(f"\n{clients} processes x {cycles} cycles: {len(stored)} annotations, {retried} same-key retries, "
          f"{max(double_held, 0)} samples held by two live leases, {lost} lost, {duplicated} duplicated")
    assert not any(result.ran_dry for result in results)
    assert len(reported) == clients * cycles
    assert double_held <= 0
    assert lost == 0 and duplicated == 0
    assert over_full == 0 and live == 0 and counters_off == 0


@pytest.mark.slow
@pytest.mark.postgres
@pytest.mark.parametrize("any_db", ["postgresql"], indirect=True)
def test_sixteen_processes_on_postgresql(any_db, blobs):
    clients, cycles = 16, scaled(CYCLES)
    users = seed_pool(any_db, blobs, samples=clients * cycles + 500, annotators=clients)
    _check(any_db, run_clients(any_db.url, blobs.root, users, cycles), cycles, clients)


@pytest.mark.slow
@pytest.mark.parametrize("any_db", ["sqlite"], indirect=True)
def test_four_processes_on_sqlite(any_db, blobs):
    clients, cycles = 4, scaled(CYCLES)
    users = seed_pool(any_db, blobs, samples=clients * cycles + 200, annotators=clients)
    _check(any_db, run_clients(any_db.url, blobs.root, users, cycles), cycles, clients)
