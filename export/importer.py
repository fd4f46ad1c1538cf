"""Importing an MCAP export into a store: all of it, or nothing.

The file is read twice. The first pass checks every message and rebuilds every sample without
writing anything, so a damaged file is refused before a single blob or row exists. The second
pass writes: arrays through ``BlobStore.put_array`` (bit-identical arrays get the same names
they had), rows through the ORM in one transaction, so a failure on the way rolls all rows back.

Rounds, episodes, samples and annotations are new rows with this store's ids; garments are
matched by name and users by username (a missing user is created inactive, with an unusable
random password, by ``store.accounts``, so the import grants nobody a login). Rows are built from
the records the reader validated (``export.records``), field by field as the records name them. An export imports once: its id is
recorded in the audit log and a second import of it is refused.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from export.mcap_reader import ExportedSample, iter_samples, read_info
from export.records import EpisodeRecord, GarmentRecord, RoundRecord, row_values
from store import accounts, audit
from store.blobs import BlobStore
from store.db import Database
from store.errors import Conflict
from store.models import Annotation, AuditEvent, CollectionRound, Episode, Garment, Sample, User
from store.payloads import Point

log = logging.getLogger(__name__)

IMPORT_ACTION = "mcap.import"


@dataclass(frozen=True)
class ImportResult:
    export_id: str
    rounds: int
    episodes: int
    samples: int
    annotations: int


@dataclass
class _Ids:
    """Export ids to this store's ids, for the rows this import has written so far."""

    users: dict[str, int] = field(default_factory=dict)
    garments: dict[str, int] = field(default_factory=dict)
    rounds: dict[int, int] = field(default_factory=dict)
    episodes: dict[int, int] = field(default_factory=dict)
    annotations: int = 0


def _user_id(session: Session, ids: _Ids, username: str) -> int:
    if username not in ids.users:
        user = session.scalar(select(User).where(User.username == username))
        if user is None:
            user = accounts.add_placeholder_user(session, username, actor="import")
            log.info("import created inactive user %s (%d)", username, user.id)
        ids.users[username] = user.id
    return ids.users[username]


def _garment_id(session: Session, ids: _Ids, record: GarmentRecord) -> int:
    if record.name not in ids.garments:
        garment = session.scalar(select(Garment).where(Garment.name == record.name))
        if garment is None:
            garment = Garment(**row_values(record, Garment))
            session.add(garment)
            session.flush()
        elif garment.category is not record.category:
            raise Conflict(f"garment {record.name} is {garment.category.value} here but {record.category.value} in the export")
        ids.garments[record.name] = garment.id
    return ids.garments[record.name]


def _round_id(session: Session, ids: _Ids, record: RoundRecord) -> int:
    if record.round_id not in ids.rounds:
        garment_ids = [_garment_id(session, ids, garment) for garment in record.garments]
        collection_round = CollectionRound(**row_values(
            record, CollectionRound,
            created_by_id=None if record.created_by is None else _user_id(session, ids, record.created_by),
            garments=[session.get(Garment, garment_id) for garment_id in garment_ids],
        ))
        session.add(collection_round)
        session.flush()
        ids.rounds[record.round_id] = collection_round.id
    return ids.rounds[record.round_id]


def _episode_id(session: Session, ids: _Ids, record: EpisodeRecord) -> int:
    if record.episode_id not in ids.episodes:
        episode = Episode(**row_values(
            record, Episode,
            round_id=_round_id(session, ids, record.round), garment_id=_garment_id(session, ids, record.garment),
        ))
        session.add(episode)
        session.flush()
        ids.episodes[record.episode_id] = episode.id
    return ids.episodes[record.episode_id]


def _points(points: list[Point] | None) -> list[list[float]] | None:
    """Points as the store's JSON columns keep them (lists, not tuples)."""
    return None if points is None else [list(point) for point in points]


def _import_sample(session: Session, blobs: BlobStore, ids: _Ids, exported: ExportedSample) -> None:
    record = exported.record
    sample = Sample(**row_values(
        record, Sample,
        episode_id=_episode_id(session, ids, exported.episode),
        blobs={name: blobs.put_array(exported.arrays[name]) for name in record.arrays},
        prediction=exported.prediction,
        action_points=_points(record.action_points),
        gold_annotation_id=None,
    ))
    session.add(sample)
    session.flush()
    annotation_ids: dict[int, int] = {}  # the reader checked references stay inside the sample
    for answer in exported.annotations:
        annotation = Annotation(**row_values(
            answer, Annotation,
            sample_id=sample.id,
            user_id=_user_id(session, ids, answer.annotator),
            action_points=_points(answer.action_points),
            comparisons=[comparison.model_dump(mode="json") for comparison in answer.comparisons],
            supersedes_id=None if answer.supersedes_id is None else annotation_ids[answer.supersedes_id],
        ))
        session.add(annotation)
        session.flush()
        annotation_ids[answer.annotation_id] = annotation.id
    if record.gold_annotation_id is not None:
        sample.gold_annotation_id = annotation_ids[record.gold_annotation_id]
        session.flush()
    ids.annotations += len(exported.annotations)


def _refuse_second_import(db: Database, export_id: str) -> None:
    with db.session() as session:
        earlier = session.scalar(
            select(AuditEvent).where(AuditEvent.action == IMPORT_ACTION, AuditEvent.object_id == export_id)
        )
    if earlier is not None:
        raise Conflict(f"export {export_id} was already imported here on {earlier.at.isoformat(timespec='seconds')}")


def import_mcap(
    db: Database,
    blobs: BlobStore,
    path: str | Path,
    *,
    actor: str = "cli",
    on_sample: Callable[[str], None] | None = None,
) -> ImportResult:
    """Import the export at ``path``; ``on_sample(phase)`` is called per sample of the
    "check" pass and then of the "import" pass."""
    info = read_info(path)
    _refuse_second_import(db, info.export_id)
    for _sample in iter_samples(path):
        if on_sample is not None:
            on_sample("check")
    ids = _Ids()
    samples = 0
    try:
        with db.transaction() as session:
            for exported in iter_samples(path):
                _import_sample(session, blobs, ids, exported)
                samples += 1
                if on_sample is not None:
                    on_sample("import")
            audit.record(session, actor, IMPORT_ACTION, "mcap_export", info.export_id, file=Path(path).name,
                         samples=samples, annotations=ids.annotations)
    except IntegrityError as error:
        reason = str(error.orig).strip().splitlines()[0] if error.orig else str(error)
        raise Conflict(f"{path} contradicts this store, nothing was imported: {reason}") from None
    log.info("imported %d samples, %d annotations from %s (export %s)", samples, ids.annotations, path, info.export_id)
    return ImportResult(info.export_id, len(ids.rounds), len(ids.episodes), samples, ids.annotations)
