"""Files an import must refuse with one clear message, writing nothing: truncated, not MCAP,
an unknown schema version, damaged inside, or contradicting the target store."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.writer import Writer
from sqlalchemy import func, select

from export import mcap_writer
from export.importer import import_mcap
from export.mcap_reader import InvalidExport, iter_samples
from export.mcap_writer import ExportFilters, write_export
from store.enums import GarmentCategory, Split
from store.errors import Conflict
from store.models import AuditEvent, CollectionRound, Garment, Sample, User


@pytest.fixture(scope="module")
def good_export(exportable, tmp_path_factory) -> bytes:
    path = tmp_path_factory.mktemp("good") / "good.mcap"
    with path.open("wb") as stream:
        write_export(exportable.db, exportable.blobs, stream, ExportFilters())
    return path.read_bytes()


def assert_nothing_written(store) -> None:
    db, blobs = store
    with db.session() as session:
        counts = [session.scalar(select(func.count()).select_from(model)) for model in (Sample, CollectionRound, User, AuditEvent)]
    assert counts == [0, 0, 0, 0]
    assert not blobs.root.exists() or not any(path.is_file() for path in blobs.root.rglob("*"))


def refused(store, path: Path, message: str) -> None:
    with pytest.raises(InvalidExport, match=message):
        import_mcap(*store, path)
    assert_nothing_written(store)


@pytest.mark.parametrize("keep", [0.5, 0.9, -1, -20, 100])
def test_a_truncated_file_is_refused(good_export, empty_store, tmp_path, keep):
    cut = int(len(good_export) * keep) if isinstance(keep, float) else (keep if keep > 0 else len(good_export) + keep)
    path = tmp_path / "cut.mcap"
    path.write_bytes(good_export[:cut])
    refused(empty_store, path, "truncated or damaged")


def test_a_file_that_is_not_mcap_is_refused(empty_store, tmp_path):
    path = tmp_path / "notes.mcap"
    path.write_text("these are not the bytes you are looking for\n" * 10)
    refused(empty_store, path, "is not an MCAP file")


def test_a_missing_file_is_refused(empty_store, tmp_path):
    refused(empty_store, tmp_path / "nowhere.mcap", "does not exist")


def test_an_mcap_file_from_elsewhere_is_refused(empty_store, tmp_path):
    path = tmp_path / "other.mcap"
    with path.open("wb") as stream:
        writer = Writer(stream)
        writer.start()
        writer.finish()
    refused(empty_store, path, "not a FoldLoop export")


def test_an_unknown_schema_version_is_refused(exportable, empty_store, tmp_path, monkeypatch):
    monkeypatch.setattr(mcap_writer, "SCHEMA_VERSION", 99)
    path = tmp_path / "future.mcap"
    with path.open("wb") as stream:
        write_export(exportable.db, exportable.blobs, stream, ExportFilters())
    refused(empty_store, path, "schema version 99; this FoldLoop reads version 1")


def test_damage_inside_a_chunk_is_refused_before_anything_is_written(good_export, empty_store, tmp_path):
    damaged = bytearray(good_export)
    middle = len(damaged) // 2
    damaged[middle:middle + 64] = bytes(64)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    with pytest.raises(InvalidExport, match="damaged"):
        import_mcap(*empty_store, path)
    assert_nothing_written(empty_store)


def test_a_contradiction_found_while_writing_rolls_every_row_back(good_export, empty_store, tmp_path):
    db, blobs = empty_store
    with db.transaction() as session:  # the export's short-sleeve garment exists here as long sleeve
        session.add(Garment(name="ss-train-000", category=GarmentCategory.long_sleeve, split=Split.train,
                            width_m=0.7, length_m=0.7))
    path = tmp_path / "good.mcap"
    path.write_bytes(good_export)
    with pytest.raises(Conflict, match="ss-train-000 is long_sleeve here but short_sleeve in the export"):
        import_mcap(db, blobs, path)
    with db.session() as session:
        assert session.scalar(select(func.count()).select_from(Sample)) == 0
        assert session.scalar(select(func.count()).select_from(CollectionRound)) == 0
        assert session.scalar(select(func.count()).select_from(User)) == 0


def test_the_reader_reports_the_file_it_refuses(good_export, tmp_path):
    path = tmp_path / "cut.mcap"
    path.write_bytes(good_export[: len(good_export) // 3])
    with pytest.raises(InvalidExport, match=str(path)):
        list(iter_samples(path))
