"""Export, then read the file back two ways: with the mcap library and the protobuf decoders
(what Foxglove sees), and through ``foldloop``'s own importer (what another store rebuilds)."""

from __future__ import annotations

import io
import json
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from sqlalchemy import select

from export.dataset import McapDataset
from export.importer import import_mcap
from export.mcap_reader import read_info
from export.mcap_writer import ExportFilters, nanoseconds, write_export
from export.schemas import PROTOBUF_TOPICS, SCHEMA_VERSION
from store.accounts import authenticate
from store.errors import Conflict
from store.models import Annotation, CollectionRound, Episode, Garment, Sample, User
from store.samples import load_arrays

PER_SAMPLE_TOPICS = ["/sample", "/policy/candidates", "/action/executed", "/annotation/points"]


def export_to(path: Path, exportable, filters: ExportFilters = ExportFilters(), compression: str = "zstd") -> Path:
    with path.open("wb") as stream:
        write_export(exportable.db, exportable.blobs, stream, filters, compression=compression)
    return path


def decoded_messages(path: Path) -> dict[str, list[tuple[int, object]]]:
    """topic -> [(log_time, decoded message)] in log-time order, decoded as Foxglove would."""
    factory = DecoderFactory()
    found: dict[str, list[tuple[int, object]]] = defaultdict(list)
    with path.open("rb") as stream:
        for schema, channel, message in make_reader(stream, validate_crcs=True).iter_messages():
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema" and json.loads(schema.data)["title"].startswith("foldloop.")
                found[channel.topic].append((message.log_time, json.loads(message.data)))
            else:
                assert schema.name == PROTOBUF_TOPICS[channel.topic]
                found[channel.topic].append((message.log_time, factory.decoder_for("protobuf", schema)(message.data)))
    return found


def by_sample(messages: dict, topic: str) -> dict[int, object]:
    """Messages of a per-sample topic keyed by the sample whose time they carry."""
    times = {log_time: record["sample_id"] for log_time, record in messages["/sample"]}
    return {times[log_time]: decoded for log_time, decoded in messages[topic]}


def store_rows(db):
    with db.session() as session:
        samples = {sample.id: sample for sample in session.scalars(select(Sample))}
        annotations = list(session.scalars(select(Annotation).order_by(Annotation.id)))
        for annotation in annotations:
            _ = annotation.user.username
        return samples, annotations


@pytest.mark.slow
def test_every_message_decodes_and_matches_the_store(exportable, tmp_path):
    path = export_to(tmp_path / "all.mcap", exportable)
    messages = decoded_messages(path)
    samples, annotations = store_rows(exportable.db)
    assert sorted(record["sample_id"] for _, record in messages["/sample"]) == sorted(exportable.all_ids)
    for log_time, record in messages["/sample"]:
        assert log_time == nanoseconds(samples[record["sample_id"]].created_at)

    clouds, raw_rgb, jpeg = (by_sample(messages, t) for t in ("/garment/points", "/camera/rgb/raw", "/camera/rgb"))
    depth_raw, depth_mm, masks = (by_sample(messages, t) for t in ("/camera/depth/raw", "/camera/depth", "/camera/mask"))
    calibrations, transforms = by_sample(messages, "/camera/calibration"), by_sample(messages, "/tf")
    candidates, executed = by_sample(messages, "/policy/candidates"), by_sample(messages, "/action/executed")
    predictions = by_sample(messages, "/policy/prediction")
    for sample_id in set(exportable.all_ids) - {exportable.odd_id}:
        sample = samples[sample_id]
        arrays = load_arrays(exportable.blobs, sample)
        cloud = clouds[sample_id]
        assert cloud.frame_id == "world" and [f.name for f in cloud.fields] == list("xyzrgba")
        points = np.frombuffer(cloud.data, [("xyz", "<f4", 3), ("rgba", "u1", 4)])
        np.testing.assert_array_equal(points["xyz"], arrays["xyz"])
        np.testing.assert_array_equal(points["rgba"][:, :3], arrays["rgb"])
        image = raw_rgb[sample_id]
        assert (image.encoding, image.height, image.width) == ("rgb8", 480, 640)
        np.testing.assert_array_equal(np.frombuffer(image.data, np.uint8).reshape(480, 640, 3), arrays["image"])
        decoded_jpeg = cv2.imdecode(np.frombuffer(jpeg[sample_id].data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
        assert jpeg[sample_id].format == "jpeg"
        assert np.abs(decoded_jpeg.astype(int) - arrays["image"]).mean() < 4
        assert depth_raw[sample_id].encoding == "32FC1"
        np.testing.assert_array_equal(np.frombuffer(depth_raw[sample_id].data, "<f4").reshape(480, 640), arrays["depth"])
        assert depth_mm[sample_id].encoding == "16UC1"
        millimetres = np.frombuffer(depth_mm[sample_id].data, "<u2").reshape(480, 640)
        np.testing.assert_array_equal(millimetres, np.rint(arrays["depth"] * 1000).astype(np.uint16))
        np.testing.assert_array_equal(np.frombuffer(masks[sample_id].data, np.uint8).reshape(480, 640) == 255, arrays["mask"])
        assert list(calibrations[sample_id].K) == [v for row in sample.camera["intrinsics"] for v in row]
        _check_transform(transforms[sample_id], np.array(sample.camera["extrinsics"]))
        assert predictions[sample_id]["prediction"] == sample.prediction
        _check_candidates(candidates[sample_id], sample.prediction)
        (entity,) = executed[sample_id].entities
        assert [[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres] == sample.action_points
        assert [t.text for t in entity.texts] == ["fling left grasp", "fling right grasp"]

    annotated = by_sample(messages, "/annotation")
    assert sorted(annotated) == exportable.annotated_ids
    for sample_id, record in annotated.items():
        rows = [a for a in annotations if a.sample_id == sample_id]
        assert [(a["annotation_id"], a["annotator"], a["action"], a["comparisons"], a["supersedes_id"]) for a in record["annotations"]] \
            == [(a.id, a.user.username, a.action.value, a.comparisons, a.supersedes_id) for a in rows]
        assert {c["label"] for a in record["annotations"] for c in a["comparisons"]} >= {"first_better", "cant_tell"}
        drawn = by_sample(messages, "/annotation/points")[sample_id].entities
        assert [e.id for e in drawn] == [f"annotation/{a.id}" for a in rows]


def _check_transform(transform, extrinsics: np.ndarray) -> None:
    """The /tf quaternion and translation rebuild the camera-to-world matrix."""
    assert (transform.parent_frame_id, transform.child_frame_id) == ("world", "camera")
    x, y, z, w = (transform.rotation.x, transform.rotation.y, transform.rotation.z, transform.rotation.w)
    rotation = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    np.testing.assert_allclose(rotation, extrinsics[:3, :3], atol=1e-12)
    np.testing.assert_allclose([transform.translation.x, transform.translation.y, transform.translation.z], extrinsics[:3, 3])


def _check_candidates(update, prediction: dict) -> None:
    (entity,) = update.entities
    centres = [[s.pose.position.x, s.pose.position.y, s.pose.position.z] for s in entity.spheres]
    assert centres == prediction["candidates_xyz"]
    assert [t.text for t in entity.texts] == [f"c{k}" for k in range(len(centres))]
    (line,) = entity.lines
    i, j = prediction["best_pair"]
    assert [[p.x, p.y, p.z] for p in line.points] == [prediction["candidates_xyz"][i], prediction["candidates_xyz"][j]]


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_summary_counts_each_channel_and_indexes_chunks(exportable, tmp_path, compression):
    path = export_to(tmp_path / "all.mcap", exportable, ExportFilters(round_id=None), compression)
    with path.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        (metadata,) = list(reader.iter_metadata())
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    samples = len(exportable.all_ids)
    full = samples - 1  # the odd sample has no image, camera, colour or prediction
    expected = {topic: samples for topic in PER_SAMPLE_TOPICS} | {"/garment/points": samples, "/episode": 2}
    expected |= {topic: full for topic in ("/camera/rgb", "/camera/rgb/raw", "/camera/depth", "/camera/depth/raw",
                                           "/camera/mask", "/camera/calibration", "/tf", "/policy/prediction")}
    expected["/annotation"] = len(exportable.annotated_ids)
    assert counts == expected
    assert summary.statistics.attachment_count == 2  # the odd sample's float64 depth and float16 nocs
    assert summary.chunk_indexes and all(index.message_index_offsets for index in summary.chunk_indexes)
    assert {index.compression for index in summary.chunk_indexes} == {"" if compression == "none" else compression}
    assert metadata.name == "foldloop.export"
    assert metadata.metadata["schema_version"] == str(SCHEMA_VERSION)
    assert metadata.metadata["foldloop_version"]
    assert json.loads(metadata.metadata["filters"])["round"] is None


def test_import_into_an_empty_store_rebuilds_it_exactly(exportable, empty_store, tmp_path):
    path = export_to(tmp_path / "all.mcap", exportable)
    target_db, target_blobs = empty_store
    result = import_mcap(target_db, target_blobs, path)
    assert (result.rounds, result.episodes, result.samples, result.annotations) == (2, 2, 6, 3)

    source_samples, source_annotations = store_rows(exportable.db)
    target_samples, target_annotations = store_rows(target_db)
    source_order = sorted(source_samples.values(), key=lambda s: (s.episode_id, s.step))
    target_order = sorted(target_samples.values(), key=lambda s: (s.episode_id, s.step))
    columns = ["step", "created_at", "blobs", "camera", "prediction", "checkpoint_version", "action_type", "action_points",
               "exploratory", "fallback", "metrics_before", "metrics_after", "uncertainty", "annotations_needed",
               "annotations_done", "is_gold"]
    for before, after in zip(source_order, target_order, strict=True):
        assert {c: getattr(after, c) for c in columns} == {c: getattr(before, c) for c in columns}
        for name, array in load_arrays(exportable.blobs, before).items():
            copy = load_arrays(target_blobs, after, [name])[name]
            assert copy.dtype == array.dtype and copy.shape == array.shape and copy.tobytes() == array.tobytes()
        assert (after.gold_annotation_id is None) == (before.gold_annotation_id is None)

    answer_columns = ["action", "action_points", "invalid_reason", "comparisons", "best_vs_all", "seconds_spent",
                      "idempotency_key", "created_at"]
    imported = {(a.user.username, a.idempotency_key): a for a in target_annotations}
    assert len(imported) == len(source_annotations) == 3
    new_ids = {a.id: imported[(a.user.username, a.idempotency_key)].id for a in source_annotations}
    for before in source_annotations:
        after = imported[(before.user.username, before.idempotency_key)]
        assert {c: getattr(after, c) for c in answer_columns} == {c: getattr(before, c) for c in answer_columns}
        assert after.supersedes_id == (None if before.supersedes_id is None else new_ids[before.supersedes_id])
        assert target_samples[after.sample_id].step == source_samples[before.sample_id].step
    gold = next(s for s in target_samples.values() if s.is_gold)
    assert gold.gold_annotation_id in new_ids.values()

    with target_db.session() as session:
        users = {user.username: user for user in session.scalars(select(User))}
        rounds = list(session.scalars(select(CollectionRound).order_by(CollectionRound.id)))
        episodes = list(session.scalars(select(Episode).order_by(Episode.id)))
        garments = sorted(session.scalars(select(Garment.name)))
        round_garments = [[g.name for g in r.garments] for r in rounds]
    with exportable.db.session() as session:
        source_rounds = list(session.scalars(select(CollectionRound).order_by(CollectionRound.id)))
        source_episodes = list(session.scalars(select(Episode).order_by(Episode.id)))
    assert sorted(users) == ["annotator0", "annotator1"] and not any(u.active for u in users.values())
    assert authenticate(target_db, "annotator0", "correct-horse-battery") is None
    assert [(r.name, r.category, r.policy, r.status, r.started_at) for r in rounds] == \
        [(r.name, r.category, r.policy, r.status, r.started_at) for r in source_rounds]
    assert [r.policy.value for r in rounds] == ["checkpoint", "expert"]
    assert [(e.index, e.seed, e.status, e.worker_id, e.init_recipe) for e in episodes] == \
        [(e.index, e.seed, e.status, e.worker_id, e.init_recipe) for e in source_episodes]
    assert garments == ["ls-train-000", "ss-train-000"] and round_garments == [["ls-train-000"], ["ss-train-000"]]


def test_an_export_imports_once(exportable, empty_store, tmp_path):
    path = export_to(tmp_path / "all.mcap", exportable, ExportFilters(annotated_only=True))
    target_db, target_blobs = empty_store
    import_mcap(target_db, target_blobs, path)
    with pytest.raises(Conflict, match="already imported"):
        import_mcap(target_db, target_blobs, path)
    with target_db.session() as session:
        assert len(list(session.scalars(select(Sample.id)))) == 2


def test_dataset_yields_exact_arrays_predictions_and_annotations(exportable, tmp_path):
    path = export_to(tmp_path / "all.mcap", exportable)
    samples, annotations = store_rows(exportable.db)
    dataset = McapDataset(path)
    assert len(dataset) == 6
    seen = []
    for item in dataset:
        sample = samples[item.record.sample_id]
        stored = load_arrays(exportable.blobs, sample)
        assert item.arrays.keys() == stored.keys()
        assert all(item.arrays[n].dtype == a.dtype and np.array_equal(item.arrays[n], a) for n, a in stored.items())
        assert item.prediction == sample.prediction
        current = [a for a in annotations if a.sample_id == sample.id and not any(b.supersedes_id == a.id for b in annotations)]
        assert [a.annotation_id for a in item.current_annotations] == [a.id for a in current]
        seen.append(sample.id)
    assert sorted(seen) == sorted(exportable.all_ids)
    annotated = McapDataset(path, annotated_only=True)
    assert len(annotated) == 2 and sorted(s.record.sample_id for s in annotated) == exportable.annotated_ids
    assert read_info(path).sample_count == 6


def test_dataset_module_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, export.dataset; print('torch' in sys.modules)"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=Path(__file__).parents[2])
    assert result.stdout.strip() == "False"


def test_export_streams_to_any_binary_stream(exportable):
    stream = io.BytesIO()
    size = write_export(exportable.db, exportable.blobs, stream, ExportFilters(episode_id=1))
    assert size == len(stream.getvalue()) and stream.getvalue()[:8] == b"\x89MCAP0\r\n"
