"""Samples from the store to an MCAP file that opens in Foxglove, streamed.

``iter_export`` is the one writer: it yields the file's bytes as they are made, sample by
sample, so the CLI writes them to a file and the web app sends them as a response body, and
neither ever holds more than one sample and one MCAP chunk in memory. Rows are read in batches
(``yield_per``, a server-side cursor on PostgreSQL) in one ``Database.snapshot()``, arrays one
sample at a time.

What goes where is described in ``export.schemas``.
"""

from __future__ import annotations

import datetime as dt
import io
import json
import uuid
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, BinaryIO, Literal

import numpy as np
from google.protobuf.message import Message as ProtobufMessage
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import register_schema
from sqlalchemy import Select, exists, func, select
from sqlalchemy.orm import Session

from export import foxglove
from export.records import (
    JSON_RECORDS,
    AnnotationRecord,
    AnnotationsRecord,
    ArrayEntry,
    EpisodeRecord,
    PredictionRecord,
    Record,
    SampleRecord,
    schema_bytes,
)
from export.schemas import (
    ANNOTATION_POINTS_TOPIC,
    ANNOTATION_TOPIC,
    ARRAY_TOPICS,
    CALIBRATION_TOPIC,
    CANDIDATES_TOPIC,
    DEPTH_MM_TOPIC,
    DEPTH_RAW_TOPIC,
    EPISODE_TOPIC,
    EXECUTED_TOPIC,
    MASK_TOPIC,
    METADATA_NAME,
    POINTS_TOPIC,
    PREDICTION_TOPIC,
    PROTOBUF_TOPICS,
    RGB_JPEG_TOPIC,
    RGB_RAW_TOPIC,
    SAMPLE_TOPIC,
    SCHEMA_VERSION,
    TF_TOPIC,
)
from policy.types import Prediction
from store.blobs import BlobStore
from store.db import Database
from store.enums import AnnotationAction, GarmentCategory
from store.errors import InvalidInput
from store.models import Annotation, CollectionRound, Episode, Sample, User
from store.payloads import POINT_NAMES
from store.samples import load_arrays
from store.version import __version__

Compression = Literal["zstd", "lz4", "none"]
COMPRESSIONS: dict[str, CompressionType] = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
# a sample is ~3.5 MB of messages; 4 MiB chunks compress well and keep seeking cheap
CHUNK_SIZE = 4 * 1024 * 1024
ROWS_PER_BATCH = 32
EPOCH = dt.datetime(1970, 1, 1, tzinfo=dt.timezone.utc)

CANDIDATE_COLOR = (0.2, 0.6, 1.0, 1.0)
EXECUTED_COLOR = (1.0, 0.5, 0.0, 1.0)
ANNOTATION_COLOR = (0.2, 0.9, 0.3, 1.0)


@dataclass(frozen=True)
class ExportFilters:
    """Which samples an export holds; every filter given must hold. ``since`` is inclusive,
    ``until`` exclusive, both compared with the sample's creation time (aware datetimes)."""

    round_id: int | None = None
    episode_id: int | None = None
    category: GarmentCategory | None = None
    since: dt.datetime | None = None
    until: dt.datetime | None = None
    annotated_only: bool = False

    def __post_init__(self) -> None:
        for name in ("since", "until"):
            value = getattr(self, name)
            if value is not None and value.tzinfo is None:
                raise InvalidInput(f"--{name} needs a time zone (or is read as UTC by the CLI)")
        if self.since is not None and self.until is not None and self.since >= self.until:
            raise InvalidInput(f"--since ({self.since.isoformat()}) must be before --until ({self.until.isoformat()})")

    def describe(self) -> dict[str, Any]:
        """The filters as JSON values, for the export's metadata record."""
        return {
            "round": self.round_id,
            "episode": self.episode_id,
            "category": None if self.category is None else self.category.value,
            "since": None if self.since is None else self.since.isoformat(),
            "until": None if self.until is None else self.until.isoformat(),
            "annotated_only": self.annotated_only,
        }


def _where(statement: Select, filters: ExportFilters) -> Select:
    statement = statement.join(Episode, Episode.id == Sample.episode_id).join(
        CollectionRound, CollectionRound.id == Episode.round_id
    )
    if filters.round_id is not None:
        statement = statement.where(Episode.round_id == filters.round_id)
    if filters.episode_id is not None:
        statement = statement.where(Sample.episode_id == filters.episode_id)
    if filters.category is not None:
        statement = statement.where(CollectionRound.category == filters.category)
    if filters.since is not None:
        statement = statement.where(Sample.created_at >= filters.since)
    if filters.until is not None:
        statement = statement.where(Sample.created_at < filters.until)
    if filters.annotated_only:
        statement = statement.where(exists().where(Annotation.sample_id == Sample.id))
    return statement


def count_samples(db: Database, filters: ExportFilters) -> int:
    """How many samples the export of ``filters`` holds (for a progress bar)."""
    with db.session() as session:
        return session.scalar(_where(select(func.count(Sample.id)), filters)) or 0


def nanoseconds(moment: dt.datetime) -> int:
    """Exact integer nanoseconds since the Unix epoch of an aware datetime."""
    return (moment - EPOCH) // dt.timedelta(microseconds=1) * 1000


class _Sink:
    """The byte stream the MCAP writer writes to: it keeps what was written until ``take``
    hands it on, and counts the position the writer asks for with ``tell``."""

    def __init__(self) -> None:
        self._pieces: list[bytes] = []
        self._position = 0

    def write(self, data: bytes) -> int:
        self._pieces.append(bytes(data))  # no copy when given bytes, as the mcap writer does
        self._position += len(data)
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        """Nothing to do: ``take`` is the flush."""

    def take(self) -> list[bytes]:
        """What was written since the last call, as written (no copy)."""
        pieces, self._pieces = self._pieces, []
        return pieces


class _TopicWriter:
    """An MCAP writer that registers each topic's schema and channel on first use."""

    def __init__(self, sink: _Sink, compression: Compression) -> None:
        if compression not in COMPRESSIONS:
            raise InvalidInput(f"unknown compression {compression!r}; choose one of {', '.join(COMPRESSIONS)}")
        self.mcap = Writer(sink, chunk_size=CHUNK_SIZE, compression=COMPRESSIONS[compression])
        self.mcap.start(profile="", library=f"foldloop/{__version__} {LIBRARY_IDENTIFIER}")
        self._channels: dict[str, int] = {}

    def _channel(self, topic: str, register: Callable[[], int], encoding: str) -> int:
        if topic not in self._channels:
            self._channels[topic] = self.mcap.register_channel(topic=topic, message_encoding=encoding, schema_id=register())
        return self._channels[topic]

    def protobuf(self, topic: str, message: ProtobufMessage, stamp_ns: int) -> None:
        if type(message).DESCRIPTOR.full_name != PROTOBUF_TOPICS[topic]:
            raise TypeError(f"{topic} carries {PROTOBUF_TOPICS[topic]}, not {type(message).DESCRIPTOR.full_name}")
        channel = self._channel(topic, lambda: register_schema(self.mcap, type(message)), "protobuf")
        self.mcap.add_message(channel, log_time=stamp_ns, publish_time=stamp_ns, data=message.SerializeToString())

    def json(self, topic: str, record: Record, stamp_ns: int, *, what: str) -> None:
        record_class = JSON_RECORDS[topic]
        if type(record) is not record_class:
            raise TypeError(f"{topic} carries {record_class.__name__}, not {type(record).__name__}")
        title = record_class.model_json_schema()["title"]
        channel = self._channel(
            topic,
            lambda: self.mcap.register_schema(name=title, encoding="jsonschema", data=schema_bytes(record_class)),
            "json",
        )
        try:
            data = json.dumps(record.model_dump(mode="json"), allow_nan=False, separators=(",", ":")).encode()
        except ValueError:
            raise InvalidInput(f"{what} holds a NaN or infinite number, which JSON cannot carry") from None
        self.mcap.add_message(channel, log_time=stamp_ns, publish_time=stamp_ns, data=data)


# ---------------------------------------------------------------- arrays


def _lossless_topic(name: str, array: np.ndarray, arrays: dict[str, np.ndarray]) -> str | None:
    """The topic that carries ``array`` exactly, or None when it must go as an attachment."""
    xyz = arrays.get("xyz")
    fits = {
        "xyz": array.dtype == np.float32 and array.ndim == 2 and array.shape[1] == 3,
        "rgb": array.dtype == np.uint8
        and xyz is not None
        and _lossless_topic("xyz", xyz, arrays) is not None
        and array.shape == xyz.shape,
        "image": array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] == 3,
        "depth": array.dtype == np.float32 and array.ndim == 2,
        "mask": array.dtype == np.bool_ and array.ndim == 2,
    }
    return ARRAY_TOPICS[name] if fits.get(name, False) else None


def attachment_name(sample_id: int, array_name: str) -> str:
    return f"samples/{sample_id}/{array_name}.npy"


def _npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def _camera_matrices(camera: dict[str, Any] | None) -> tuple[np.ndarray, np.ndarray, int, int] | None:
    """(K 3x3, camera-to-world 4x4, width, height), or None when the camera is incomplete."""
    try:
        intrinsics = np.asarray(camera["intrinsics"], dtype=float)  # type: ignore[index]
        extrinsics = np.asarray(camera["extrinsics"], dtype=float)  # type: ignore[index]
        width, height = int(camera["width"]), int(camera["height"])  # type: ignore[index]
    except (KeyError, TypeError, ValueError):
        return None
    if intrinsics.shape != (3, 3) or extrinsics.shape != (4, 4):
        return None
    return intrinsics, extrinsics, width, height


# ---------------------------------------------------------------- scenes


def _action_entity(entity_id: str, action: str | None, points: Sequence[Sequence[float]] | None, prefix: str,
                   color: foxglove.RGBA, stamp_ns: int) -> list:
    """An action's points as spheres labelled "<prefix><action> <point name>" (names of
    ``store.payloads.POINT_NAMES``), each pick joined to its place."""
    xyz = np.asarray(points or [], dtype=float).reshape(-1, 3)  # (M, 3) world
    if len(xyz) == 0:
        return []
    names = POINT_NAMES.get(AnnotationAction(action), ()) if action is not None else ()
    if len(names) != len(xyz):  # points logged for no action, or not as many as it has
        names = tuple(f"p{i}" for i in range(len(xyz)))
    lines = [(0, 1)] if len(xyz) == 2 else [(0, 2), (1, 3)] if len(xyz) == 4 else []
    labels = [f"{prefix}{action or ''} {name}".lstrip() for name in names]
    return [foxglove.labelled_points(entity_id, xyz, labels, color, stamp_ns, lines=lines)]


def _prediction(sample: Sample) -> Prediction | None:
    """The sample's prediction, read as the policy wrote it; a sample whose stored prediction
    is not one is refused (the importer would refuse the file)."""
    if sample.prediction is None:
        return None
    try:
        return Prediction.from_dict(sample.prediction)
    except (InvalidInput, TypeError, ValueError) as error:
        raise InvalidInput(f"sample {sample.id}'s prediction is not a policy Prediction: {error}") from None


def _candidate_entities(prediction: Prediction | None, stamp_ns: int) -> list:
    """The K fling candidates as labelled spheres and the chosen pair as a line."""
    if prediction is None or len(prediction.candidates_xyz) == 0:
        return []
    candidates = prediction.candidates_xyz.astype(float)  # (K, 3) world
    labels = [f"c{k}" for k in range(len(candidates))]
    return [foxglove.labelled_points("candidates", candidates, labels, CANDIDATE_COLOR, stamp_ns,
                                     lines=[prediction.best_pair])]


# ---------------------------------------------------------------- one sample


def _write_sample(writer: _TopicWriter, blobs: BlobStore, sample: Sample, annotations: list[Annotation]) -> None:
    stamp = nanoseconds(sample.created_at)
    arrays = load_arrays(blobs, sample)
    carriers: dict[str, ArrayEntry] = {}
    for name, array in arrays.items():
        topic = _lossless_topic(name, array, arrays)
        attachment = None if topic is not None else attachment_name(sample.id, name)
        carriers[name] = ArrayEntry(dtype=array.dtype.str, shape=list(array.shape), topic=topic, attachment=attachment)
        if attachment is not None:
            writer.mcap.add_attachment(stamp, stamp, attachment, "application/x-npy", _npy_bytes(array))

    def on_topic(name: str) -> bool:
        return name in carriers and carriers[name].topic is not None

    what = f"sample {sample.id}"
    prediction = _prediction(sample)
    writer.json(SAMPLE_TOPIC, SampleRecord.of(sample, carriers), stamp, what=what)
    camera = _camera_matrices(sample.camera)
    if camera is not None:
        intrinsics, extrinsics, width, height = camera
        writer.protobuf(TF_TOPIC, foxglove.camera_transform(extrinsics, stamp), stamp)
        writer.protobuf(CALIBRATION_TOPIC, foxglove.calibration(intrinsics, width, height, stamp), stamp)
    if on_topic("xyz"):
        rgb = arrays["rgb"] if on_topic("rgb") else None
        writer.protobuf(POINTS_TOPIC, foxglove.point_cloud(arrays["xyz"], rgb, stamp), stamp)
    if on_topic("image"):
        writer.protobuf(RGB_JPEG_TOPIC, foxglove.jpeg_image(arrays["image"], stamp), stamp)
        writer.protobuf(RGB_RAW_TOPIC, foxglove.raw_image(arrays["image"], "rgb8", stamp), stamp)
    if on_topic("depth"):
        writer.protobuf(DEPTH_MM_TOPIC, foxglove.depth_millimetres(arrays["depth"], stamp), stamp)
        writer.protobuf(DEPTH_RAW_TOPIC, foxglove.raw_image(arrays["depth"], "32FC1", stamp), stamp)
    if on_topic("mask"):
        writer.protobuf(MASK_TOPIC, foxglove.mask_image(arrays["mask"], stamp), stamp)
    if prediction is not None:
        record = PredictionRecord(sample_id=sample.id, checkpoint_version=sample.checkpoint_version,
                                  prediction=prediction.to_dict())
        writer.json(PREDICTION_TOPIC, record, stamp, what=f"{what}'s prediction")
    writer.protobuf(CANDIDATES_TOPIC, foxglove.scene_update(_candidate_entities(prediction, stamp), stamp), stamp)
    executed_action = None if sample.action_type is None else sample.action_type.value
    executed = _action_entity("executed", executed_action, sample.action_points, "", EXECUTED_COLOR, stamp)
    writer.protobuf(EXECUTED_TOPIC, foxglove.scene_update(executed, stamp), stamp)
    if annotations:
        record = AnnotationsRecord(sample_id=sample.id, checkpoint_version=sample.checkpoint_version,
                                   annotations=[AnnotationRecord.of(annotation) for annotation in annotations])
        writer.json(ANNOTATION_TOPIC, record, stamp, what=f"{what}'s annotations")
    drawn = [
        entity
        for annotation in annotations
        for entity in _action_entity(
            f"annotation/{annotation.id}", annotation.action.value, annotation.action_points,
            f"{annotation.user.username} ", ANNOTATION_COLOR, stamp,
        )
    ]
    writer.protobuf(ANNOTATION_POINTS_TOPIC, foxglove.scene_update(drawn, stamp), stamp)


def _creator(session: Session, collection_round: CollectionRound) -> str | None:
    """The username of who started the round, if a user did."""
    if collection_round.created_by_id is None:
        return None
    return session.get(User, collection_round.created_by_id).username


def _annotations_by_sample(session: Session, sample_ids: list[int]) -> dict[int, list[Annotation]]:
    found: dict[int, list[Annotation]] = defaultdict(list)
    for annotation in session.scalars(
        select(Annotation).where(Annotation.sample_id.in_(sample_ids)).order_by(Annotation.id)
    ):
        found[annotation.sample_id].append(annotation)
    return found


def iter_export(
    db: Database,
    blobs: BlobStore,
    filters: ExportFilters,
    *,
    compression: Compression = "zstd",
    on_sample: Callable[[], None] | None = None,
) -> Iterator[bytes]:
    """The bytes of an MCAP export of the samples ``filters`` selects, in order, a few pieces
    at a time (those of a sample once it is written, then the summary). ``on_sample`` is called after
    each sample is written, for a progress bar. The session's identity map holds rows weakly,
    so each batch is freed once written."""
    sink = _Sink()
    writer = _TopicWriter(sink, compression)
    writer.mcap.add_metadata(
        METADATA_NAME,
        {
            "schema_version": str(SCHEMA_VERSION),
            "foldloop_version": __version__,
            "export_id": uuid.uuid4().hex,
            "exported_at": dt.datetime.now(dt.timezone.utc).isoformat(),
            "filters": json.dumps(filters.describe()),
            "compression": compression,
        },
    )
    statement = _where(select(Sample), filters).order_by(CollectionRound.id, Episode.index, Sample.step)
    # one snapshot for the whole file (the rows streamed, their annotations, episodes and
    # rounds agree with each other), and the query runs before the first bytes are yielded:
    # whoever starts the iteration (the web view does, before it answers) learns that the
    # database cannot serve the export while nothing has been sent yet
    with db.snapshot() as session:
        batches = session.scalars(statement.execution_options(yield_per=ROWS_PER_BATCH)).partitions()
        yield from sink.take()
        last_episode: int | None = None
        for batch in batches:
            annotations = _annotations_by_sample(session, [sample.id for sample in batch])
            for sample in batch:
                if sample.episode_id != last_episode:
                    episode = sample.episode
                    writer.json(EPISODE_TOPIC, EpisodeRecord.of(episode, _creator(session, episode.round)),
                                nanoseconds(sample.created_at), what=f"episode {episode.id}")
                    last_episode = sample.episode_id
                _write_sample(writer, blobs, sample, annotations.get(sample.id, []))
                if on_sample is not None:
                    on_sample()
                yield from sink.take()
    writer.mcap.finish()
    yield from sink.take()


def write_export(
    db: Database,
    blobs: BlobStore,
    out: BinaryIO,
    filters: ExportFilters,
    *,
    compression: Compression = "zstd",
    on_sample: Callable[[], None] | None = None,
) -> int:
    """Write the export to a binary stream; returns the number of bytes written."""
    written = 0
    for piece in iter_export(db, blobs, filters, compression=compression, on_sample=on_sample):
        out.write(piece)
        written += len(piece)
    return written
