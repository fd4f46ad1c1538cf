"""A small but complete store to export: two rounds of two categories, annotated samples
(one with an edit, one a gold sample), and one sample whose arrays do not fit any Foxglove
topic exactly (so they travel as attachments).

Every test that exports or imports runs on SQLite and on PostgreSQL (``export_backend``): the
store to export and the empty store to import into are of the same kind. The exports used to
be tested on SQLite only, and broke on PostgreSQL unseen (issue 29: its autocommit reads
refused the export's server-side cursor)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from factories import make_accounts, make_garment, make_samples
from sqlalchemy import select, update

from store.blobs import LocalBlobStore
from store.db import Database
from store.enums import ActionType, GarmentCategory, RoundPolicy
from store.leasing import amend_annotation, lease_next_sample, submit_annotation
from store.migrate import upgrade
from store.models import Annotation, CollectionRound, Sample
from store.samples import SampleFields, log_sample

POINTS = 2_000


@dataclass
class Exportable:
    db: Database
    blobs: LocalBlobStore
    long_sleeve_ids: list[int]  # round 1, episode 1
    short_sleeve_ids: list[int]  # round 2, episode 2
    annotated_ids: list[int]
    odd_id: int  # arrays that go as .npy attachments

    @property
    def all_ids(self) -> list[int]:
        return self.long_sleeve_ids + self.short_sleeve_ids


def fling_answer(prediction: dict, label: str = "first_better") -> dict:
    xyz = prediction["candidates_xyz"]
    return {
        "action": "fling",
        "action_points": [xyz[0], xyz[1]],
        "comparisons": [
            {"first": {"xyz": [xyz[0], xyz[1]], "candidates": [0, 1]},
             "second": {"xyz": [xyz[2], xyz[3]], "candidates": [2, 3]},
             "label": label, "shown_first": "second"},
            {"first": {"xyz": [xyz[0], xyz[2]], "candidates": [0, 2]},
             "second": {"xyz": [xyz[4], xyz[5]], "candidates": [4, 5]},
             "label": "cant_tell"},
        ],
        "best_vs_all": True,  # the store adds the comparisons it stands for
        "seconds_spent": 12.5,
    }


def _annotate(db: Database, blobs: LocalBlobStore, user_id: int, key: str) -> tuple[int, int]:
    grant = lease_next_sample(db, user_id)
    assert grant is not None
    with db.session() as session:
        prediction = session.get(Sample, grant.sample_id).prediction
    annotation = submit_annotation(db, blobs, grant.token, user_id, fling_answer(prediction), key)
    return grant.sample_id, annotation.id


def _odd_sample(db: Database, blobs: LocalBlobStore, episode_id: int, step: int) -> int:
    """Arrays the Foxglove topics cannot carry exactly: float64 depth, an extra float16 array,
    xyz without colour, an incomplete camera and no prediction."""
    rng = np.random.default_rng(7)
    arrays = {
        "xyz": rng.normal(0, 0.1, (50, 3)).astype(np.float32),
        "depth": rng.random((6, 8)),
        "nocs": rng.random((50, 3)).astype(np.float16),
    }
    fields = SampleFields(camera={"width": 8}, action_type=ActionType.drag,
                          action_points=[[0.1, 0.0, 0.0], [0.2, 0.0, 0.0], [0.1, 0.1, 0.0], [0.2, 0.1, 0.0]], fallback="mop",
                          annotations_needed=0)
    return log_sample(db, blobs, episode_id, step, arrays, fields).id


@pytest.fixture(scope="session", params=["sqlite", "postgresql"])
def export_backend(request: pytest.FixtureRequest) -> str:
    """The database kind of the stores an export test reads and writes."""
    return request.param


@pytest.fixture(scope="session")
def exportable(export_backend: str, tmp_path_factory: pytest.TempPathFactory,
               request: pytest.FixtureRequest) -> Iterator[Exportable]:
    """Built once per run and database kind (accounts hash passwords slowly); tests only read
    it. On PostgreSQL in a database of its own, which no other test empties."""
    root = tmp_path_factory.mktemp("exportable")
    if export_backend == "sqlite":
        url = f"sqlite:///{root / 'source.db'}"
        upgrade(url)
    else:
        url = request.getfixturevalue("postgres_databases")("exportable")
    db, blobs = Database(url), LocalBlobStore(root / "blobs")
    accounts = make_accounts(db, annotators=2)
    long_sleeve = make_samples(db, blobs, 3, points=POINTS, seed=1)
    short_sleeve = make_samples(db, blobs, 2, points=POINTS, seed=2,
                                garment=make_garment(db, "ss-train-000", GarmentCategory.short_sleeve), worker="sim-1")
    odd_id = _odd_sample(db, blobs, short_sleeve[0].episode_id, step=2)
    first, second = accounts.annotators
    sample_a, annotation_a = _annotate(db, blobs, first.id, "a-1")
    sample_b, _ = _annotate(db, blobs, second.id, "b-1")
    with db.session() as session:
        prediction = session.get(Sample, sample_a).prediction
    amend_annotation(db, blobs, annotation_a, first.id, fling_answer(prediction, "equal"), "a-2")
    with db.transaction() as session:  # the short-sleeve round is an expert round: its policy travels too
        session.execute(update(CollectionRound).where(CollectionRound.category == GarmentCategory.short_sleeve)
                        .values(policy=RoundPolicy.expert))
    with db.transaction() as session:  # sample b becomes a gold sample whose answer is b's annotation
        gold_answer = session.scalar(select(Annotation.id).where(Annotation.sample_id == sample_b))
        session.execute(update(Sample).where(Sample.id == sample_b).values(is_gold=True, gold_annotation_id=gold_answer))
    yield Exportable(
        db=db,
        blobs=blobs,
        long_sleeve_ids=[sample.id for sample in long_sleeve],
        short_sleeve_ids=[sample.id for sample in short_sleeve] + [odd_id],
        annotated_ids=sorted({sample_a, sample_b}),
        odd_id=odd_id,
    )
    db.dispose()


@pytest.fixture
def empty_store(export_backend: str, tmp_path: Path,
                request: pytest.FixtureRequest) -> Iterator[tuple[Database, LocalBlobStore]]:
    """A second, empty, migrated store to import into, of the exported store's kind."""
    from conftest import make_database  # tests/conftest.py

    database = make_database(export_backend, tmp_path, request)
    yield database, LocalBlobStore(tmp_path / "target-blobs")
    database.dispose()
