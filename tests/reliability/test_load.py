"""Load over real sockets: concurrent HTTP annotator clients against the app served by waitress,
on SQLite and on PostgreSQL, each doing lease -> sample -> judgements -> submit while a worker
logs new samples. Counted from the database afterwards: no sample with two live leases, room
counters that match the lease rows, nothing lost, nothing duplicated, and no 5xx.

CI scale: 4 clients x 5 cycles per database; ``FOLDLOOP_RELIABILITY_SCALE`` multiplies the cycles.
"""

from __future__ import annotations

import threading

import pytest
from factories import make_accounts, make_garment, make_samples
from reliability.world import scaled

from app import create_app
from bench.http_annotation import Tally, audit, percentiles, run_clients, serve
from store.accounts import create_token

CLIENTS = 4
CYCLES = 5

pytestmark = pytest.mark.slow


def test_concurrent_annotators_over_http(any_db, tmp_path):
    cycles = scaled(CYCLES)
    app = create_app({"TESTING": True, "DATABASE_URL": any_db.url, "BLOB_DIR": str(tmp_path / "blobs"),
                      "SECRET_KEY": "load", "GOLD_RATE": 0.0})
    blobs = app.extensions["foldloop.store"][1]
    accounts = make_accounts(any_db, annotators=CLIENTS)
    garment = make_garment(any_db)
    make_samples(any_db, blobs, CLIENTS * cycles // 2, points=400, garment=garment)
    tokens = [create_token(any_db, user.username, "load")[1] for user in accounts.annotators]

    stop = threading.Event()

    def worker() -> None:  # the rest of the samples arrive while the annotators work
        for n in range(CLIENTS * cycles - CLIENTS * cycles // 2):
            if stop.is_set():
                return
            make_samples(any_db, blobs, 1, points=400, seed=n + 1, garment=garment, worker=f"sim-{n}")

    logging_thread = threading.Thread(target=worker)
    server = serve(app, threads=8)
    logging_thread.start()
    tally = Tally()
    try:
        run_clients(server.effective_port, tokens, cycles, tally)
    finally:
        stop.set()
        logging_thread.join()
        server.close()

    result = audit(any_db, tally)
    timings = percentiles(tally)
    print(f"\n{any_db.dialect}: {tally.cycles} cycles, {result}, errors {dict(tally.errors)}")
    for endpoint, (p50, p99, calls) in timings.items():
        print(f"  {endpoint:<16} p50 {p50:6.1f} ms  p99 {p99:6.1f} ms  ({calls})")
    assert tally.cycles == CLIENTS * cycles, f"only {tally.cycles} cycles; errors {dict(tally.errors)}"
    assert not any(kind.startswith("5") for kind in tally.errors), tally.errors
    assert result.samples_with_two_live_leases == 0
    assert result.room_mismatches == 0
    assert result.lost == 0
    assert result.duplicated == 0
    assert result.annotations == result.acknowledged == CLIENTS * cycles


def test_the_audit_sees_double_leases_lost_and_duplicated_answers(db, blobs):
    """The load test's counts can fail: a second live lease, a lost and a duplicated answer
    made by hand are each counted."""
    import datetime as dt

    from store.leasing import hash_token, lease_next_sample, submit_annotation
    from store.models import Annotation, Lease, utcnow

    [sample] = make_samples(db, blobs, 1, points=300)
    first, second = make_accounts(db).annotators
    grant = lease_next_sample(db, first.id)
    with db.transaction() as session:
        session.add(Lease(sample_id=sample.id, user_id=second.id, token_hash=hash_token("x"),
                          expires_at=utcnow() + dt.timedelta(minutes=5)))
    tally = Tally(acknowledged=[(999, sample.id)])
    result = audit(db, tally)
    assert (result.samples_with_two_live_leases, result.room_mismatches, result.lost) == (1, 1, 1)
    answer = {"action": "drag", "action_points": [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.1, 0.1, 0.0]]}
    stored = submit_annotation(db, blobs, grant.token, first.id, answer, "k")
    with db.transaction() as session:
        session.add(Annotation(sample_id=sample.id, user_id=first.id, action=stored.action, idempotency_key="k2",
                               action_points=stored.action_points, comparisons=[]))
    assert audit(db, Tally()).duplicated == 1
