"""Files an import must refuse with one clear message, writing nothing: truncated, not MCAP,
an unknown schema version, damaged inside, or contradicting the target store."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest
from factories import make_samples
from mcap.reader import make_reader
from mcap.writer import Writer
from sqlalchemy import func, select, update

from export import mcap_writer
from export.importer import import_mcap
from export.mcap_reader import InvalidExport, iter_samples
from export.mcap_writer import ExportFilters, write_export
from export.records import JSON_RECORDS, schema_bytes
from store.enums import GarmentCategory, Split
from store.errors import Conflict, InvalidInput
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
    refused(empty_store, path, "schema version 99; this FoldLoop reads version 2")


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


def rewritten(good_export: bytes, path: Path, topic: str, change) -> Path:
    """A copy of the good export with ``change(record)`` applied to the first ``topic`` message
    (a JSON record, edited in place), everything else as it was, in file order."""
    source = path.with_suffix(".source.mcap")
    source.write_bytes(good_export)
    changed = False
    with source.open("rb") as stream, path.open("wb") as out:
        reader = make_reader(stream)
        writer = Writer(out)
        writer.start()
        for metadata in reader.iter_metadata():
            writer.add_metadata(metadata.name, metadata.metadata)
        for attachment in reader.iter_attachments():
            writer.add_attachment(attachment.create_time, attachment.log_time, attachment.name,
                                  attachment.media_type, attachment.data)
        schemas, channels = {}, {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if schema.id not in schemas:
                schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channels:
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schemas[schema.id])
            data = message.data
            if channel.topic == topic and not changed:
                record = json.loads(data)
                change(record)
                data, changed = json.dumps(record).encode(), True
            writer.add_message(channels[channel.id], message.log_time, data, message.publish_time)
        writer.finish()
    assert changed
    return path


def _annotation_names_candidate_99(record):
    record["annotations"][0]["comparisons"][0]["second"]["candidates"] = [2, 99]


@pytest.mark.parametrize(("topic", "change", "message"), [
    ("/sample", lambda r: r.update(colour="red"), "/sample message does not match its schema at colour: Extra inputs"),
    ("/episode", lambda r: r["round"].update(policy="oracle"), "/episode message does not match its schema at round/policy"),
    ("/sample", lambda r: r.update(created_at="2026-01-01T00:00:00"), "at created_at: Input should have timezone info"),
    ("/annotation", _annotation_names_candidate_99, "names candidate 99 but this sample has 8"),
])
def test_a_record_its_model_refuses_is_refused(good_export, empty_store, tmp_path, topic, change, message):
    """The importer validates each message with the record model the writer built it from."""
    refused(empty_store, rewritten(good_export, tmp_path / "edited.mcap", topic, change), message)


def test_each_json_channel_schema_is_its_records_and_every_message_matches_it(good_export, tmp_path):
    """The schema Foxglove reads is the model's model_json_schema(), and what the writer
    serialises validates against it (checked by an independent JSON Schema validator)."""
    path = tmp_path / "good.mcap"
    path.write_bytes(good_export)
    seen = set()
    with path.open("rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages(topics=list(JSON_RECORDS)):
            record_class = JSON_RECORDS[channel.topic]
            assert (schema.encoding, schema.data) == ("jsonschema", schema_bytes(record_class))
            assert schema.name == record_class.model_json_schema()["title"]
            jsonschema.validate(json.loads(message.data), json.loads(schema.data))
            seen.add(channel.topic)
    assert seen == set(JSON_RECORDS)


def test_the_writer_refuses_a_stored_prediction_that_is_not_the_policys(any_db, blobs, tmp_path):
    (sample,) = make_samples(any_db, blobs, 1, points=200)
    with any_db.transaction() as session:
        session.execute(update(Sample).where(Sample.id == sample.id).values(prediction={"candidates_xyz": []}))
    with pytest.raises(InvalidInput, match=f"sample {sample.id}'s prediction is not a policy Prediction: "
                                           "not a Prediction dict: missing"), (tmp_path / "x.mcap").open("wb") as out:
        write_export(any_db, blobs, out, ExportFilters())
