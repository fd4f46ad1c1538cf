"""Handing samples to annotators and taking their answers: the concurrency core of annotation.

A sample has room for ``annotations_needed`` answers. Room is taken by a live lease and kept
by the annotation that closes it, so ``annotations_done + leases_live < annotations_needed``
says whether someone else may have it. Gold samples are exams: every annotator gets each
once, so only the per-annotator rule applies to them.

Leasing is one guarded UPDATE on the sample row. On PostgreSQL its subquery takes the row with
``FOR UPDATE SKIP LOCKED`` (concurrent annotators pass over each other's rows instead of
queueing) and the guard is re-checked on the row it locked; on SQLite ``BEGIN IMMEDIATE``
serialises writers, so the same statement is atomic there too.
"""

from __future__ import annotations

import datetime as dt
import logging
import random
import secrets
from collections import Counter
from dataclasses import dataclass
from typing import Literal

from sqlalchemy import ColumnElement, and_, exists, func, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from store import questions, skips
from store.accounts import hash_token
from store.blobs import BlobStore
from store.db import Database
from store.enums import LeaseStatus, SkipReason
from store.errors import Conflict, InvalidInput, LeaseError, NotFound
from store.models import Annotation, Lease, Sample, User, utcnow
from store.payloads import AnnotationPayload, parse_annotation
from store.samples import load_arrays

log = logging.getLogger(__name__)

QueueOrder = Literal["newest", "uncertain", "random"]
QUEUE_ORDERS: tuple[QueueOrder, ...] = ("newest", "uncertain", "random")
DEFAULT_LEASE_SECONDS = 300


@dataclass(frozen=True)
class LeaseGrant:
    """What an annotator holds: the token is shown once and only its hash is stored."""

    token: str
    lease_id: int
    sample_id: int
    expires_at: dt.datetime


def _order_by(order: QueueOrder) -> tuple:
    if order == "newest":
        return (Sample.created_at.desc(), Sample.id.desc())
    if order == "uncertain":
        return (Sample.uncertainty.desc(), Sample.id.desc())
    if order == "random":
        return (func.random(),)
    raise ValueError(f"unknown queue order {order!r}; choose one of {', '.join(QUEUE_ORDERS)}")


def _candidate(user_id: int, *, gold: bool, order: QueueOrder, skipped: bool, now: dt.datetime):
    """The first eligible sample of one pass, locked (SKIP LOCKED), as a scalar subquery.
    Samples this annotator skipped lately are a pass of their own (``store.skips``), the one
    they skipped longest ago first; the other pass keeps the plain filter so the database walks
    the queue's partial index."""
    ordering = (skips.skipped_longest_ago(user_id, now), *_order_by(order)) if skipped else _order_by(order)
    return (
        select(Sample.id)
        .where(
            Sample.is_gold.is_(gold),
            # the plain comparison lets the database walk the queue's partial index
            Sample.is_gold if gold else and_(Sample.is_open, Sample.has_room),
            ~exists().where(Annotation.sample_id == Sample.id, Annotation.user_id == user_id),
            ~exists().where(
                Lease.sample_id == Sample.id, Lease.user_id == user_id, Lease.status == LeaseStatus.live
            ),
            *(() if skipped else (skips.not_skipped_by(user_id, now),)),
        )
        .order_by(*ordering)
        .limit(1)
        .with_for_update(skip_locked=True)
        .scalar_subquery()
    )


def _take(session: Session, user_id: int, *, gold_first: bool, order: QueueOrder, now: dt.datetime) -> int | None:
    """Reserve room on the first eligible sample; its id, or None when there is none. One
    statement whatever the queue holds: the passes (gold first when ``gold_first``, then the
    samples not skipped lately, then the skipped ones) are COALESCE's arguments, which both
    databases evaluate only until one gives a sample, so an empty queue is one round trip."""
    kinds = (True, False) if gold_first else (False,)
    passes = [_candidate(user_id, gold=gold, order=order, skipped=skipped, now=now)
              for gold in kinds for skipped in (False, True)]
    statement = (
        update(Sample)
        .where(Sample.id == func.coalesce(*passes), or_(Sample.is_gold, Sample.has_room))
        .values(leases_live=Sample.leases_live + 1)
        .returning(Sample.id)
    )
    return session.execute(statement).scalar_one_or_none()


@dataclass(frozen=True)
class Backlog:
    """What annotators still have to do: the open samples that are not gold, the answers they
    still need, the leases live now, and the gold (exam) samples, which every annotator
    answers once and so never count as waiting."""

    samples_waiting: int
    answers_needed: int
    leases_live: int
    gold_samples: int


def _waiting(user_id: int | None) -> list[ColumnElement[bool]]:
    """The open samples that are not gold; for one annotator, those they have not answered."""
    waiting = [Sample.is_gold.is_(False), Sample.is_open]
    if user_id is not None:
        waiting.append(~exists().where(Annotation.sample_id == Sample.id, Annotation.user_id == user_id))
    return waiting


def annotator_progress(db: Database, user_id: int, *, since: dt.datetime) -> tuple[int, int]:
    """(answers this annotator gave since ``since``, waiting samples they have not answered):
    what the annotation page shows beside the questions after every lease and submit, so one
    query instead of ``backlog``'s three plus a count."""
    done = select(func.count(Annotation.id)).where(Annotation.user_id == user_id, Annotation.created_at >= since)
    waiting = select(func.count(Sample.id)).where(*_waiting(user_id))
    with db.session() as session:
        row = session.execute(select(done.scalar_subquery(), waiting.scalar_subquery())).one()
    return int(row[0]), int(row[1])


def backlog(db: Database) -> Backlog:
    """The annotation backlog as the CLI and the operator console show it (an annotator's
    own share is ``annotator_progress``)."""
    with db.session() as session:
        samples, answers = session.execute(
            select(func.count(Sample.id), func.coalesce(func.sum(Sample.annotations_needed - Sample.annotations_done), 0))
            .where(*_waiting(None))
        ).one()
        return Backlog(
            samples_waiting=samples,
            answers_needed=int(answers),
            leases_live=session.scalar(select(func.count(Lease.id)).where(Lease.status == LeaseStatus.live)),
            gold_samples=session.scalar(select(func.count(Sample.id)).where(Sample.is_gold.is_(True))),
        )


def lease_next_sample(
    db: Database,
    user_id: int,
    *,
    order: QueueOrder = "newest",
    gold_rate: float = 0.0,
    lease_seconds: int = DEFAULT_LEASE_SECONDS,
    rng: random.Random | None = None,
    now: dt.datetime | None = None,
    max_live: int | None = None,
    idempotency_key: str | None = None,
) -> LeaseGrant | None:
    """Lease the next sample this annotator may answer, or None when the queue is empty for
    them. With probability ``gold_rate`` a gold sample they have not answered comes first.

    ``max_live`` caps the annotator's live leases: their oldest leases beyond it are given
    back first, so repeated calls (a reloaded page, a lost reply) never lock up the queue.
    A request with an ``idempotency_key`` the annotator already used for a live lease gets
    that lease again, under a new token (the old token's reply may never have arrived, and
    only its hash is kept); a key of a closed lease is a ``Conflict``."""
    if max_live is not None and max_live < 1:
        raise ValueError(f"max_live must be at least 1, got {max_live}")
    if idempotency_key is not None:
        _check_key(idempotency_key)
    if not 0.0 <= gold_rate <= 1.0:
        raise ValueError(f"gold_rate must be within [0, 1], got {gold_rate}")
    if lease_seconds <= 0:
        raise ValueError(f"lease_seconds must be positive, got {lease_seconds}")
    _order_by(order)  # validate before touching the database
    want_gold = gold_rate > 0 and (rng or random).random() < gold_rate
    for attempt in range(3):
        try:
            with db.transaction() as session:  # one transaction: a failure anywhere leaves nothing behind
                if max_live is not None or idempotency_key is not None:
                    # one lease request per annotator at a time (SQLite's writes are serial already)
                    session.execute(select(User.id).where(User.id == user_id).with_for_update())
                closing = _expired(session, now or utcnow())
                if idempotency_key is not None:
                    again = _grant_again(session, user_id, idempotency_key, now or utcnow())
                    if again is not None:
                        _close(session, closing, now or utcnow())
                        return again
                if max_live is not None:
                    expired = {lease_id for lease_id, _ in closing}
                    own = [row for row in _live_of(session, user_id) if row[0] not in expired]
                    closing += own[max_live - 1:]  # the annotator's oldest beyond the cap
                _close(session, closing, now or utcnow())
                sample_id = _take(session, user_id, gold_first=want_gold, order=order, now=now or utcnow())
                if sample_id is None:
                    return None
                # read the clock only now that the sample row is ours, so a lease never
                # appears to start before the one it replaced was closed
                granted_at = now or utcnow()
                token = secrets.token_urlsafe(32)
                lease = Lease(
                    sample_id=sample_id,
                    user_id=user_id,
                    token_hash=hash_token(token),
                    created_at=granted_at,
                    expires_at=granted_at + dt.timedelta(seconds=lease_seconds),
                    idempotency_key=idempotency_key,
                )
                session.add(lease)
                session.flush()
                log.info("leased sample %d to user %d (lease %d)", sample_id, user_id, lease.id)
                return LeaseGrant(token, lease.id, sample_id, lease.expires_at)
        except IntegrityError:
            # the same annotator raced themselves (two tabs) onto one sample: try again
            log.debug("lease race for user %d, attempt %d", user_id, attempt)
    return None


def _grant_again(session: Session, user_id: int, key: str, now: dt.datetime) -> LeaseGrant | None:
    """The annotator's live lease granted under ``key``, with a fresh token; None if the key is new."""
    lease = session.scalar(select(Lease).where(Lease.user_id == user_id, Lease.idempotency_key == key))
    if lease is None:
        return None
    if lease.status is not LeaseStatus.live or lease.expires_at <= now:
        state = lease.status.value if lease.status is not LeaseStatus.live else "expired"
        raise Conflict(f"lease key {key!r} was used for lease {lease.id}, which is {state}; send a new key")
    token = secrets.token_urlsafe(32)
    lease.token_hash = hash_token(token)
    log.info("lease %d of sample %d granted again to user %d", lease.id, lease.sample_id, user_id)
    return LeaseGrant(token, lease.id, lease.sample_id, lease.expires_at)


def _expired(session: Session, now: dt.datetime) -> list[tuple[int, int]]:
    """(lease id, sample id) of every live lease past its expiry, locked; SKIP LOCKED, so
    concurrent lease requests each take the ones no other is closing and never wait."""
    return [tuple(row) for row in session.execute(
        select(Lease.id, Lease.sample_id)
        .where(Lease.status == LeaseStatus.live, Lease.expires_at <= now)
        .order_by(Lease.id)
        .with_for_update(skip_locked=True)
    )]


def _live_of(session: Session, user_id: int) -> list[tuple[int, int]]:
    """(lease id, sample id) of the annotator's live leases, newest first, locked."""
    return [tuple(row) for row in session.execute(
        select(Lease.id, Lease.sample_id)
        .where(Lease.user_id == user_id, Lease.status == LeaseStatus.live)
        .order_by(Lease.created_at.desc(), Lease.id.desc())
        .with_for_update()
    )]


def _close(session: Session, leases: list[tuple[int, int]], now: dt.datetime) -> None:
    """Release these (lease id, sample id) leases and give their room back. All of a
    transaction's leases are closed in one call, so it updates sample rows once, in id order:
    two lease requests never lock two samples in opposite orders (a deadlock on PostgreSQL)."""
    if not leases:
        return
    session.execute(
        update(Lease).where(Lease.id.in_([lease_id for lease_id, _ in leases]))
        .values(status=LeaseStatus.released, closed_at=now)
    )
    _give_back_room(session, Counter(sample_id for _, sample_id in leases))
    log.info("released %d leases (expired, or beyond their annotator's cap)", len(leases))


def release_all_leases(session: Session, user_id: int, *, now: dt.datetime | None = None) -> int:
    """Give back every live lease of this annotator (they logged out), in the caller's
    transaction (the logout's, which also ends their sessions); how many."""
    leases = _live_of(session, user_id)
    _close(session, leases, now or utcnow())
    return len(leases)


def _give_back_room(session: Session, per_sample: Counter[int]) -> None:
    for sample_id in sorted(per_sample):
        session.execute(
            update(Sample)
            .where(Sample.id == sample_id)
            .values(leases_live=Sample.leases_live - per_sample[sample_id])
        )


def _held_by(token: str, user_id: int, now: dt.datetime):
    """The caller's own lease for ``token``, still live and unexpired at ``now``."""
    return (
        Lease.token_hash == hash_token(token),
        Lease.user_id == user_id,
        Lease.status == LeaseStatus.live,
        Lease.expires_at > now,
    )


def _close_live_lease(
    session: Session, token: str, user_id: int, status: LeaseStatus, now: dt.datetime
) -> tuple[int, int] | None:
    """Close the caller's live, unexpired lease; (lease id, sample id) or None."""
    row = session.execute(
        update(Lease)
        .where(*_held_by(token, user_id, now))
        .values(status=status, closed_at=now)
        .returning(Lease.id, Lease.sample_id)
    ).first()
    return None if row is None else (row[0], row[1])


def _problem_with(lease: Lease | None, user_id: int, now: dt.datetime) -> LeaseError | None:
    """Why a lease cannot be used by this annotator now, in words a client can act on."""
    if lease is None:
        return LeaseError("unknown lease token")
    if lease.user_id != user_id:
        return LeaseError("this lease belongs to another annotator")
    if lease.status is not LeaseStatus.live:
        return LeaseError(f"this lease is already {lease.status.value}")
    if lease.expires_at <= now:
        return LeaseError(f"this lease expired at {lease.expires_at.isoformat()}; lease a new sample")
    return None


def _lease_problem(session: Session, token: str, user_id: int, now: dt.datetime) -> LeaseError:
    lease = session.scalar(select(Lease).where(Lease.token_hash == hash_token(token)))
    return _problem_with(lease, user_id, now) or LeaseError("this lease changed meanwhile; try again")


def live_lease(db: Database, token: str, user_id: int, *, now: dt.datetime | None = None) -> Lease:
    """The caller's live lease for ``token`` (read only), or the LeaseError saying why not."""
    with db.session() as session:
        lease = session.scalar(select(Lease).where(Lease.token_hash == hash_token(token)))
    problem = _problem_with(lease, user_id, now or utcnow())
    if problem is not None:
        raise problem
    return lease


def holds_live_lease(db: Database, user_id: int, sample_id: int, *, now: dt.datetime | None = None) -> bool:
    """Whether this annotator holds a live, unexpired lease on this sample (the 3D view shows
    a sample only while they do)."""
    with db.session() as session:
        return session.scalar(select(Lease.id).where(
            Lease.user_id == user_id, Lease.sample_id == sample_id, Lease.status == LeaseStatus.live,
            Lease.expires_at > (now or utcnow())).limit(1)) is not None


def renew_lease(
    db: Database,
    token: str,
    user_id: int,
    *,
    lease_seconds: int = DEFAULT_LEASE_SECONDS,
    now: dt.datetime | None = None,
) -> dt.datetime:
    """Extend a live lease (the page's heartbeat); the new expiry."""
    now = now or utcnow()
    expires_at = now + dt.timedelta(seconds=lease_seconds)
    with db.transaction() as session:
        renewed = session.execute(
            update(Lease)
            .where(*_held_by(token, user_id, now))
            .values(expires_at=expires_at)
            .returning(Lease.id)
        ).first()
        if renewed is None:
            raise _lease_problem(session, token, user_id, now)
    return expires_at


def release_lease(db: Database, token: str, user_id: int, *, reason: SkipReason | None = None,
                  now: dt.datetime | None = None) -> int:
    """Give a sample back unanswered; the sample's id. With a ``reason`` it is a skip, kept in
    the same transaction (``store.skips``), so a lease is never given back without its skip
    record, nor a skip recorded for a lease still held; without one (the page closed) the
    sample is only given back."""
    now = now or utcnow()
    with db.transaction() as session:
        closed = _close_live_lease(session, token, user_id, LeaseStatus.released, now)
        if closed is None:
            raise _lease_problem(session, token, user_id, now)
        lease_id, sample_id = closed
        _give_back_room(session, Counter([sample_id]))
        if reason is not None:
            skips.record_skip(session, sample_id, user_id, reason, lease_id=lease_id, now=now)
        log.info("released lease %d of sample %d%s", lease_id, sample_id, "" if reason is None else f" ({reason.value})")
        return sample_id


def submit_annotation(
    db: Database,
    blobs: BlobStore,
    token: str,
    user_id: int,
    payload: AnnotationPayload | dict,
    idempotency_key: str,
    *,
    now: dt.datetime | None = None,
) -> Annotation:
    """Record the answer for a leased sample and close the lease, in one transaction.

    The same idempotency key again returns the first annotation and writes nothing, so a
    double click or a retried request is harmless. A stale, closed or foreign token is
    refused with ``LeaseError``; an answer that breaks a rule of ``store.questions`` for this
    sample (a point off the cloud, a candidate it does not have, a comparison that is not its
    candidates') with ``InvalidInput``; in both cases nothing is written. A best-vs-all "yes"
    is stored with the comparisons it stands for."""
    answer = parse_annotation(payload)
    _check_key(idempotency_key)
    now = now or utcnow()
    with db.session() as session:  # read and check outside the write transaction: blobs are slow
        earlier = _retry_of(session, user_id, idempotency_key, token)
        if earlier is not None:
            return earlier
        # the lease and its sample in one round trip (the sample's foreign key makes it inner)
        found = session.execute(select(Lease, Sample).join(Sample, Sample.id == Lease.sample_id)
                                .where(Lease.token_hash == hash_token(token))).first()
        lease, sample = found if found is not None else (None, None)
        problem = _problem_with(lease, user_id, now)
        if problem is not None:
            raise problem
    answer = _checked(blobs, answer, sample)
    with db.transaction() as session:
        # no second look for a retry here: a retry that committed since the read above closed
        # the lease, so closing it finds nothing and the look below returns that retry's answer
        closed = _close_live_lease(session, token, user_id, LeaseStatus.submitted, now)
        if closed is None:
            earlier = _retry_of(session, user_id, idempotency_key, token)  # a concurrent retry won
            if earlier is not None:
                return earlier
            raise _lease_problem(session, token, user_id, now)
        lease_id, sample_id = closed
        annotation = _new_annotation(answer, sample_id, user_id, idempotency_key, now, lease_id=lease_id)
        session.add(annotation)
        session.execute(
            update(Sample)
            .where(Sample.id == sample_id)
            .values(
                leases_live=Sample.leases_live - 1,
                annotations_done=Sample.annotations_done + 1,
            )
        )
        session.flush()
        log.info("annotation %d on sample %d by user %d", annotation.id, sample_id, user_id)
        return annotation


def amend_annotation(
    db: Database,
    blobs: BlobStore,
    annotation_id: int,
    user_id: int,
    payload: AnnotationPayload | dict,
    idempotency_key: str,
    *,
    now: dt.datetime | None = None,
) -> Annotation:
    """Correct one's own earlier answer: a new row that supersedes it (annotations are
    append-only), without a lease and without taking more room on the sample. The answer is
    held to the same rules as ``submit_annotation``'s."""
    answer = parse_annotation(payload)
    _check_key(idempotency_key)
    now = now or utcnow()
    with db.session() as session:
        earlier = _by_key(session, user_id, idempotency_key)
        if earlier is not None:
            return earlier
        original = session.get(Annotation, annotation_id)
        if original is None or original.user_id != user_id:
            raise NotFound(f"you have no annotation {annotation_id}")
        sample = session.get(Sample, original.sample_id)
        assert sample is not None
    answer = _checked(blobs, answer, sample)
    with db.transaction() as session:
        earlier = _by_key(session, user_id, idempotency_key)
        if earlier is not None:
            return earlier
        annotation = _new_annotation(answer, sample.id, user_id, idempotency_key, now)
        annotation.supersedes_id = annotation_id
        session.add(annotation)
        session.flush()
        return annotation


def annotation_by_key(db: Database, user_id: int, idempotency_key: str) -> Annotation | None:
    """The annotation this annotator already sent with this idempotency key, if any."""
    with db.session() as session:
        return _by_key(session, user_id, idempotency_key)


def _check_key(idempotency_key: str) -> None:
    if not 0 < len(idempotency_key) <= 128:
        raise InvalidInput("an idempotency key of 1 to 128 characters is required")


def _checked(blobs: BlobStore, answer: AnnotationPayload, sample: Sample) -> AnnotationPayload:
    """The answer once ``store.questions`` accepts it for the sample; the cloud is read only
    when the answer has points to check against it."""
    cloud = None
    if answer.action_points and "xyz" in sample.blobs:
        cloud = load_arrays(blobs, sample, ["xyz"])["xyz"]
    return questions.checked_answer(answer, sample.prediction, cloud)


def _retry_of(session: Session, user_id: int, key: str, token: str) -> Annotation | None:
    """The annotation an earlier submit with this key recorded, when this is its retry (the
    same lease); a ``Conflict`` when the key was used on another lease, which would otherwise
    be answered with the other sample's annotation and stay unanswered itself."""
    earlier = _by_key(session, user_id, key)
    if earlier is None or earlier.lease_id is None:
        return earlier
    lease = session.get(Lease, earlier.lease_id)
    if lease is not None and lease.token_hash != hash_token(token):
        raise Conflict(f"idempotency key {key!r} was used for another lease (annotation {earlier.id}); "
                       "send a new key for a new answer")
    return earlier


def _by_key(session: Session, user_id: int, key: str) -> Annotation | None:
    return session.scalar(
        select(Annotation).where(Annotation.user_id == user_id, Annotation.idempotency_key == key)
    )


def _new_annotation(
    answer: AnnotationPayload,
    sample_id: int,
    user_id: int,
    key: str,
    now: dt.datetime,
    *,
    lease_id: int | None = None,
) -> Annotation:
    return Annotation(
        sample_id=sample_id,
        user_id=user_id,
        lease_id=lease_id,
        action=answer.action,
        invalid_reason=answer.invalid_reason,
        action_points=[list(point) for point in answer.action_points],
        comparisons=[comparison.model_dump(mode="json") for comparison in answer.comparisons],
        best_vs_all=answer.best_vs_all,
        seconds_spent=answer.seconds_spent,
        idempotency_key=key,
        created_at=now,
    )
