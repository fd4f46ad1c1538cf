"""Reading a FoldLoop MCAP export back: every message decoded and checked, samples rebuilt.

``read_info`` checks the file as a whole before anything is read (MCAP magic, footer and
summary present, a FoldLoop metadata record of a schema version this code knows), so a
truncated file, a file that is not MCAP and one from an unknown version fail at once with one
clear ``InvalidExport``. ``iter_samples`` then streams the file in order, one chunk in memory
at a time, and yields one ``ExportedSample`` per sample with its arrays exactly as the store
held them; anything malformed on the way raises ``InvalidExport`` too.
"""

from __future__ import annotations

import io
import json
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader
from pydantic import ValidationError
from zstandard import ZstdError

from export import foxglove
from export.records import JSON_RECORDS, AnnotationRecord, EpisodeRecord, Record, SampleRecord
from export.schemas import (
    ANNOTATION_TOPIC,
    DEPTH_RAW_TOPIC,
    EPISODE_TOPIC,
    MASK_TOPIC,
    METADATA_NAME,
    POINTS_TOPIC,
    PREDICTION_TOPIC,
    PROTOBUF_TOPICS,
    RGB_RAW_TOPIC,
    SAMPLE_TOPIC,
    SCHEMA_VERSION,
)
from store.errors import InvalidInput
from store.questions import FlingChoices, check_candidate_indices
from store.standing import standing_of

_PROTOBUF_CLASSES = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (PointCloud, CompressedImage, RawImage, CameraCalibration, FrameTransform, SceneUpdate)
}
# what can go wrong inside the mcap library on a damaged file (a damaged chunk fails in its
# decompressor: zstandard raises ZstdError, lz4 a RuntimeError)
_DAMAGE = (McapError, struct.error, EOFError, OSError, ValueError, KeyError, IndexError, ZstdError, RuntimeError)


class InvalidExport(InvalidInput):
    """A file that is not a complete FoldLoop MCAP export of a schema version this code reads."""


@dataclass(frozen=True)
class ExportInfo:
    """What the metadata record and the summary say about an export."""

    export_id: str
    schema_version: int
    foldloop_version: str
    exported_at: str
    filters: dict[str, Any]
    compression: str
    message_counts: dict[str, int]

    @property
    def sample_count(self) -> int:
        return self.message_counts.get(SAMPLE_TOPIC, 0)


@dataclass
class ExportedSample:
    """One sample as the export holds it. ``record`` is the ``/sample`` message (row fields,
    ids of the exporting store), ``episode`` the ``/episode`` message of its episode,
    ``prediction`` the policy's ``Prediction.to_dict()`` and ``annotations`` every annotation of
    the sample, oldest first."""

    record: SampleRecord
    episode: EpisodeRecord
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    prediction: dict[str, Any] | None = None
    annotations: list[AnnotationRecord] = field(default_factory=list)

    @property
    def current_annotations(self) -> list[AnnotationRecord]:
        """The annotations no later edit supersedes: the answers that count for training."""
        return standing_of(self.annotations, lambda annotation: annotation.annotation_id)


def read_info(path: str | Path) -> ExportInfo:
    """Check that ``path`` is a whole FoldLoop export of a known version and describe it."""
    path = Path(path)
    try:
        with path.open("rb") as stream:
            try:
                reader = SeekingReader(stream)
            except _DAMAGE:
                raise InvalidExport(f"{path} is not an MCAP file") from None
            try:
                summary = reader.get_summary()
                metadata = [record for record in reader.iter_metadata() if record.name == METADATA_NAME]
            except _DAMAGE:
                raise InvalidExport(f"{path} is truncated or damaged: its MCAP footer and summary cannot be read") from None
    except FileNotFoundError:
        raise InvalidExport(f"{path} does not exist") from None
    except OSError as error:
        raise InvalidExport(f"{path} cannot be read: {error.strerror}") from None
    if summary is None or summary.statistics is None:
        raise InvalidExport(f"{path} has no MCAP summary section, so it is not a complete FoldLoop export")
    if not metadata:
        raise InvalidExport(f"{path} is an MCAP file but not a FoldLoop export (no {METADATA_NAME} metadata)")
    values = metadata[0].metadata
    version = values.get("schema_version", "")
    if version != str(SCHEMA_VERSION):
        raise InvalidExport(
            f"{path} uses export schema version {version or '(none)'}; this FoldLoop reads version {SCHEMA_VERSION}"
        )
    counts = {summary.channels[channel].topic: count for channel, count in summary.statistics.channel_message_counts.items()}
    try:
        filters = json.loads(values.get("filters", "{}"))
    except json.JSONDecodeError:
        raise InvalidExport(f"{path}: the export's filters are not JSON") from None
    return ExportInfo(
        export_id=values.get("export_id", ""),
        schema_version=SCHEMA_VERSION,
        foldloop_version=values.get("foldloop_version", ""),
        exported_at=values.get("exported_at", ""),
        filters=filters,
        compression=values.get("compression", ""),
        message_counts=counts,
    )


def _decode_json(topic: str, message: Message) -> Record:
    """The topic's record, validated by its model (the one its channel's schema came from)."""
    try:
        data = json.loads(message.data)
    except (json.JSONDecodeError, UnicodeDecodeError):
        raise InvalidExport(f"a {topic} message is not JSON") from None
    try:
        return JSON_RECORDS[topic].model_validate(data)
    except ValidationError as error:
        first = error.errors()[0]
        where = "/".join(str(part) for part in first["loc"]) or "message"
        raise InvalidExport(f"a {topic} message does not match its schema at {where}: {first['msg']}") from None


def _decode_protobuf(topic: str, schema: Schema | None, message: Message) -> Any:
    expected = PROTOBUF_TOPICS[topic]
    if schema is None or schema.encoding != "protobuf" or schema.name != expected:
        raise InvalidExport(f"{topic} should carry {expected} protobuf messages, found {schema.name if schema else 'no schema'}")
    try:
        return _PROTOBUF_CLASSES[expected].FromString(message.data)
    except DecodeError:
        raise InvalidExport(f"a {topic} message does not decode as {expected}") from None


class _Assembler:
    """Collects one sample's messages (they follow its ``/sample`` message, at its time) and
    checks the sample is whole before it is handed on."""

    def __init__(self) -> None:
        self.episode: EpisodeRecord | None = None
        self.current: ExportedSample | None = None
        self.stamp = 0
        self.attachments: dict[str, Attachment] = {}

    def start(self, record: SampleRecord, stamp: int) -> ExportedSample | None:
        done = self.finish()
        if self.episode is None or self.episode.episode_id != record.episode_id:
            raise InvalidExport(f"sample {record.sample_id} comes without its /episode message")
        self.current, self.stamp = ExportedSample(record=record, episode=self.episode), stamp
        return done

    def add(self, topic: str, decoded: Any, stamp: int) -> None:
        sample = self.current
        if sample is None:
            raise InvalidExport(f"a {topic} message comes before any /sample message")
        if stamp != self.stamp:
            raise InvalidExport(f"a {topic} message of sample {sample.record.sample_id} is not at the sample's time")
        if topic == POINTS_TOPIC:
            sample.arrays.update(foxglove.read_point_cloud(decoded))
        elif topic == RGB_RAW_TOPIC:
            sample.arrays["image"] = foxglove.read_raw_image(decoded)
        elif topic == DEPTH_RAW_TOPIC:
            sample.arrays["depth"] = foxglove.read_raw_image(decoded)
        elif topic == MASK_TOPIC:
            sample.arrays["mask"] = foxglove.read_mask(decoded)
        elif topic == PREDICTION_TOPIC:
            sample.prediction = decoded.prediction
        elif topic == ANNOTATION_TOPIC:
            sample.annotations = decoded.annotations

    def finish(self) -> ExportedSample | None:
        """The sample collected so far, checked, or None when there is none."""
        sample, self.current = self.current, None
        if sample is None:
            return None
        sample_id = sample.record.sample_id
        for name, entry in sample.record.arrays.items():
            if entry.attachment is not None:
                attachment = self.attachments.pop(entry.attachment, None)
                if attachment is None:
                    raise InvalidExport(f"sample {sample_id}'s array {name} is missing (no attachment {entry.attachment})")
                sample.arrays[name] = np.load(io.BytesIO(attachment.data), allow_pickle=False)
            array = sample.arrays.get(name)
            if array is None:
                raise InvalidExport(f"sample {sample_id}'s array {name} is missing from {entry.topic}")
            if array.dtype.str != entry.dtype or list(array.shape) != entry.shape:
                raise InvalidExport(
                    f"sample {sample_id}'s array {name} is {array.dtype.str} {list(array.shape)}, "
                    f"the export says {entry.dtype} {entry.shape}"
                )
        unlisted = set(sample.arrays) - set(sample.record.arrays)
        if unlisted:
            raise InvalidExport(f"sample {sample_id} carries arrays its /sample message does not list: {', '.join(sorted(unlisted))}")
        _check_annotations(sample)
        return sample


def _check_annotations(sample: ExportedSample) -> None:
    """Each annotation is one the store would accept for this sample (its record model holds
    it to ``store.payloads``; the candidates it names are the sample's), and its references
    (the edit it supersedes, the sample's gold answer) point inside the sample."""
    seen: set[int] = set()
    choices = FlingChoices.of(sample.prediction)
    candidates = 0 if choices is None else len(choices.candidates)
    for annotation in sample.annotations:
        try:
            check_candidate_indices(annotation, candidates)
        except InvalidInput as error:
            raise InvalidExport(f"annotation {annotation.annotation_id}: {error}") from None
        if annotation.supersedes_id is not None and annotation.supersedes_id not in seen:
            raise InvalidExport(f"annotation {annotation.annotation_id} supersedes one its sample does not have")
        seen.add(annotation.annotation_id)
    gold = sample.record.gold_annotation_id
    if gold is not None and gold not in seen:
        raise InvalidExport(f"sample {sample.record.sample_id}'s gold annotation {gold} is not among its annotations")


def _samples(stream: io.BufferedReader) -> Iterator[ExportedSample]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    assembler = _Assembler()
    for record in StreamReader(stream, validate_crcs=True).records:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Attachment):
            assembler.attachments[record.name] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise InvalidExport(f"a message names channel {record.channel_id}, which the file never declares")
            topic = channel.topic
            if topic in JSON_RECORDS:
                decoded = _decode_json(topic, record)
            elif topic in PROTOBUF_TOPICS:
                decoded = _decode_protobuf(topic, schemas.get(channel.schema_id), record)
            else:
                raise InvalidExport(f"topic {topic} is not part of export schema version {SCHEMA_VERSION}")
            if topic == EPISODE_TOPIC:
                assembler.episode = decoded
            elif topic == SAMPLE_TOPIC:
                done = assembler.start(decoded, record.log_time)
                if done is not None:
                    yield done
            else:
                assembler.add(topic, decoded, record.log_time)
        elif isinstance(record, Footer):
            break
    last = assembler.finish()
    if last is not None:
        yield last
    if assembler.attachments:
        raise InvalidExport(f"attachments belong to no sample: {', '.join(sorted(assembler.attachments))}")


def iter_samples(path: str | Path) -> Iterator[ExportedSample]:
    """Every sample of the export at ``path``, in file order, checked; ``InvalidExport`` on
    the first problem (earlier samples have then already been yielded)."""
    path = Path(path)
    read_info(path)
    with path.open("rb") as stream:
        try:
            yield from _samples(stream)
        except (InvalidInput, foxglove.FormatError) as error:  # InvalidInput: an annotation the store refuses
            raise InvalidExport(f"{path}: {error}") from None
        except _DAMAGE as error:
            raise InvalidExport(f"{path} is damaged: {error}") from None
