"""Skips: an annotator gives a sample back unanswered and says why.

A skipped sample must not come straight back (the queue is newest first, so a sample nobody
can answer would block that annotator): for ``SKIP_COOLDOWN`` after a skip, the sample is
offered to that annotator only once every sample they have not skipped is taken, and then the
one they skipped longest ago first (``store.leasing`` asks ``not_skipped_by`` and
``skipped_longest_ago``). Other annotators' queues are unchanged. A sample skipped by
``FLAG_AFTER`` or more annotators is flagged for operators, who see every reason.

A page that closes gives its lease back without a reason: that is no skip and is not recorded.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterable

from sqlalchemy import ColumnElement, distinct, exists, func, select
from sqlalchemy.orm import Session

from store.db import Database
from store.enums import SkipReason
from store.errors import InvalidInput
from store.models import Sample, Skip, utcnow

SKIP_COOLDOWN = dt.timedelta(hours=1)
FLAG_AFTER = 2  # distinct annotators
# the words people see for each reason, on the annotation page and the operator console
REASON_WORDS: dict[SkipReason, str] = {
    SkipReason.cant_judge: "can't judge",
    SkipReason.bad_cloud: "bad cloud",
    SkipReason.robot_error: "robot error",
}


def parse_reason(value: object) -> SkipReason:
    """The skip reason a client sent, or InvalidInput naming the ones there are."""
    try:
        return SkipReason(value)
    except ValueError:
        choices = ", ".join(f"{reason.value} ({words})" for reason, words in REASON_WORDS.items())
        raise InvalidInput(f"unknown skip reason {value!r}; choose one of {choices}") from None


def record_skip(session: Session, sample_id: int, user_id: int, reason: SkipReason, *, lease_id: int | None = None,
                now: dt.datetime | None = None) -> Skip:
    """Keep that this annotator skipped this sample and why, in the caller's transaction: the
    one that gives the lease back (``store.leasing.release_lease``)."""
    skip = Skip(sample_id=sample_id, user_id=user_id, lease_id=lease_id, reason=reason, created_at=now or utcnow())
    session.add(skip)
    session.flush()
    return skip


def _recent(user_id: int, now: dt.datetime) -> tuple[ColumnElement[bool], ...]:
    return Skip.sample_id == Sample.id, Skip.user_id == user_id, Skip.created_at > now - SKIP_COOLDOWN


def not_skipped_by(user_id: int, now: dt.datetime) -> ColumnElement[bool]:
    """A queue filter: the sample was not skipped by this annotator within the cool-down."""
    return ~exists().where(*_recent(user_id, now))


def skipped_longest_ago(user_id: int, now: dt.datetime) -> ColumnElement:
    """A queue order for the samples this annotator skipped: the earliest last skip first
    (samples they never skipped, or not within the cool-down, sort before all of them)."""
    last = select(func.max(Skip.created_at)).where(*_recent(user_id, now)).scalar_subquery()
    return last.asc().nulls_first()


def skips_of(db: Database, sample_ids: Iterable[int]) -> dict[int, list[str]]:
    """Per sample, the reasons it was skipped for in words, oldest first."""
    ids = list(sample_ids)
    found: dict[int, list[str]] = {}
    if not ids:
        return found
    with db.session() as session:
        rows = session.execute(select(Skip.sample_id, Skip.reason).where(Skip.sample_id.in_(ids))
                               .order_by(Skip.created_at, Skip.id))
        for sample_id, reason in rows:
            found.setdefault(sample_id, []).append(REASON_WORDS[reason])
    return found


def flagged_samples(db: Database, sample_ids: Iterable[int] | None = None) -> set[int]:
    """Samples skipped by FLAG_AFTER or more annotators (of ``sample_ids``, or all)."""
    query = select(Skip.sample_id).group_by(Skip.sample_id).having(func.count(distinct(Skip.user_id)) >= FLAG_AFTER)
    if sample_ids is not None:
        query = query.where(Skip.sample_id.in_(list(sample_ids)))
    with db.session() as session:
        return set(session.scalars(query))
