"""Logging what a robot saw and did, one sample per episode step."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError

from store.blobs import BlobStore
from store.db import Database
from store.enums import ActionType
from store.errors import NotFound
from store.models import Episode, Sample

log = logging.getLogger(__name__)


@dataclass
class SampleFields:
    """Everything about a step except its arrays. JSON-ready values only."""

    camera: dict[str, Any] | None = None
    prediction: dict[str, Any] | None = None
    checkpoint_version: int | None = None
    action_type: ActionType | None = None
    action_points: list[list[float]] | None = None
    exploratory: bool = False
    fallback: str | None = None
    metrics_before: dict[str, Any] | None = None
    metrics_after: dict[str, Any] | None = None
    uncertainty: float = 0.0
    annotations_needed: int = 1

    def __post_init__(self) -> None:
        if self.annotations_needed < 0:
            raise ValueError(f"annotations_needed must be >= 0, got {self.annotations_needed}")
        if not np.isfinite(self.uncertainty):
            raise ValueError("uncertainty must be finite")


def log_sample(
    db: Database,
    blobs: BlobStore,
    episode_id: int,
    step: int,
    arrays: Mapping[str, np.ndarray],
    fields: SampleFields,
) -> Sample:
    """Store a step: every array as a blob first, then the row naming them.

    Idempotent per (episode, step): a worker that retries after a lost reply gets the row it
    already wrote, and nothing is duplicated."""
    if step < 0:
        raise ValueError(f"step must be >= 0, got {step}")
    hashes = {name: blobs.put_array(np.asarray(array)) for name, array in arrays.items()}
    values = asdict(fields)
    try:
        with db.transaction() as session:
            existing = _find(session, episode_id, step)
            if existing is not None:
                return existing
            if session.get(Episode, episode_id) is None:
                raise NotFound(f"no episode {episode_id}")
            sample = Sample(episode_id=episode_id, step=step, blobs=hashes, **values)
            session.add(sample)
            session.flush()
            log.info("logged sample %d (episode %d, step %d)", sample.id, episode_id, step)
            return sample
    except IntegrityError:
        with db.transaction() as session:  # a concurrent retry inserted it first
            existing = _find(session, episode_id, step)
            if existing is None:
                raise
            return existing


def _find(session: Any, episode_id: int, step: int) -> Sample | None:
    return session.scalar(select(Sample).where(Sample.episode_id == episode_id, Sample.step == step))


def load_arrays(blobs: BlobStore, sample: Sample, names: list[str] | None = None) -> dict[str, np.ndarray]:
    """The sample's arrays, all or the named ones, read back from the blob store."""
    wanted = names if names is not None else list(sample.blobs)
    missing = [name for name in wanted if name not in sample.blobs]
    if missing:
        raise NotFound(f"sample {sample.id} has no array named {', '.join(missing)}")
    return {name: blobs.get_array(sample.blobs[name]) for name in wanted}
