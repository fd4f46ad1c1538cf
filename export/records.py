"""The JSON records of an MCAP export, each shape defined once, as a pydantic model.

The writer builds each record from its rows (``of``), the channel's JSON Schema is the model's
``model_json_schema()``, and the reader validates every message with the same model before the
importer builds rows from it (``row_values``), so the three can never disagree on a field.

Plain pydantic (no torch at import): the reader, and so ``export.dataset``, stay light.
"""

from __future__ import annotations

import json
from typing import Any, Literal, Optional

from pydantic import AwareDatetime, BaseModel, ConfigDict, Field, NonNegativeInt, PositiveInt, model_validator

from export.schemas import ANNOTATION_TOPIC, ARRAY_TOPICS, EPISODE_TOPIC, PREDICTION_TOPIC, SAMPLE_TOPIC, SCHEMA_VERSION
from store.enums import (
    ActionType,
    Backend,
    EpisodeStatus,
    GarmentCategory,
    RoundPolicy,
    RoundStatus,
    Split,
)
from store.models import Annotation, CollectionRound, Episode, Garment, Sample
from store.payloads import AnnotationPayload, Point

ArrayTopic = Literal[tuple(sorted(set(ARRAY_TOPICS.values())))]  # type: ignore[valid-type]


class Record(BaseModel):
    """A record: closed (an unknown field is an error) and immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def schema_bytes(record_class: type[BaseModel]) -> bytes:
    """The JSON Schema of a topic's record, as its MCAP schema record carries it; the schema's
    title ("foldloop.Sample") is the MCAP schema name."""
    schema = record_class.model_json_schema()
    name = schema["title"].removeprefix("foldloop.").lower()
    return json.dumps({"$id": f"https://foldloop.invalid/schemas/v{SCHEMA_VERSION}/{name}.json", **schema}).encode()


def _same_named(record_class: type[BaseModel], row: object) -> dict[str, Any]:
    """The row's attributes named like the record's fields: what the writer copies as is."""
    return {name: getattr(row, name) for name in record_class.model_fields if hasattr(row, name)}


def row_values(record: BaseModel, row_class: type, **renamed: Any) -> dict[str, Any]:
    """The record's fields that are columns of ``row_class``, as the importer writes them, with
    ``renamed`` values for the fields the record names differently or nests."""
    columns = row_class.__table__.columns  # type: ignore[attr-defined]
    values = {name: getattr(record, name) for name in type(record).model_fields if name in columns}
    return values | renamed


class GarmentRecord(Record):
    name: str
    category: GarmentCategory
    split: Split
    width_m: float
    length_m: float
    material: str
    template_params: Optional[dict[str, Any]]

    @classmethod
    def of(cls, garment: Garment) -> GarmentRecord:
        return cls.model_validate(_same_named(cls, garment))


class RoundRecord(Record):
    round_id: PositiveInt
    name: str
    category: GarmentCategory
    target_episodes: PositiveInt
    policy: RoundPolicy
    pinned_checkpoint_version: Optional[int]
    exploration_rate: float = Field(ge=0, le=1)
    backend: Backend
    status: RoundStatus
    created_by: Optional[str] = Field(description="username of who started the round")
    created_at: AwareDatetime
    started_at: Optional[AwareDatetime]
    finished_at: Optional[AwareDatetime]
    garments: list[GarmentRecord]

    @classmethod
    def of(cls, collection_round: CollectionRound, created_by: str | None) -> RoundRecord:
        return cls.model_validate(_same_named(cls, collection_round) | {
            "round_id": collection_round.id, "created_by": created_by,
            "garments": [GarmentRecord.of(garment) for garment in collection_round.garments],
        })


class EpisodeRecord(Record):
    """An episode and its round, sent before the episode's first sample."""

    model_config = ConfigDict(title="foldloop.Episode")
    episode_id: PositiveInt
    round: RoundRecord
    index: NonNegativeInt
    garment: GarmentRecord
    worker_id: Optional[str]
    checkpoint_version: Optional[int]
    init_recipe: dict[str, Any]
    seed: int
    status: EpisodeStatus
    success: Optional[bool]
    final_coverage: Optional[float]
    final_iou: Optional[float]
    steps: NonNegativeInt
    created_at: AwareDatetime
    claimed_at: Optional[AwareDatetime]
    finished_at: Optional[AwareDatetime]

    @classmethod
    def of(cls, episode: Episode, round_created_by: str | None) -> EpisodeRecord:
        return cls.model_validate(_same_named(cls, episode) | {
            "episode_id": episode.id, "round": RoundRecord.of(episode.round, round_created_by),
            "garment": GarmentRecord.of(episode.garment),
        })


class ArrayEntry(Record):
    """How one array of a sample travels: losslessly on its ``topic`` or as an .npy
    ``attachment``, never both."""

    dtype: str
    shape: list[NonNegativeInt]
    topic: Optional[ArrayTopic] = None
    attachment: Optional[str] = None

    @model_validator(mode="after")
    def _one_carrier(self) -> ArrayEntry:
        if (self.topic is None) == (self.attachment is None):
            raise ValueError("an array travels on a topic or as an attachment, exactly one of them")
        return self


class SampleRecord(Record):
    """One episode step: what was done, its metrics, annotation state and which arrays follow."""

    model_config = ConfigDict(title="foldloop.Sample")
    sample_id: PositiveInt
    episode_id: PositiveInt
    step: NonNegativeInt
    created_at: AwareDatetime
    camera: Optional[dict[str, Any]]
    checkpoint_version: Optional[int]
    action_type: Optional[ActionType]
    action_points: Optional[list[Point]]
    exploratory: bool
    fallback: Optional[str]
    metrics_before: Optional[dict[str, Any]]
    metrics_after: Optional[dict[str, Any]]
    uncertainty: float
    annotations_needed: NonNegativeInt
    annotations_done: NonNegativeInt
    is_gold: bool
    gold_annotation_id: Optional[PositiveInt]
    arrays: dict[str, ArrayEntry]

    @classmethod
    def of(cls, sample: Sample, arrays: dict[str, ArrayEntry]) -> SampleRecord:
        return cls.model_validate(_same_named(cls, sample) | {"sample_id": sample.id, "arrays": arrays})


class PredictionRecord(Record):
    """The model's full prediction for a sample, ``policy.types.Prediction.to_dict()`` (the
    policy owns its shape; the writer checks it with ``Prediction.from_dict``)."""

    model_config = ConfigDict(title="foldloop.Prediction")
    sample_id: PositiveInt
    checkpoint_version: Optional[int]
    prediction: dict[str, Any]


class AnnotationRecord(AnnotationPayload):
    """One annotation as the store keeps it: the answer (held to ``store.payloads``' rules) and
    who gave it, when, under which idempotency key, and which earlier row it supersedes."""

    annotation_id: PositiveInt
    annotator: str
    idempotency_key: str = Field(min_length=1, max_length=128)
    supersedes_id: Optional[PositiveInt]
    created_at: AwareDatetime

    @classmethod
    def of(cls, annotation: Annotation) -> AnnotationRecord:
        return cls.model_validate(_same_named(cls, annotation) | {
            "annotation_id": annotation.id, "annotator": annotation.user.username,
        })


class AnnotationsRecord(Record):
    """Every annotation of a sample, oldest first; an edit names the row it supersedes."""

    model_config = ConfigDict(title="foldloop.Annotations")
    sample_id: PositiveInt
    checkpoint_version: Optional[int]
    annotations: list[AnnotationRecord] = Field(min_length=1)


# the record each JSON topic carries
JSON_RECORDS: dict[str, type[Record]] = {
    EPISODE_TOPIC: EpisodeRecord,
    SAMPLE_TOPIC: SampleRecord,
    PREDICTION_TOPIC: PredictionRecord,
    ANNOTATION_TOPIC: AnnotationsRecord,
}
