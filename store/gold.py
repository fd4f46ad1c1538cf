"""Exams and overlap: the two ways an admin learns how far annotators can be trusted.

A *gold* sample carries a reference annotation (an existing one, typically the admin's own
from the annotate page); every annotator is handed it once (``store.leasing``) and their answer
is scored against the reference. *Overlap* asks for more than one annotator on a random share of
the samples still waiting, so annotators can be compared with each other (Cohen's kappa).
Each operation here is one transaction with its audit event.
"""

from __future__ import annotations

import logging
import random

from sqlalchemy import select, update

from store import audit
from store.db import Database
from store.errors import Conflict, InvalidInput, NotFound
from store.models import Annotation, Sample

log = logging.getLogger(__name__)

# more than this many annotators per sample is a mistake, not a design
MAX_OVERLAP_ANNOTATORS = 10


def mark_gold(
    db: Database, sample_id: int, reference_annotation_id: int, *, actor: str, user_id: int | None = None
) -> Sample:
    """Make a sample gold with ``reference_annotation_id`` (an annotation of that sample that
    no later row supersedes) as the answer others are scored against. Marking a gold sample
    again replaces its reference."""
    with db.transaction() as session:
        sample = session.get(Sample, sample_id, with_for_update=True)
        if sample is None:
            raise NotFound(f"no sample {sample_id}")
        reference = session.get(Annotation, reference_annotation_id)
        if reference is None:
            raise NotFound(f"no annotation {reference_annotation_id}")
        if reference.sample_id != sample_id:
            raise InvalidInput(
                f"annotation {reference_annotation_id} belongs to sample {reference.sample_id}, not {sample_id}"
            )
        newer = session.scalar(select(Annotation.id).where(Annotation.supersedes_id == reference.id))
        if newer is not None:
            raise Conflict(f"annotation {reference.id} was superseded by annotation {newer}; use that one")
        previous = sample.gold_annotation_id if sample.is_gold else None
        sample.is_gold = True
        sample.gold_annotation_id = reference.id
        audit.record(session, actor, "sample.gold.mark", "sample", sample_id, user_id=user_id,
                     reference=reference.id, replaces=previous)
        log.info("sample %d is gold with reference annotation %d", sample_id, reference.id)
        return sample


def unmark_gold(db: Database, sample_id: int, *, actor: str, user_id: int | None = None) -> Sample:
    """Return a gold sample to the ordinary queue; answers already given stay."""
    with db.transaction() as session:
        sample = session.get(Sample, sample_id, with_for_update=True)
        if sample is None:
            raise NotFound(f"no sample {sample_id}")
        if not sample.is_gold:
            raise Conflict(f"sample {sample_id} is not gold")
        reference = sample.gold_annotation_id
        sample.is_gold = False
        sample.gold_annotation_id = None
        audit.record(session, actor, "sample.gold.unmark", "sample", sample_id, user_id=user_id,
                     reference=reference)
        log.info("sample %d is no longer gold", sample_id)
        return sample


def require_overlap(
    db: Database,
    fraction: float,
    *,
    annotators: int = 2,
    seed: int | None = None,
    actor: str,
    user_id: int | None = None,
) -> list[int]:
    """Ask for ``annotators`` answers on a random ``fraction`` of the samples still waiting
    (not gold, fewer answers than needed, fewer than ``annotators`` needed); the ids changed.
    The draw depends only on ``seed`` and the waiting ids, so it can be repeated."""
    if not 0.0 < fraction <= 1.0:
        raise InvalidInput(f"the overlap fraction must be within (0, 1], got {fraction}")
    if not 2 <= annotators <= MAX_OVERLAP_ANNOTATORS:
        raise InvalidInput(f"overlap needs 2 to {MAX_OVERLAP_ANNOTATORS} annotators per sample, got {annotators}")
    with db.transaction() as session:
        waiting = list(
            session.scalars(
                select(Sample.id)
                .where(
                    Sample.is_gold.is_(False),
                    Sample.annotations_needed > 0,
                    Sample.is_open,
                    Sample.annotations_needed < annotators,
                )
                .order_by(Sample.id)
                .with_for_update()
            )
        )
        chosen = sorted(random.Random(seed).sample(waiting, round(fraction * len(waiting))))
        if chosen:
            session.execute(update(Sample).where(Sample.id.in_(chosen)).values(annotations_needed=annotators))
        audit.record(session, actor, "sample.overlap", "sample", None, user_id=user_id, fraction=fraction,
                     annotators=annotators, seed=seed, waiting=len(waiting), samples=len(chosen))
        log.info("overlap: %d of %d waiting samples now need %d annotators", len(chosen), len(waiting), annotators)
        return chosen
